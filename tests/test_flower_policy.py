"""FLOWER as a LIBERO policy: chunking, batching, seeded noise and IVRA, on a tiny checkpoint."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from libero_ivra.errors import UserError
from libero_ivra.options import ExecutionOptions
from libero_ivra.policies import build_policy
from libero_ivra.policies.flower import FLOWERPolicy, load_flower, load_tokenizer, make_tiny_checkpoint, visual_patch_starts
from libero_ivra.policies.flower.policy import policy_prompt
from libero_ivra.presets import IVRAConfig, load_policy_preset
from libero_ivra.spec import build_spec

INSTRUCTIONS = ["open the middle drawer of the cabinet", "put the bowl on the plate"]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    return make_tiny_checkpoint(tmp_path_factory.mktemp("flower") / "tiny", seed=0)


@pytest.fixture(scope="module")
def preset():
    return load_policy_preset("flower")


def flower_policy(checkpoint, ivra: IVRAConfig) -> FLOWERPolicy:
    spec = build_spec(suite="goal", model="flower", tasks=(0,), trials=1, checkpoint=str(checkpoint))
    return build_policy(dataclasses.replace(spec, ivra=ivra), ExecutionOptions(device="cpu"))


@pytest.fixture
def policy(checkpoint, preset) -> FLOWERPolicy:
    return flower_policy(checkpoint, preset.ivra)


def frames(seed: int, n: int = 2, size: int = 224) -> list[dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    cams = ("agentview", "robot0_eye_in_hand")
    return [{c: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for c in cams} for _ in range(n)]


def ivra_policy(checkpoint, preset, **changes) -> FLOWERPolicy:
    ivra = dataclasses.replace(preset.ivra, enabled=True, **changes)
    return flower_policy(checkpoint, ivra)


def test_preset_wiring(policy):
    assert policy.cameras == ("agentview", "robot0_eye_in_hand") and policy.image_size == 224
    assert policy.chunk == 10 and policy.sampling_steps == 4
    assert policy.model.ivra.enabled is False
    assert policy_prompt("x") == "Agent Type: 1-arm Franka Panda, Action Space: Delta End-Effector,  Task Instruction: x"


def test_prompt_tokenization(policy):
    ids, mask = policy.tokenize(INSTRUCTIONS)
    assert ids.shape[0] == 2 and ids[0, 0] == 0 and mask.sum(1).tolist()[0] > mask.sum(1).tolist()[1]
    assert ids[1, mask[1].sum() - 1] == 2 and (ids[1][~mask[1]] == 1).all()  # </s>, then <pad>
    long_ids, long_mask = policy.tokenize(["pick up the bowl " * 40])
    assert long_ids.shape[1] == 77 and long_ids[0, -1] == 2 and long_mask.all()


def test_chunks_run_open_loop_and_replan_every_ten_steps_per_slot(policy):
    calls = []
    predict = policy.predict_chunks

    def spy(slots, f, i):
        chunks = predict(slots, f, i)
        calls.append((list(slots), chunks))
        return chunks

    policy.predict_chunks = spy
    obs = frames(0)
    policy.reset(0, seed=11)
    executed = {0: [], 1: []}
    for step in range(25):
        if step == 3:
            policy.reset(1, seed=12)
        slots = [0, 1] if step >= 3 else [0]
        actions = policy.act(slots, obs[: len(slots)], INSTRUCTIONS[: len(slots)])
        for s, a in zip(slots, actions):
            executed[s].append(a)
    assert [c[0] for c in calls] == [[0], [1], [0], [1], [0], [1]]
    plan_steps = {0: [0, 10, 20], 1: [3, 13, 23]}
    for slot, steps in plan_steps.items():
        chunks = [chunk[0] for slots, chunk in calls if slots == [slot]]
        expected = np.concatenate(chunks)[: len(executed[slot])]
        assert np.array_equal(np.stack(executed[slot]), expected)  # the chunk, unchanged, in order
        assert len(chunks) == len(steps)
    assert np.abs(np.stack(executed[0])).max() <= 1.0


def test_batch_equals_single_given_the_same_noise(policy):
    obs = frames(1)
    for s, seed in enumerate((5, 6)):
        policy.reset_slot(s, seed)
    batched = policy.predict_chunks([0, 1], obs, INSTRUCTIONS)  # different prompt lengths: padded
    singles = []
    for s, seed in enumerate((5, 6)):
        policy.reset_slot(s, seed)
        singles.append(policy.predict_chunks([s], obs[s : s + 1], INSTRUCTIONS[s : s + 1])[0])
    # float32 reductions over padded vs unpadded keys, through 4 Euler steps
    np.testing.assert_allclose(batched, np.stack(singles), rtol=0, atol=2e-5)
    assert batched.shape == (2, 10, 7) and batched.dtype == np.float64


def test_seeded_noise_is_reproducible_and_per_slot(policy):
    obs = frames(2)
    policy.reset_slot(0, 42)
    first = policy.predict_chunks([0], obs[:1], INSTRUCTIONS[:1])
    second_chunk = policy.predict_chunks([0], obs[:1], INSTRUCTIONS[:1])
    policy.reset_slot(0, 42)
    assert np.array_equal(policy.predict_chunks([0], obs[:1], INSTRUCTIONS[:1]), first)
    assert not np.array_equal(second_chunk, first)  # the generator advances within an episode
    policy.reset_slot(0, 43)
    assert not np.array_equal(policy.predict_chunks([0], obs[:1], INSTRUCTIONS[:1]), first)
    policy.reset_slot(3, 42)
    policy.reset_slot(7, 1)
    noise = policy.noise([7, 3])
    policy.reset_slot(0, 42)
    assert torch.equal(noise[1], policy.noise([0])[0])


def test_ivra_off_and_lambda_zero_are_bit_identical(checkpoint, preset, policy):
    obs = frames(3)
    zero = ivra_policy(checkpoint, preset, lam=0.0)
    on = ivra_policy(checkpoint, preset)
    outs = []
    for p in (policy, zero, on):
        for s, seed in enumerate((9, 10)):
            p.reset_slot(s, seed)
        outs.append(p.predict_chunks([0, 1], obs, INSTRUCTIONS))
    assert zero.model.ivra.enabled and zero.model.ivra.layers == (11,)
    assert np.array_equal(outs[0], outs[1])
    assert not np.array_equal(outs[0], outs[2])


def mixed_positions(model, pixels, ids) -> list[int]:
    """Sequence positions whose encoder output IVRA changes."""
    with torch.no_grad():
        on = model.encode_observations(pixels, ids).features
        ivra = model.ivra
        model.configure_ivra(IVRAConfig())
        off = model.encode_observations(pixels, ids).features
        model.configure_ivra(ivra)
    return torch.nonzero((on - off).abs().amax(dim=(0, 2)) > 0).flatten().tolist()


@pytest.mark.parametrize("size, grid", [(112, 4), (224, 7)])
def test_ivra_spans_exclude_the_pooled_tokens(checkpoint, tmp_path, size, grid):
    folder = tmp_path / f"tiny{size}"
    folder.mkdir()
    for name in ("model.safetensors", "florence2_config.json", "tokenizer.json"):
        (folder / name).write_bytes((checkpoint / name).read_bytes())
    (folder / "config.yaml").write_text((checkpoint / "config.yaml").read_text().replace("size: 112", f"size: {size}"))
    model, _ = load_flower(str(folder))
    assert model.config.transform.size == size and model.grid() == grid
    n = grid * grid
    starts = visual_patch_starts(grid, 2)
    assert starts == {4: [1, 18], 7: [1, 51]}[grid]
    model.configure_ivra(IVRAConfig(enabled=True, layers=(11,), position="output", lam=0.2, source="davit_keys",
                                    clip_negative=False))
    pixels = model.preprocess(torch.from_numpy(np.stack([[f[c] for c in f] for f in frames(4, n=1)])))
    ids = torch.tensor([load_tokenizer(folder).encode(policy_prompt(INSTRUCTIONS[0])).ids])
    patches = list(range(1, 1 + n)) + list(range(2 + n, 2 + 2 * n))
    assert mixed_positions(model, pixels, ids) == patches
    # The stage-output source, with the paper's clipping, mixes exactly the patch tokens too.
    model.configure_ivra(IVRAConfig(enabled=True, layers=(11,), position="output", lam=0.2, source="davit_output"))
    assert mixed_positions(model, pixels, ids) == patches


def test_the_preset_reproduces_the_released_ivra_setting(checkpoint, preset, tmp_path):
    assert preset.ivra.spans == "released" and preset.ivra.layers == (-1,)
    assert (preset.ivra.position, preset.ivra.lam, preset.ivra.source, preset.ivra.clip_negative) == (
        "output", 0.2, "davit_keys", False)
    model = ivra_policy(checkpoint, preset).model
    assert model.ivra.layers == (len(model.vlm.encoder.layers) - 1,) == (11,)
    pixels = model.preprocess(torch.from_numpy(np.stack([[f[c] for c in f] for f in frames(4, n=1)])))
    ids = torch.tensor([load_tokenizer(checkpoint).encode(policy_prompt(INSTRUCTIONS[0])).ids])
    n = model.grid() ** 2
    # The released overlay's spans [0, N) and [N, 2N): pooled tokens in, last wrist patches out.
    assert mixed_positions(model, pixels, ids) == list(range(2 * n))
    model.configure_ivra(dataclasses.replace(preset.ivra, enabled=True, spans="patches"))
    assert mixed_positions(model, pixels, ids) == list(range(1, 1 + n)) + list(range(2 + n, 2 + 2 * n))


def test_spans_reach_the_spec_hash_and_the_report_text(checkpoint):
    from libero_ivra.spec import policy_text

    common = dict(suite="goal", model="flower", checkpoint=str(checkpoint), ivra=True, flow_embedding_source="checkpoint")
    released = build_spec(**common)
    patches = build_spec(**common, ivra_spans="patches")
    assert released.policy_config()["ivra"]["spans"] == "released" and patches.ivra.spans == "patches"
    assert released.policy_hash != patches.policy_hash
    assert policy_text("flower", released.ivra) == (
        "flower + IVRA (layers -1, output, lambda 0.2, davit_keys, no clip, released spans)")
    with pytest.raises(UserError, match="spans"):
        build_spec(suite="goal", model="flower", ivra=True, ivra_spans="pooled")


def test_openvla_refuses_the_released_spans(tmp_path):
    from libero_ivra.policies.openvla import build_policy as build_openvla
    from libero_ivra.hub import Checkpoint

    openvla = load_policy_preset("openvla")
    ivra = dataclasses.replace(openvla.ivra, enabled=True, spans="released")
    spec = build_spec(suite="goal", model="openvla", checkpoint=str(tmp_path))
    with pytest.raises(UserError, match="OpenVLA IVRA spans must be 'patches'"):
        build_openvla(openvla, suite=spec.suite, checkpoint=Checkpoint(tmp_path, True), ivra=ivra,
                      device=torch.device("cpu"))


def test_ivra_settings_are_validated(checkpoint, preset):
    with pytest.raises(UserError, match="source"):
        ivra_policy(checkpoint, preset, source="dino:-2")
    with pytest.raises(UserError, match="out of range"):
        ivra_policy(checkpoint, preset, layers=(12,))
    assert ivra_policy(checkpoint, preset, layers=(-1,), position="P3").model.ivra.position == "P3"


def test_build_policy_needs_a_checkpoint(checkpoint):
    spec = build_spec(suite="goal", model="flower", tasks=(0,), trials=1, checkpoint=str(checkpoint))
    spec = dataclasses.replace(spec, checkpoint=None, suite=dataclasses.replace(spec.suite, benchmark="libero_unknown"))
    with pytest.raises(UserError, match="no released flower checkpoint for libero_unknown"):
        build_policy(spec)


def test_truncated_weights_are_one_line(checkpoint, tmp_path):
    import shutil

    folder = tmp_path / "truncated"
    shutil.copytree(checkpoint, folder)
    weights = folder / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    with pytest.raises(UserError, match="model.safetensors is damaged or incomplete") as e:
        load_flower(str(folder))
    assert "\n" not in str(e.value)
