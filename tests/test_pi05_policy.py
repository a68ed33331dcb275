"""π0.5 as a policy: IVRA in the prefix pass only, strict batch invariance, chunk noise from the episode
key and step, the tokenizer's one-line error, and a real LIBERO episode on LeRobot's protocol.

The IVRA and model checks use the pi05_tiny fixture's model (two Gemma layers; IVRA at layer 1);
the policy checks the session's tiny ``make-tiny pi05`` checkpoint (tests/conftest.py).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from libero_ivra.affinity import capture_block
from libero_ivra.errors import UserError
from libero_ivra.ivra import IVRAInjector, affinity_weights, ivra_mix
from libero_ivra.hub import Checkpoint
from libero_ivra.policies.lerobot.noise import chunk_noise
from libero_ivra.presets import IVRAConfig, load_policy_preset
from libero_ivra.spec import EpisodeKey, build_spec

FIXTURE = Path(__file__).parent / "fixtures" / "pi05_tiny"


@pytest.fixture(scope="module")
def fixture_model(torch_one_thread):
    from libero_ivra.policies.pi05.loading import load_model

    return load_model(FIXTURE).model


@pytest.fixture(scope="module")
def fixture_inputs():
    inputs, expected = np.load(FIXTURE / "inputs.npz"), np.load(FIXTURE / "expected.npz")
    images = torch.from_numpy(expected["s0_img_pre"])
    slots = torch.cat([images, -torch.ones(1, *images.shape[1:])])[None]
    return (slots, torch.from_numpy(expected["s0_img_mask"])[None], torch.from_numpy(inputs["s0_tokens"])[None],
            torch.from_numpy(inputs["s0_token_mask"])[None]), torch.from_numpy(inputs["s0_noise"])[None]


def prefix_layer_inputs(core, inputs, injector=None):
    """The input of each VLM layer during the prefix pass (with the injector's hooks, if any)."""
    layers = core.vlm.language_model.layers
    embs, pad, features = core.embed_prefix(*inputs)
    with capture_block(layers, 0, True) as first, capture_block(layers, 1, True) as second, \
            core.ivra_context(injector, features, inputs[1]):
        cache = core.prefix_pass(embs, pad)
    seen = [first[0], second[0]]  # [B, L, D] each
    return seen, features, cache


@torch.inference_mode()
def test_ivra_mixes_the_present_cameras_only_in_the_prefix_pass(fixture_model, fixture_inputs):
    inputs, noise = fixture_inputs
    ivra = IVRAConfig(enabled=True, layers=(1,), position="P0", lam=0.3, source="siglip_last")
    injector = IVRAInjector(fixture_model.vlm.language_model.layers, ivra)
    try:
        off, features, _ = prefix_layer_inputs(fixture_model, inputs)
        on, _, _ = prefix_layer_inputs(fixture_model, inputs, injector)
        assert torch.equal(off[0], on[0])  # the layer before IVRA's is untouched
        # Layer 1's input: each present camera's 256 tokens are mixed with that camera's own affinity ...
        weights = affinity_weights(features[:, :2], clip_negative=True)
        want = ivra_mix(off[1][:, :512].view(1, 2, 256, -1), weights, 0.3).view(1, 512, -1)
        assert torch.equal(on[1][:, :512], want)
        assert not torch.equal(on[1][:, :512], off[1][:, :512])
        # ... and the empty camera's rows and every text row are left bit for bit.
        assert torch.equal(on[1][:, 512:], off[1][:, 512:])
        # The mix reaches the expert through the KV cache: the chunk moves.
        plain = fixture_model.sample_actions(*inputs, noise)
        mixed = fixture_model.sample_actions(*inputs, noise, ivra=injector)
        assert (mixed - plain).abs().max() > 1e-3
        # The flow steps never run the VLM layers: the hooks see exactly one pass per chunk.
        with capture_block(fixture_model.vlm.language_model.layers, 1, True) as calls:
            fixture_model.sample_actions(*inputs, noise, ivra=injector)
        assert len(calls) == 1
    finally:
        injector.remove()


@torch.inference_mode()
def test_ivra_lambda_zero_is_bit_identical(fixture_model, fixture_inputs):
    inputs, noise = fixture_inputs
    injector = IVRAInjector(fixture_model.vlm.language_model.layers,
                            IVRAConfig(enabled=True, layers=(1,), lam=0.0, source="siglip_last"))
    try:
        assert torch.equal(fixture_model.sample_actions(*inputs, noise, ivra=injector),
                           fixture_model.sample_actions(*inputs, noise))
    finally:
        injector.remove()


# -- the policy on the tiny checkpoint ------------------------------------------------------------------

@pytest.fixture(scope="module")
def preset():
    return load_policy_preset("pi05")


def make_policy(folder, preset, numerics="strict", ivra=IVRAConfig()):
    from libero_ivra.policies import pi05
    from libero_ivra.presets import load_suite

    preset = preset.with_numerics(numerics)
    return pi05.build_policy(preset, suite=load_suite("goal"), checkpoint=Checkpoint(folder, True), ivra=ivra,
                             device=torch.device("cpu"))


def fake_frames(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    return {"agentview": rng.integers(0, 256, (256, 256, 3), dtype=np.uint8),
            "robot0_eye_in_hand": rng.integers(0, 256, (256, 256, 3), dtype=np.uint8),
            "robot0_eef_pos": rng.normal(size=3), "robot0_eef_quat": rng.normal(size=4) / 2,
            "robot0_gripper_qpos": rng.normal(size=2) / 100}


def test_preset_runs_as_published(preset):
    assert preset.kind == "pi05" and preset.model["n_action_steps"] == 10
    from libero_ivra.presets import load_suite

    suites = [load_suite(s) for s in ("spatial", "object", "goal", "long")]
    assert {preset.checkpoint_for(s) for s in suites} == {"lerobot/pi05_libero_finetuned"}
    assert preset.protocol.reference_loop == "lerobot" and preset.protocol.image_size == 256


def test_strict_chunks_are_batch_invariant(tiny_checkpoints, preset, torch_one_thread):
    policy = make_policy(tiny_checkpoints / "pi05", preset)
    tasks = ["open the drawer", "put the bowl on the plate and the cream cheese in the bowl", "turn on the stove"]
    frames = [fake_frames(i) for i in range(3)]
    for slot, seed in enumerate((11, 12, 13)):
        policy.reset(slot, seed)
    alone = [policy.predict_chunks([s], [frames[s]], [tasks[s]])[0] for s in range(3)]
    together = policy.predict_chunks([0, 1, 2], frames, tasks)
    reverse = policy.predict_chunks([2, 1, 0], frames[::-1], tasks[::-1])
    for s in range(3):
        assert np.array_equal(together[s], alone[s]) and np.array_equal(reverse[2 - s], alone[s])
    assert together.shape == (3, 10, 7) and not np.array_equal(alone[0], alone[1])
    # fast: one padded batch, the same chunks up to float32 rounding of batched products
    fast = make_policy(tiny_checkpoints / "pi05", preset, numerics="fast")
    for slot, seed in enumerate((11, 12, 13)):
        fast.reset(slot, seed)
    np.testing.assert_allclose(fast.predict_chunks([0, 1, 2], frames, tasks), together, atol=1e-4)


def test_chunk_noise_comes_from_the_episode_seed_and_step(tiny_checkpoints, preset):
    policy = make_policy(tiny_checkpoints / "pi05", preset)
    policy.reset(3, 1234)
    assert torch.equal(policy.noise([3])[0], chunk_noise(1234, 0, (50, 32)))
    frames = fake_frames(0)
    for _ in range(10):
        policy.act([3], [frames], ["open the drawer"])
    assert policy.observes_next(3)  # n_action_steps 10 executed open loop, then a new chunk
    assert torch.equal(policy.noise([3])[0], chunk_noise(1234, 10, (50, 32)))


def test_missing_tokenizer_is_one_line(tiny_checkpoints, preset, tmp_path):
    import shutil

    folder = tmp_path / "no_tokenizer"
    shutil.copytree(tiny_checkpoints / "pi05", folder)
    (folder / "tokenizer.json").unlink()
    with pytest.raises(UserError, match=r"gated PaliGemma tokenizer \(google/paligemma-3b-pt-224\): accept the "
                                        r"PaliGemma licence") as info:
        make_policy(folder, preset)
    assert "\n" not in str(info.value)


def test_real_episode_steps_see_the_env_observation(tiny_checkpoints, preset, torch_one_thread):
    """A LIBERO episode on LeRobot's protocol: the model is called on steps 0 and 10 only (10 actions open
    loop), each time with exactly the frames and robot state the env returned at that step."""
    from libero_ivra.policies.lerobot.observation import libero_state
    from libero_ivra.run.single import SingleEpisode

    policy = make_policy(tiny_checkpoints / "pi05", preset)
    calls = []
    inner = policy.inputs

    def recording(frames, instructions):
        batch = inner(frames, instructions)
        calls.append((frames[0], batch))
        return batch

    policy.inputs = recording
    key = EpisodeKey("libero_goal", 0, 0)
    returned = []
    with SingleEpisode(preset.protocol) as episode:
        started = episode.start(key)
        frames, instruction = started.frames, started.instruction
        policy.reset(0, key.seed())
        for step in range(12):
            action = policy.act([0], [frames], [instruction])[0]
            returned.append(frames)
            result = episode.step(action, observe=policy.observes_next(0))
            frames = result.frames
    assert [[k for k, r in enumerate(returned) if r is f] for f, _ in calls] == [[0], [10]]
    assert all(returned[k] is None for k in range(1, 10)) and returned[11] is None  # not rendered: not read
    for seen, batch in calls:
        assert seen["agentview"].shape == (256, 256, 3) and seen["robot0_eye_in_hand"].shape == (256, 256, 3)
        state = libero_state(seen["robot0_eef_pos"][None], seen["robot0_eef_quat"][None],
                             seen["robot0_gripper_qpos"][None])
        assert torch.equal(batch.state_norm, policy.processor.processors.normalizer.normalize("observation.state", state))
        assert batch.prompts[0].startswith(f"Task: {instruction}, State: ")
        # agentview is image slot 0: 256 -> 224 bilinear (square: no pad), then 2x - 1
        raw = torch.from_numpy(seen["agentview"]).permute(2, 0, 1)[None].float() / 255
        want = torch.nn.functional.interpolate(raw, size=(224, 224), mode="bilinear", align_corners=False) * 2 - 1
        np.testing.assert_allclose(batch.images[0, :1].numpy(), want.numpy(), atol=1e-6)
        assert batch.image_masks[0].tolist() == [True, True, False]
