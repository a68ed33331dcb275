"""OpenVLA-OFT checkpoints as released: the files, their one-line failures, the policy a run builds."""

from __future__ import annotations

import dataclasses
import fnmatch
import json
import re
import shutil

import numpy as np
import pytest
import torch
from huggingface_hub import constants as hf_constants
from safetensors.torch import load_file

from libero_ivra.cli import main
from libero_ivra.errors import UserError
from libero_ivra.policies import build_policy
from libero_ivra.hub import Checkpoint
from libero_ivra.policies.oft import HUB_PATTERNS, OFTPolicy, load_oft
from libero_ivra.policies.oft import build_policy as build_oft
from libero_ivra.presets import load_policy_preset, load_suite
from libero_ivra.spec import build_spec

pytestmark = pytest.mark.usefixtures("torch_one_thread")

HEAD_FILES = ("action_head--0_checkpoint.pt", "proprio_projector--0_checkpoint.pt")
STATE = {"robot0_eef_pos": np.array([-0.2, 0.01, 1.1]), "robot0_eef_quat": np.array([0.999, 0.01, 0.04, 0.02]),
         "robot0_gripper_qpos": np.array([0.03, -0.03])}


@pytest.fixture(scope="module")
def tiny(tiny_checkpoints):
    return tiny_checkpoints / "oft"


@pytest.fixture()
def copy(tiny, tmp_path):
    """A throw-away copy of the tiny checkpoint to break."""
    return shutil.copytree(tiny, tmp_path / "checkpoint")


def policy_for(checkpoint, suite="goal", model="oft", **kwargs) -> OFTPolicy:
    """What ``run`` builds: the spec from the CLI's defaults, the device ``auto``."""
    return build_policy(build_spec(suite=suite, model=model, tasks=(0,), trials=1, checkpoint=str(checkpoint), **kwargs))


def frames(n: int, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    return [{"agentview": rng.integers(0, 256, (256, 256, 3), dtype=np.uint8),
             "robot0_eye_in_hand": rng.integers(0, 256, (256, 256, 3), dtype=np.uint8), **STATE} for _ in range(n)]


def one_line_error(call) -> str:
    with pytest.raises(UserError) as e:
        call()
    message = str(e.value)
    assert "\n" not in message
    return message


# ------------------------------------------------------------------------------ the files


def test_tiny_checkpoint_has_the_released_layout(tiny):
    names = {p.name for p in tiny.iterdir()}
    assert {"config.json", "model.safetensors", "dataset_statistics.json", "preprocessor_config.json",
            "tokenizer.json", *HEAD_FILES} <= names
    keys = set(load_file(str(tiny / "model.safetensors")))
    assert "vision_backbone.featurizer.blocks.0.ls1.scale_factor" in keys and "language_model.lm_head.weight" in keys
    assert not any(k.startswith(("action_head", "proprio_projector")) for k in keys)
    head = torch.load(tiny / HEAD_FILES[0], weights_only=True)
    assert "module.model.mlp_resnet_blocks.1.ffn.0.weight" in head and all(k.startswith("module.") for k in head)
    statistics = json.loads((tiny / "dataset_statistics.json").read_text())
    assert set(statistics) == {f"libero_{s}_no_noops" for s in ("spatial", "object", "goal", "10")}
    assert len(statistics["libero_goal_no_noops"]["proprio"]["q99"]) == 8
    assert len(load_oft(tiny).language_model.model.layers) == 32  # the paper's IVRA layer 20 exists


def test_hub_snapshots_fetch_the_heads_and_no_code():
    released = ["config.json", "model-00001-of-00004.safetensors", "model.safetensors.index.json", "tokenizer.model",
                "dataset_statistics.json", "preprocessor_config.json", "action_head--150000_checkpoint.pt",
                "proprio_projector--300000_checkpoint.pt"]
    assert all(any(fnmatch.fnmatch(name, p) for p in HUB_PATTERNS) for name in released)
    assert not any(fnmatch.fnmatch("modeling_prismatic.py", p) for p in HUB_PATTERNS)


def test_bf16_load_keeps_rotary_frequencies_in_float32(tiny):
    model = load_oft(tiny, dtype=torch.bfloat16)
    assert {p.dtype for p in model.parameters()} == {torch.bfloat16}  # heads included
    assert model.language_model.model.rotary_emb.inv_freq.dtype == torch.float32


@pytest.mark.parametrize("breakage, message", [
    (lambda c: (c / "dataset_statistics.json").unlink(), "has no dataset_statistics.json"),
    (lambda c: (c / "dataset_statistics.json").write_text("{"), "dataset_statistics.json is not valid JSON"),
    (lambda c: (c / "dataset_statistics.json").write_text('{"libero_goal_no_noops": {"action": {}}}'),
     "libero_goal_no_noops action: q01 must list 7 values"),
    (lambda c: (c / "preprocessor_config.json").unlink(), "has no preprocessor_config.json"),
    (lambda c: (c / "tokenizer.json").unlink() or (c / "tokenizer_config.json").unlink(), "has no tokenizer"),
    (lambda c: (c / "model.safetensors").unlink(), "has no model.safetensors"),
    (lambda c: (c / HEAD_FILES[0]).unlink(), "expected one action_head--<step>_checkpoint.pt, found none"),
    (lambda c: shutil.copy(c / HEAD_FILES[0], c / "action_head--9_checkpoint.pt"),
     "found action_head--0_checkpoint.pt, action_head--9_checkpoint.pt"),
    (lambda c: (c / HEAD_FILES[1]).write_bytes(b"not a zip"), "could not read proprio_projector--0_checkpoint.pt"),
    (lambda c: torch.save({"module.fc1.weight": object()}, c / HEAD_FILES[1]),
     "could not read proprio_projector--0_checkpoint.pt: it holds objects other than tensors, which are never "
     r"unpickled \(.*GLOBAL"),
    (lambda c: torch.save({"module.fc1.weight": torch.zeros(64, 8)}, c / HEAD_FILES[1]),
     "proprio_projector--0_checkpoint.pt: lacks 3 tensors, e.g. fc1.bias"),
    (lambda c: torch.save({**torch.load(c / HEAD_FILES[1]), "module.fc3.weight": torch.zeros(1)}, c / HEAD_FILES[1]),
     "unexpected tensor 'fc3.weight'"),
    (lambda c: torch.save({**torch.load(c / HEAD_FILES[1]), "module.fc1.weight": torch.zeros(64, 9)}, c / HEAD_FILES[1]),
     r"fc1.weight has shape \[64, 9\] but the config implies \[64, 8\]"),
], ids=["no-statistics", "statistics-not-json", "statistics-short", "no-preprocessor", "no-tokenizer", "no-weights",
        "no-action-head", "two-action-heads", "head-not-a-zip", "head-pickled-object", "head-missing-tensor",
        "head-unexpected-tensor", "head-shape"])
def test_a_wrong_or_missing_file_is_one_line(copy, breakage, message):
    breakage(copy)
    assert re.search(message, one_line_error(lambda: policy_for(copy)))


def test_a_head_saved_without_ddp_loads_the_same(tiny, copy):
    state = torch.load(copy / HEAD_FILES[0], weights_only=True)
    torch.save({k.removeprefix("module."): v for k, v in state.items()}, copy / HEAD_FILES[0])
    ours, released = load_oft(copy).action_head.state_dict(), load_oft(tiny).action_head.state_dict()
    assert all(torch.equal(ours[k], released[k]) for k in released)


def test_libero_90_and_a_missing_hub_checkpoint_are_one_line(monkeypatch, tmp_path):
    assert "no released oft checkpoint for libero_90" in one_line_error(
        lambda: build_policy(build_spec(suite="90", model="oft", tasks=(0,), trials=1)))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(hf_constants, "HF_HUB_CACHE", str(tmp_path))
    message = one_line_error(lambda: build_policy(build_spec(suite="goal", model="oft", tasks=(0,), trials=1)))
    assert message.startswith("checkpoint 'moojink/openvla-7b-oft-finetuned-libero-goal' is not in the Hugging Face cache")


# ------------------------------------------------------------------------------ the policy


def test_each_suite_unnormalises_with_its_own_statistics(copy):
    """The combined checkpoint: one entry per suite, found by the ``_no_noops`` fallback."""
    statistics = json.loads((copy / "dataset_statistics.json").read_text())
    statistics["libero_10_no_noops"] = json.loads(json.dumps(statistics["libero_10_no_noops"]))
    statistics["libero_10_no_noops"]["action"]["q99"][0] = 5.0
    (copy / "dataset_statistics.json").write_text(json.dumps(statistics))
    goal, long = (policy_for(copy, suite=s, model="oft_combined") for s in ("goal", "long"))
    assert (goal.unnorm_key, long.unnorm_key) == ("libero_goal_no_noops", "libero_10_no_noops")
    assert goal.action_stats["q99"][0] != long.action_stats["q99"][0] == 5.0
    assert goal.proprio_stats == statistics["libero_goal_no_noops"]["proprio"]


def test_policy_reads_both_cameras_and_the_state_and_executes_the_chunk_open_loop(tiny):
    policy = policy_for(tiny)
    assert isinstance(policy, OFTPolicy) and policy.model.dtype == torch.float32  # "auto" on a CPU machine
    assert policy.cameras == ("agentview", "robot0_eye_in_hand") and policy.image_size == 256
    assert policy.state_keys == ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
    observed = frames(2)
    instructions = ["open the top drawer", "put the bowl on the stove"]
    chunks = policy.predict_chunks([0, 1], observed, instructions)
    assert chunks.shape == (2, 8, 7) and set(np.abs(chunks[..., 6]).ravel()) == {1.0}
    policy.reset(0, seed=1)
    policy.reset(1, seed=2)
    steps = [policy.act([0, 1], observed if policy.observes_next(0) else [None, None], instructions) for _ in range(9)]
    np.testing.assert_array_equal(np.stack(steps[:8], axis=1), chunks)  # the whole chunk, open loop
    np.testing.assert_array_equal(steps[8], chunks[:, 0])  # then a new query on the same observation
    policy.close()


def test_preset_chunk_and_settings_are_checked(tiny):
    preset = load_policy_preset("oft")
    goal = load_suite("goal")

    def build(**changes):
        return build_oft(dataclasses.replace(preset, **changes), suite=goal, checkpoint=Checkpoint(tiny, True),
                         ivra=preset.ivra, device=torch.device("cpu"))

    policy = build(model={**preset.model, "chunk": 4})
    policy.reset(0, seed=0)
    policy.act([0], frames(1), ["open the top drawer"])
    for _ in range(3):
        assert not policy.observes_next(0)
        policy.act([0], [None], ["open the top drawer"])
    assert policy.observes_next(0)  # replans after 4 steps
    for model, message in [({**preset.model, "chunk": 9}, "chunk must be an integer in 1..8, got 9"),
                           ({**preset.model, "crop_scale": 0.8}, "unknown OpenVLA-OFT settings crop_scale")]:
        assert message in one_line_error(lambda: build(model=model))
    no_state = dataclasses.replace(preset.protocol, state=("robot0_eef_pos",))
    assert "the preset's state lacks robot0_eef_quat, robot0_gripper_qpos" in one_line_error(
        lambda: build(protocol=no_state))
    released = dataclasses.replace(preset.ivra, enabled=True, spans="released")
    assert "OpenVLA-OFT IVRA spans must be 'patches'" in one_line_error(
        lambda: build_oft(preset, suite=goal, checkpoint=Checkpoint(tiny, True), ivra=released,
                          device=torch.device("cpu")))


def test_make_tiny_oft_is_deterministic(tiny, tmp_path):
    main(["make-tiny", "oft", str(tmp_path / "tiny")])
    for name in ("model.safetensors", *HEAD_FILES, "dataset_statistics.json"):
        assert (tmp_path / "tiny" / name).read_bytes() == (tiny / name).read_bytes(), name
