"""Released-checkpoint loading: both key namings, the explicit map, clear failures."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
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


def keys(folder: Path) -> list[str]:
    with safe_open(folder / "model.safetensors", framework="pt") as f:
        return list(f.keys())


def test_tiny_checkpoints_use_the_released_names(tiny):
    released, legacy = set(keys(tiny["released"])), set(keys(tiny["legacy"]))
    assert "vlm.language_model.model.shared.weight" in released
    assert "vlm.language_model.model.encoder.embed_tokens.weight" in released
    assert "dit.0.mlp.fc1.weight" in released and "vlm.image_projection" in released
    assert "vlm.vision_tower.blocks.3.0.channel_block.channel_attn.fn.qkv.weight" in released
    assert "vlm.language_encoder.layers.11.fc1.weight" in legacy and "dit.1.mlp.c_proj.weight" in legacy
    assert not any(k.startswith("vlm.language_model.model.") for k in legacy)
    # Every name FLOWER itself wrote into the fixture (same tiny sizes, 2 of our 12 encoder layers).
    assert set(keys(FIXTURE)) <= released


def test_fixture_keys_all_map_or_are_ignored_on_purpose():
    with safe_open(FIXTURE / "model.safetensors", framework="pt") as f:
        mapped = keymap.remap({k: f.get_tensor(k) for k in f.keys()})
    assert mapped.unexpected == [] and mapped.aliases_differing == []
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


def test_both_namings_load_to_the_same_model(tiny):
    a, ra = load_flower(str(tiny["released"]))
    b, rb = load_flower(str(tiny["legacy"]))
    assert ra.unexpected == rb.unexpected == [] and ra.computed == []
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert len(a.vlm.encoder.layers) == 12 and len(a.head.blocks) == 2
    # <Flow> is the mean of the non-added rows, not the saved <Flow> row.
    table = a.vlm.encoder.embed_tokens.weight
    assert torch.equal(a.flow_embedding, table[:-1].mean(0)) and not torch.allclose(a.flow_embedding, table[-1])


def test_missing_weight_fails_with_one_line(tiny, tmp_path):
    folder = tmp_path / "broken"
    folder.mkdir()
    for name in ("config.yaml", "florence2_config.json", "tokenizer.json"):
        (folder / name).write_bytes((tiny["released"] / name).read_bytes())
    with safe_open(tiny["released"] / "model.safetensors", framework="pt") as f:
        tensors = {k: f.get_tensor(k) for k in f.keys() if k != "dit.1.cross_attn.k_norm.weight"}
    save_file(tensors, str(folder / "model.safetensors"))
    with pytest.raises(UserError) as e:
        load_flower(str(folder))
    message = str(e.value)
    assert "\n" not in message and "lacks 1 weight" in message and "dit.1.cross_attn.k_norm.weight" in message


def test_unexpected_keys_are_reported_and_optional_buffers_computed(tiny, tmp_path):
    folder = tmp_path / "extra"
    folder.mkdir()
    for name in ("config.yaml", "florence2_config.json", "tokenizer.json"):
        (folder / name).write_bytes((tiny["released"] / name).read_bytes())
    with safe_open(tiny["released"] / "model.safetensors", framework="pt") as f:
        tensors = {k: f.get_tensor(k) for k in f.keys() if not k.endswith("self_attn.cos")}
        reference = {k: f.get_tensor(k) for k in f.keys() if k.endswith("self_attn.cos")}
    tensors["some.future.weight"] = torch.zeros(2)
    save_file(tensors, str(folder / "model.safetensors"))
    model, report = load_flower(str(folder))
    assert report.unexpected == ["some.future.weight"]
    assert report.computed == ["head.blocks.0.self_attn.cos", "head.blocks.1.self_attn.cos"]
    # Computed from rope_theta; the tiny checkpoint's buffers were made the same way.
    torch.testing.assert_close(model.head.blocks[0].self_attn.cos, reference["dit.0.self_attn.cos"])


def test_config_json_is_read_as_yaml_and_transform_falls_back(tiny, tmp_path):
    folder = tmp_path / "json"
    folder.mkdir()
    for name in ("model.safetensors", "florence2_config.json", "tokenizer.json"):
        (folder / name).write_bytes((tiny["released"] / name).read_bytes())
    hydra = read_hydra_config(tiny["released"] / "config.yaml")
    del hydra["datamodule"]
    text = (tiny["released"] / "config.yaml").read_text().split("datamodule:")[0]
    (folder / "config.json").write_text(text)
    model, report = load_flower(str(folder))
    assert not report.transform_from_config and model.config.transform.size == 112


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
