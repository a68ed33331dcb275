"""SmolVLA as a LIBERO policy: the processing path end to end against the fixture, chunk noise from
the episode seed and step, strict batch invariance, IVRA in the prefix pass, and one-line errors."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from libero_ivra.errors import UserError
from libero_ivra.policies.lerobot import chunk_noise
from libero_ivra.policies.smolvla import SmolVLAPolicy, load_smolvla
from libero_ivra.policies.smolvla import ivra as smolvla_ivra
from libero_ivra.presets import IVRAConfig, load_policy_preset

FIXTURE = Path(__file__).parent / "fixtures" / "smolvla_tiny"
STATE = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
PROMPTS = ["put the bowl on the plate", "open the middle drawer of the cabinet and put the bowl inside it", "turn on the stove"]


@pytest.fixture(scope="module")
def loaded(torch_one_thread):
    return load_smolvla(FIXTURE)


@pytest.fixture(scope="module")
def arrays():
    return np.load(FIXTURE / "inputs.npz"), np.load(FIXTURE / "expected.npz")


def policy(loaded, numerics="strict", ivra=IVRAConfig()) -> SmolVLAPolicy:
    return SmolVLAPolicy(loaded, load_policy_preset("smolvla").protocol, numerics=numerics, ivra=ivra)


def env_frames(inputs, i) -> dict:
    """What the environment layer hands over with rotate_180: the renders turned on both axes, and the state."""
    f = {"agentview": inputs["env_agentview_image_uint8"][i, ::-1, ::-1],
         "robot0_eye_in_hand": inputs["env_eye_in_hand_image_uint8"][i, ::-1, ::-1]}
    for key, name in zip(STATE, ("robot_state_eef_pos", "robot_state_eef_quat", "robot_state_gripper_qpos")):
        f[key] = inputs[name][i]
    return f


def test_tokenizer_matches_the_reference_tokens(loaded, arrays):
    inputs, _ = arrays
    p = policy(loaded)
    tokens, mask = p.tokens([str(t) for t in inputs["task"]])  # the "\n" is appended by the policy
    np.testing.assert_array_equal(tokens.numpy(), inputs["batched_lang_tokens"])
    assert mask.dtype == torch.bool and mask.all()


def test_env_actions_from_raw_observations_match_the_reference(loaded, arrays, monkeypatch):
    # Tolerance: 10x the fixture's env_actions float32 spread (2.9e-6), scaled by their magnitude <= 3.5
    # (the fixture's suggested 5e-4 is 170x); measured here: bit-identical.
    inputs, expected = arrays
    p = policy(loaded)
    for i in range(3):
        p.reset(i, seed=i)
    monkeypatch.setattr(p, "noise", lambda slots: torch.from_numpy(inputs["noise"][list(slots)]))
    frames = [env_frames(inputs, i) for i in range(3)]
    actions, observed = [], []
    for _ in range(10):
        actions.append(p.act([0, 1, 2], frames, [str(t) for t in inputs["task"]]))
        observed.append(p.observes_next(0))
    np.testing.assert_allclose(np.stack(actions, axis=1), expected["env_actions"], rtol=0, atol=10 * 2.9e-6 * 3.5)
    assert observed == [False] * 9 + [True]  # frames are read again only when the ten queued actions are spent


def test_noise_comes_from_the_episode_seed_and_the_step(loaded, arrays):
    inputs, _ = arrays
    p = policy(loaded)
    p.reset(5, seed=123)
    drawn = []
    real = p.noise
    p.noise = lambda slots: drawn.append([p._steps[s] for s in slots]) or real(slots)
    frames = [env_frames(inputs, 0)]
    for _ in range(11):
        p.act([5], frames, ["put the bowl on the plate"])
    assert drawn == [[0], [10]]  # a chunk at step 0, the next when the 10 queued actions are spent
    assert torch.equal(real([5]), chunk_noise(123, 11, (50, 32))[None])


def test_strict_chunks_are_bit_identical_alone_and_in_mixed_batches(loaded, arrays):
    inputs, _ = arrays
    p = policy(loaded, "strict")
    frames = [env_frames(inputs, i) for i in range(3)]
    noise = torch.stack([chunk_noise(i, 0, (50, 32)) for i in range(3)])
    with torch.inference_mode():
        alone = [p.sample([frames[i]], [PROMPTS[i]], noise[i:i + 1]) for i in range(3)]
    for order in ([0, 1, 2], [2, 0, 1]):
        for s in range(3):
            p.reset(s, seed=order[s])
        p.noise = lambda slots, order=order: noise[[order[s] for s in slots]]
        got = p.predict_chunks([0, 1, 2], [frames[i] for i in order], [PROMPTS[i] for i in order])
        for s, i in enumerate(order):
            np.testing.assert_array_equal(got[s], alone[i][0])
    fast = policy(loaded, "fast")
    fast.noise = lambda slots: noise
    got = fast.predict_chunks([0, 1, 2], frames, PROMPTS)  # one right-padded batch: close, not bit-identical
    np.testing.assert_allclose(got, np.concatenate(alone), atol=1e-3)


def test_ivra_mixes_only_visual_tokens_and_lambda_zero_changes_nothing(loaded, arrays):
    inputs, _ = arrays
    frames = [env_frames(inputs, 0)]
    noise = chunk_noise(0, 0, (50, 32))[None]
    off = policy(loaded).sample(frames, PROMPTS[:1], noise)
    ivra = IVRAConfig(enabled=True, layers=(2,), lam=0.0, source="vision_last")
    np.testing.assert_array_equal(policy(loaded, ivra=ivra).sample(frames, PROMPTS[:1], noise), off)
    on = policy(loaded, ivra=dataclasses.replace(ivra, lam=0.3)).sample(frames, PROMPTS[:1], noise)
    assert np.abs(on - off).max() > 1e-3
    features = [torch.randn(1, 1024, 32), torch.randn(1, 1024, 32)]
    hook = smolvla_ivra.prefix_hook(dataclasses.replace(ivra, lam=0.3), (2,), features, 4, 64)
    hidden = torch.randn(1, 141, 64)
    mixed = hook(2, "P0", hidden)
    assert torch.equal(mixed[:, 128:], hidden[:, 128:])  # language and state untouched
    assert not torch.equal(mixed[:, :128], hidden[:, :128])
    assert hook(1, "P0", hidden) is hidden and hook(2, "P2", hidden) is hidden
    # Pooling: token t is the mean of the 4 x 4 patch block (t // 8, t % 8) of the 32 x 32 grid.
    grid = torch.arange(1024.0).view(1, 1024, 1)
    pooled = smolvla_ivra.pooled_features(grid, 4)
    assert pooled[0, 9, 0].item() == np.mean([r * 32 + c for r in range(4, 8) for c in range(4, 8)])


def test_ivra_settings_smolvla_cannot_honour_are_one_line(loaded):
    with pytest.raises(UserError, match="layer 20 is out of range for a VLM with 4 layers"):
        policy(loaded, ivra=IVRAConfig(enabled=True, layers=(20,), source="vision_last"))
    with pytest.raises(UserError, match="source must be one of vision_last"):
        policy(loaded, ivra=IVRAConfig(enabled=True, layers=(2,), source="dino:-2"))


@pytest.mark.parametrize("damage, message", [
    (lambda d: (d / "policy_preprocessor.json").unlink(), "lacks policy_preprocessor.json"),
    (lambda d: shutil.rmtree(d / "smolvlm2_tiny"), "base VLM 'smolvlm2_tiny' is neither a folder nor a Hugging Face hub id"),
    (lambda d: (d / "config.json").write_text(json.dumps({**json.loads((d / "config.json").read_text()), "type": "pi05"})),
     "holds a LeRobot 'pi05' policy, not 'smolvla'"),
    (lambda d: (d / "config.json").write_text(json.dumps({**json.loads((d / "config.json").read_text()), "num_vlm_layers": 3})),
     "holds 18 weight\\(s\\) this model does not have: model.vlm_with_expert.lm_expert.layers.3"),
])
def test_a_damaged_checkpoint_is_one_line(tmp_path, damage, message):
    folder = tmp_path / "ckpt"
    shutil.copytree(FIXTURE, folder)
    damage(folder)
    with pytest.raises(UserError, match=message) as e:
        load_smolvla(folder)
    assert "\n" not in str(e.value)


def test_affinity_views_one_per_camera_on_the_token_grid(loaded, arrays):
    from libero_ivra.policies.smolvla.affinity import affinity_views

    inputs, _ = arrays
    ivra = IVRAConfig(enabled=True, layers=(2,), lam=0.3, source="vision_last")
    views = affinity_views(policy(loaded), env_frames(inputs, 0), "put the bowl on the plate", ivra)
    assert [v.name for v in views] == ["agentview", "robot0_eye_in_hand"]
    for v in views:
        assert v.grid == 8 and v.encoder.shape == (64, 32) and v.llm_off.shape == v.llm_on.shape == (64, 64)
        assert v.image.shape == (512, 512, 3) and v.image.dtype == np.uint8
        assert np.abs(v.llm_on - v.llm_off).max() > 1e-4
