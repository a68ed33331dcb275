"""Released-checkpoint loading: both key namings, the explicit map, clear failures."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import yaml
from safetensors import safe_open
from safetensors.torch import save_file

from libero_ivra.errors import UserError
from libero_ivra.policies.flower import keymap, load_flower, load_tokenizer, make_tiny_checkpoint
from libero_ivra.policies.flower.config import read_hydra_config

FIXTURE = Path(__file__).parent / "fixtures" / "flower_tiny"


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("flower")
    return {n: make_tiny_checkpoint(root / n, seed=3, naming=n) for n in keymap.NAMINGS}


def copy_except(source: Path, folder: Path, *skip: str) -> Path:
    folder.mkdir()
    for name in ("model.safetensors", "config.yaml", "florence2_config.json", "tokenizer.json"):
        if name not in skip:
            (folder / name).write_bytes((source / name).read_bytes())
    return folder


def tensors_of(folder: Path) -> dict[str, torch.Tensor]:
    with safe_open(folder / "model.safetensors", framework="pt") as f:
        return {k: f.get_tensor(k) for k in f.keys()}


def keys(folder: Path) -> list[str]:
    with safe_open(folder / "model.safetensors", framework="pt") as f:
        return list(f.keys())


def test_tiny_checkpoints_use_the_released_names(tiny):
    module, hub, legacy = (set(keys(tiny[n])) for n in ("module", "hub", "legacy"))
    assert "vlm.language_model.model.shared.weight" in module
    assert "vlm.language_model.model.encoder.embed_tokens.weight" in module
    assert "dit.0.mlp.fc1.weight" in module and "vlm.image_projection" in module
    assert "vlm.vision_tower.blocks.3.0.channel_block.channel_attn.fn.qkv.weight" in module
    # The mbreuss/flower_libero_* spelling: language_encoder, language_shared, language_final_logits_bias.
    assert {"vlm.language_shared.weight", "vlm.language_encoder.embed_tokens.weight",
            "vlm.language_final_logits_bias", "dit.1.mlp.proj.weight", "vlm.language_encoder.layers.11.fc1.weight"} <= hub
    assert "vlm.language_encoder.layers.11.fc1.weight" in legacy and "dit.1.mlp.c_proj.weight" in legacy
    assert "vlm.language_encoder.embed_tokens.weight" in legacy and "vlm.language_shared.weight" not in legacy
    assert not any(k.startswith("vlm.language_model.") for k in hub)
    assert not any(k.startswith("vlm.language_model.model.") for k in legacy)
    # Every name FLOWER itself wrote into the fixture (same tiny sizes, 2 of our 12 encoder layers).
    assert set(keys(FIXTURE)) <= module


def test_fixture_keys_all_map_or_are_ignored_on_purpose():
    with safe_open(FIXTURE / "model.safetensors", framework="pt") as f:
        mapped = keymap.remap({k: f.get_tensor(k) for k in f.keys()})
    assert mapped.unexpected == []
    assert "vlm.language_model.final_logits_bias" in mapped.ignored
    assert all(".eef_delta." not in k for k in mapped.ignored)
    assert mapped.tensors["vlm.multi_modal_projector.image_projection.weight"].shape == (32, 64)  # transposed


def test_specific_renames():
    n = keymap.native_name
    assert n("vlm.vision_tower.convs.2.proj.weight") == "vlm.vision_tower.convs.2.conv.weight"
    v = "vlm.vision_tower.blocks.2.0"
    assert n(f"{v}.spatial_block.conv1.fn.dw.bias") == f"{v}.spatial_block.conv1.bias"
    assert n(f"{v}.spatial_block.window_attn.norm.weight") == f"{v}.spatial_block.norm1.weight"
    assert n(f"{v}.channel_block.channel_attn.fn.qkv.weight") == f"{v}.channel_block.channel_attn.qkv.weight"
    assert n(f"{v}.channel_block.ffn.norm.bias") == f"{v}.channel_block.norm2.bias"
    assert n(f"{v}.channel_block.ffn.fn.net.fc2.weight") == f"{v}.channel_block.ffn.fc2.weight"
    assert n("vlm.image_pos_embed.row_embeddings.weight") == "vlm.multi_modal_projector.image_position_embed.row_embeddings.weight"
    assert keymap.normalise_released("agent.vlm.language_encoder.layers.3.fc1.bias") == "vlm.language_model.model.encoder.layers.3.fc1.bias"
    assert keymap.normalise_released("dit.4.mlp.c_fc2.weight") == "dit.4.mlp.fc2.weight"
    assert n("adaln.eef_delta.modCX.1.weight") == "head.global_adaln.linear.weight"
    assert keymap.is_ignored("adaln.joint_single.modCX.1.weight") and keymap.is_ignored("prompt_embeds")


def test_all_three_namings_load_to_the_same_model(tiny):
    a, ra = load_flower(str(tiny["module"]))
    assert ra.unexpected == [] and ra.computed == []
    sa = a.state_dict()
    for naming in ("hub", "legacy"):
        b, rb = load_flower(str(tiny[naming]))
        assert rb.unexpected == [] and rb.computed == []
        sb = b.state_dict()
        assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa), naming
    assert "vlm.language_final_logits_bias" in load_flower(str(tiny["hub"]))[1].ignored
    assert len(a.vlm.encoder.layers) == 12 and len(a.head.blocks) == 2
    # <Flow> stand-in: the mean of the non-added rows, not the saved <Flow> row.
    table = a.vlm.encoder.embed_tokens.weight
    assert torch.equal(a.flow_embedding, table[:-1].mean(0)) and not torch.allclose(a.flow_embedding, table[-1])


@pytest.mark.parametrize("keep", ["vlm.language_shared.weight", "vlm.language_model.model.shared.weight",
                                  "vlm.language_encoder.embed_tokens.weight"])
def test_the_shared_embedding_alone_under_any_spelling(tiny, tmp_path, keep):
    tensors = tensors_of(tiny["hub"])
    table = tensors.pop("vlm.language_shared.weight")
    del tensors["vlm.language_encoder.embed_tokens.weight"]
    tensors[keep] = table
    folder = copy_except(tiny["hub"], tmp_path / "one", "model.safetensors")
    save_file(tensors, str(folder / "model.safetensors"))
    model, report = load_flower(str(folder))
    assert report.unexpected == [] and torch.equal(model.vlm.encoder.embed_tokens.weight, table)


@pytest.mark.parametrize("naming, shared, encoder", [
    ("hub", "vlm.language_shared.weight", "vlm.language_encoder.embed_tokens.weight"),
    ("module", "vlm.language_model.model.shared.weight", "vlm.language_model.model.encoder.embed_tokens.weight"),
])
def test_differing_copies_of_the_shared_embedding_are_refused(tiny, tmp_path, naming, shared, encoder):
    tensors = tensors_of(tiny[naming])
    tensors[encoder] = tensors[encoder].clone()
    tensors[encoder][5, 0] += 1.0
    folder = copy_except(tiny[naming], tmp_path / "bad", "model.safetensors")
    save_file(tensors, str(folder / "model.safetensors"))
    with pytest.raises(UserError) as e:
        load_flower(str(folder))
    assert shared in str(e.value) and encoder in str(e.value) and "\n" not in str(e.value)


def test_missing_weight_fails_with_one_line(tiny, tmp_path):
    folder = copy_except(tiny["module"], tmp_path / "broken", "model.safetensors")
    tensors = tensors_of(tiny["module"])
    del tensors["dit.1.cross_attn.k_norm.weight"]
    save_file(tensors, str(folder / "model.safetensors"))
    with pytest.raises(UserError) as e:
        load_flower(str(folder))
    message = str(e.value)
    assert "\n" not in message and "lacks 1 weight" in message and "dit.1.cross_attn.k_norm.weight" in message


def test_rope_tables_come_from_the_checkpoint_and_are_never_recomputed(tiny, tmp_path):
    from libero_ivra.policies.flower.flow_head import rope_tables

    tensors = tensors_of(tiny["hub"])
    model, _ = load_flower(str(tiny["hub"]))
    # Block 0 carries the pretraining wavelength (1000), block 1 the config's rope_theta (32).
    head_dim = model.head.blocks[0].self_attn.head_dim
    assert model.config.rope_theta == 32.0
    assert torch.equal(model.head.blocks[0].self_attn.cos, tensors["dit.0.self_attn.cos"])
    torch.testing.assert_close(model.head.blocks[0].self_attn.cos, rope_tables(head_dim, 100, 1000.0)[0])
    torch.testing.assert_close(model.head.blocks[1].self_attn.sin, rope_tables(head_dim, 100, 32.0)[1])
    del tensors["dit.0.self_attn.cos"], tensors["dit.1.self_attn.cos"]
    tensors["some.future.weight"] = torch.zeros(2)
    folder = copy_except(tiny["hub"], tmp_path / "norope", "model.safetensors")
    save_file(tensors, str(folder / "model.safetensors"))
    with pytest.raises(UserError) as e:
        load_flower(str(folder))
    assert "dit.0.self_attn.cos and 1 more" in str(e.value) and "not recomputed" in str(e.value)


def test_unexpected_keys_are_reported_and_the_temporal_table_computed(tiny, tmp_path):
    tensors = tensors_of(tiny["hub"])
    reference = tensors.pop("vlm.visual_temporal_embed.pos_idx_to_embed")
    tensors["some.future.weight"] = torch.zeros(2)
    folder = copy_except(tiny["hub"], tmp_path / "extra", "model.safetensors")
    save_file(tensors, str(folder / "model.safetensors"))
    model, report = load_flower(str(folder))
    assert report.unexpected == ["some.future.weight"]
    assert report.computed == ["vlm.multi_modal_projector.visual_temporal_embed.pos_idx_to_embed"]
    torch.testing.assert_close(model.vlm.multi_modal_projector.visual_temporal_embed.pos_idx_to_embed, reference)


def test_config_json_of_yaml_without_transforms_warns_with_the_assumed_values(tiny, tmp_path, caplog):
    folder = copy_except(tiny["hub"], tmp_path / "json", "config.yaml")
    text = (tiny["hub"] / "config.yaml").read_text().split("datamodule:")[0]
    (folder / "config.json").write_text(text)
    with caplog.at_level("WARNING", logger="libero_ivra.policies.flower.loading"):
        model, report = load_flower(str(folder))
    assert not report.transform_from_config and model.config.transform.size == 112
    (message,) = [r.getMessage() for r in caplog.records if "transforms" in r.getMessage()]
    assert "Resize(112, antialias=True)" in message and "/255" in message
    assert "0.48145466" in message and "0.26862954" in message and "\n" not in message


def test_hydra_interpolations_are_resolved_or_refused(tiny, tmp_path):
    hydra = read_hydra_config(tiny["hub"] / "config.yaml")
    hydra["act_seq_len"] = 10
    hydra["dims"] = {"dit": hydra["model"]["dit_dim"]}
    hydra["model"]["act_window_size"] = "${act_seq_len}"
    hydra["model"]["dit_dim"] = "${dims.dit}"
    hydra["model"]["vlm_path"] = "microsoft/${vlm_name}"
    hydra["vlm_name"] = "Florence-2-large"
    size = hydra["datamodule"]["transforms"]["val"]["rgb_static"][0]["size"]
    hydra["image_size"] = size
    for camera in ("rgb_static", "rgb_gripper"):
        hydra["datamodule"]["transforms"]["val"][camera][0]["size"] = "${image_size}"
    folder = copy_except(tiny["hub"], tmp_path / "interp", "config.yaml")
    (folder / "config.yaml").write_text(yaml.safe_dump(hydra))
    model, _ = load_flower(str(folder))
    assert (model.config.act_window_size, model.config.dit_dim, model.config.transform.size) == (10, 48, size)
    for value, why in (("${oc.env:DIT_DIM}", "cannot be resolved"), ("${missing.key}", "does not define"),
                       ("${model.dit_dim}", "cannot be resolved")):
        hydra["model"]["dit_dim"] = value
        (folder / "config.yaml").write_text(yaml.safe_dump(hydra))
        with pytest.raises(UserError, match=why) as e:
            load_flower(str(folder))
        assert "model.dit_dim" in str(e.value) and "\n" not in str(e.value)


def test_missing_files_and_hub_ids_fail_clearly(tmp_path, monkeypatch):
    from huggingface_hub import constants

    with pytest.raises(UserError, match="has no model.safetensors"):
        load_flower(str(tmp_path))
    with pytest.raises(UserError, match="neither a folder nor a Hugging Face hub id"):
        load_flower(str(tmp_path / "nope"))
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "cache"))
    with pytest.raises(UserError) as e:
        load_flower("mbreuss/flower_libero_goal")
    assert "'mbreuss/flower_libero_goal'" in str(e.value) and "HF_HUB_OFFLINE" in str(e.value)
    with pytest.raises(UserError, match="Florence-2 tokenizer"):
        load_tokenizer(tmp_path)
