"""Checkpoint loading, its one-line failures, the processor, decoding maths and the policy."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch
from huggingface_hub import constants as hf_constants
from safetensors.torch import load_file, save_file

from libero_ivra.errors import UserError
from libero_ivra.policies import build_policy as build_any_policy
from libero_ivra.hub import Checkpoint
from libero_ivra.policies.openvla import OpenVLAPolicy, build_policy, load_openvla, make_tiny_checkpoint
from libero_ivra.policies.openvla.actions import postprocess_gripper, resolve_unnorm_key, tokens_to_normalized
from libero_ivra.policies.prismatic.config import text_config_effective
from libero_ivra.policies.prismatic.processing import ImageProcessor, PrismaticProcessor, prompt_for
from libero_ivra.presets import load_policy_preset, load_suite
from libero_ivra.spec import build_spec


pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return make_tiny_checkpoint(tmp_path_factory.mktemp("openvla_tiny_loading"))


@pytest.fixture()
def copy(tiny, tmp_path):
    """A throw-away copy of the tiny checkpoint to break."""
    return shutil.copytree(tiny, tmp_path / "checkpoint")


@pytest.fixture(scope="module")
def preset():
    return load_policy_preset("openvla")


# ---------------------------------------------------------------------------- round trip


def test_tiny_checkpoint_has_the_official_layout(tiny):
    names = {p.name for p in tiny.iterdir()}
    assert {"config.json", "model.safetensors", "dataset_statistics.json", "generation_config.json",
            "preprocessor_config.json", "tokenizer.json", "tokenizer_config.json"} <= names
    keys = set(load_file(str(tiny / "model.safetensors")))
    assert "vision_backbone.featurizer.blocks.0.ls1.scale_factor" in keys
    assert "vision_backbone.fused_featurizer.attn_pool.latent" in keys
    assert {"projector.fc1.weight", "projector.fc3.bias", "language_model.lm_head.weight"} <= keys
    assert not any(k.endswith(".gamma") for k in keys)
    stats = json.loads((tiny / "dataset_statistics.json").read_text())
    assert set(stats) == {"libero_spatial", "libero_object", "libero_goal", "libero_10"}


def test_tiny_checkpoint_round_trips(tiny):
    model = load_openvla(tiny)
    saved = load_file(str(tiny / "model.safetensors"))
    ours = model.state_dict()
    assert torch.equal(ours["vision_backbone.featurizer.blocks.1.ls2.gamma"],
                       saved["vision_backbone.featurizer.blocks.1.ls2.scale_factor"])
    assert all(torch.equal(ours[k], saved[k]) for k in saved if "scale_factor" not in k)
    assert model.language_model.config.vocab_size == 32064 and len(model.language_model.model.layers) == 32
    assert model.empty_token_id == PrismaticProcessor.from_pretrained(tiny).empty_token_id != 29871


def test_bf16_load_keeps_rotary_frequencies_in_float32(tiny):
    """As ``from_pretrained(torch_dtype=bfloat16)`` in the reference: weights bf16, inv_freq float32."""
    model = load_openvla(tiny, dtype=torch.bfloat16)
    assert {p.dtype for p in model.parameters()} == {torch.bfloat16}
    assert model.language_model.model.rotary_emb.inv_freq.dtype == torch.float32
    tokens = model.predict_tokens([torch.tensor([1, 5, 6])], torch.zeros(1, 6, 224, 224))
    assert tokens.shape == (1, 7)


def test_tiny_checkpoint_is_deterministic(tiny, tmp_path):
    again = make_tiny_checkpoint(tmp_path / "again", seed=0)
    a, b = load_file(str(tiny / "model.safetensors")), load_file(str(again / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_text_config_defaults_are_transformers_4_40_1():
    effective = text_config_effective({"hidden_size": 64, "num_attention_heads": 4, "torch_dtype": "float32"})
    assert effective["rms_norm_eps"] == 1e-6 and effective["max_position_embeddings"] == 2048
    assert effective["rope_theta"] == 10000.0 and effective["num_key_value_heads"] == 4
    assert "torch_dtype" not in effective


# ------------------------------------------------------------------------------ failures


def edit_config(folder, **changes):
    config = json.loads((folder / "config.json").read_text())
    for key, value in changes.items():
        if key in config["text_config"]:
            config["text_config"][key] = value
        else:
            config[key] = value
    (folder / "config.json").write_text(json.dumps(config))


def one_line(error: pytest.ExceptionInfo) -> str:
    message = str(error.value)
    assert "\n" not in message
    return message


def test_missing_config(copy):
    (copy / "config.json").unlink()
    with pytest.raises(UserError, match="config.json") as e:
        load_openvla(copy)
    one_line(e)


def test_missing_weights(copy):
    (copy / "model.safetensors").unlink()
    with pytest.raises(UserError, match="no model.safetensors") as e:
        load_openvla(copy)
    one_line(e)


def test_missing_shard(copy):
    index = {"weight_map": {"projector.fc1.weight": "model-00001-of-00002.safetensors"}}
    (copy / "model.safetensors.index.json").write_text(json.dumps(index))
    with pytest.raises(UserError, match="shard missing"):
        load_openvla(copy)


def test_missing_tensor(copy):
    tensors = load_file(str(copy / "model.safetensors"))
    del tensors["projector.fc2.bias"]
    save_file(tensors, str(copy / "model.safetensors"))
    with pytest.raises(UserError, match="lacks 1 tensors, e.g. projector.fc2.bias") as e:
        load_openvla(copy)
    one_line(e)


def test_shape_mismatch(copy):
    edit_config(copy, intermediate_size=96)
    with pytest.raises(UserError, match=r"mlp\.\w+_proj\.weight has shape \[\d+, \d+\] but the config implies") as e:
        load_openvla(copy)
    one_line(e)


def test_unsupported_architecture(copy):
    edit_config(copy, arch_specifier="gelu-mlp")
    with pytest.raises(UserError, match="arch_specifier"):
        load_openvla(copy)


def test_unknown_unnorm_key(tiny):
    model = load_openvla(tiny)
    with pytest.raises(UserError, match="known unnorm keys: libero_10, libero_goal, libero_object, libero_spatial") as e:
        model.predict_action([torch.tensor([1])], torch.zeros(1, 6, 224, 224), unnorm_key="libero_90")
    one_line(e)


def test_no_noops_key_fallback():
    stats = {"libero_goal_no_noops": {}}
    assert resolve_unnorm_key(stats, "libero_goal") == "libero_goal_no_noops"
    assert resolve_unnorm_key({"libero_goal": {}, **stats}, "libero_goal") == "libero_goal"


def test_libero_90_has_no_released_checkpoint():
    with pytest.raises(UserError, match="no released openvla checkpoint for libero_90") as e:
        build_any_policy(build_spec(suite="90", model="openvla", tasks=(0,), trials=1))
    one_line(e)


def test_offline_hub_id_not_cached(preset, monkeypatch, tmp_path):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(hf_constants, "HF_HUB_CACHE", str(tmp_path))
    with pytest.raises(UserError, match="'openvla/openvla-7b-finetuned-libero-goal' is not in the Hugging Face cache") as e:
        build_any_policy(build_spec(suite="goal", model="openvla", tasks=(0,), trials=1))
    one_line(e)


def test_neither_folder_nor_hub_id(tmp_path):
    with pytest.raises(UserError, match="neither a folder nor a Hugging Face hub id"):
        load_openvla(tmp_path / "missing" / "folder")


# ----------------------------------------------------------------------------- processor


def test_prompt_and_empty_token(tiny):
    processor = PrismaticProcessor.from_pretrained(tiny)
    assert prompt_for("Open The Drawer") == "In: What action should the robot take to open the drawer?\nOut:"
    (ids,) = processor.input_ids(["Open the drawer"])
    assert int(ids[0]) == 1 and int(ids[-1]) == processor.empty_token_id
    assert processor.tokenizer.decode(ids[1:-1]) == prompt_for("open the drawer")


def test_image_normalization_from_preprocessor_config(tiny, tmp_path):
    stored = ImageProcessor.from_pretrained(tiny)
    assert stored.means[0] == (0.484375, 0.455078125, 0.40625)  # bf16-rounded, as released
    assert stored.stds[1] == (0.5, 0.5, 0.5)
    assert ImageProcessor.from_pretrained(tmp_path) == ImageProcessor()  # reference defaults
    image = np.full((224, 224, 3), 255, dtype=np.uint8)
    pixels = stored([image])
    assert pixels.shape == (1, 6, 224, 224)
    np.testing.assert_allclose(pixels[0, 3:].numpy(), 1.0)
    np.testing.assert_allclose(pixels[0, 0, 0, 0].item(), (1 - 0.484375) / 0.228515625, rtol=1e-6)


# ------------------------------------------------------------------------------ decoding


def test_token_to_bin_maths():
    centers = (np.linspace(-1, 1, 256)[:-1] + np.linspace(-1, 1, 256)[1:]) / 2
    tokens = np.array([31999, 31744, 31872, 100, 32063])
    np.testing.assert_allclose(tokens_to_normalized(tokens, 32000), centers[[0, 254, 127, 254, 0]])


def test_gripper_postprocessing():
    actions = np.array([[0, 0, 0, 0, 0, 0, 0.9], [0, 0, 0, 0, 0, 0, 0.1]])
    np.testing.assert_array_equal(postprocess_gripper(actions)[:, -1], [-1.0, 1.0])  # 1 = open -> -1


# -------------------------------------------------------------------------------- policy


def test_policy_acts_in_one_batch(tiny):
    spec = build_spec(suite="goal", model="openvla", tasks=(0,), trials=1, checkpoint=str(tiny), ivra=True)
    policy = build_any_policy(spec)  # the default device, "auto"
    assert isinstance(policy, OpenVLAPolicy)
    assert policy.cameras == ("agentview",) and policy.image_size == 256 and policy.unnorm_key == "libero_goal"
    rng = np.random.default_rng(3)
    frames = [{"agentview": rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)} for _ in range(2)]
    policy.reset(0, seed=1)
    actions = policy.act([0, 1], frames, ["open the top drawer", "put the cream cheese in the bowl"])
    assert actions.shape == (2, 7) and actions.dtype == np.float64
    assert set(np.abs(actions[:, -1])) == {1.0}
    policy.close()


def test_unknown_model_setting(tiny, preset):
    bad = replace(preset, model={"center_crop": True, "crop_scale": 0.8})
    with pytest.raises(UserError, match="crop_scale"):
        build_policy(bad, suite=load_suite("goal"), checkpoint=Checkpoint(tiny, True), ivra=preset.ivra,
                     device=torch.device("cpu"))


@pytest.mark.parametrize("content, message", [
    ([], "must hold a JSON object, got list"),
    ({"image_sizes": ["abc", 224]}, "image_sizes"),
])
def test_malformed_config_is_one_line(copy, content, message):
    if isinstance(content, dict):
        config = json.loads((copy / "config.json").read_text())
        config.update(content)
        content = config
    (copy / "config.json").write_text(json.dumps(content))
    with pytest.raises(UserError, match=message) as e:
        load_openvla(copy)
    one_line(e)
