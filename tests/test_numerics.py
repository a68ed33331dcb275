"""Numerics modes: strict decoding is batch-invariant to the bit, fast is not; the mode is a policy setting."""

from __future__ import annotations

import importlib.util
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
import torch
from planted_stores import add_run, open_store

from libero_ivra.cli import main
from libero_ivra.errors import UserError
from libero_ivra.policies import build_policy
from libero_ivra.policies.flower import make_tiny_checkpoint as make_tiny_flower
from libero_ivra.policies.oft import load_oft
from libero_ivra.policies.openvla import OpenVLA, load_openvla
from libero_ivra.policies.openvla import make_tiny_checkpoint as make_tiny_openvla
from libero_ivra.policies.prismatic.processing import PrismaticProcessor
from libero_ivra.options import ExecutionOptions
from libero_ivra.presets import load_policy_preset
from libero_ivra.report.compare import compare_runs
from libero_ivra.spec import build_spec
from libero_ivra.store import STORE_NAME, Store

# Three prompts of different lengths, so a batch is padded and each sample sits at another offset.
INSTRUCTIONS = [
    "open the middle drawer of the cabinet",
    "put the bowl on the stove",
    "turn on the stove and put the moka pot on it",
]

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def model_policy(model: str, checkpoint, numerics: str):
    spec = build_spec(suite="goal", model=model, tasks=(0,), trials=1, checkpoint=str(checkpoint), numerics=numerics)
    return build_policy(spec, ExecutionOptions(device="cpu"))


# ------------------------------------------------------------------------------------ OpenVLA


@pytest.fixture(scope="module")
def openvla_dir(tmp_path_factory):
    return make_tiny_openvla(tmp_path_factory.mktemp("openvla_numerics"))


@pytest.fixture(scope="module")
def openvla(openvla_dir) -> OpenVLA:
    return load_openvla(openvla_dir)


@pytest.fixture(scope="module")
def openvla_batch(openvla_dir):
    processor = PrismaticProcessor.from_pretrained(openvla_dir)
    rng = np.random.default_rng(3)
    images = [rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for _ in INSTRUCTIONS]
    ids = processor.input_ids(INSTRUCTIONS)
    assert len({len(i) for i in ids}) == len(ids)
    return ids, processor.pixel_values(images)


def decode_with_logits(model: OpenVLA, ids, pixel_values) -> tuple[torch.Tensor, torch.Tensor]:
    """Greedy tokens ``[B, 7]`` and the logits each token was chosen from ``[B, 7, V]``."""
    captured = []
    hook = model.language_model.lm_head.register_forward_hook(lambda _m, _i, out: captured.append(out[:, -1]))
    try:
        tokens = model.predict_tokens(ids, pixel_values)
    finally:
        hook.remove()
    rows, batch = torch.cat(captured), len(ids)
    if model.numerics == "strict":  # one sample after the other, 7 steps each
        return tokens, rows.view(batch, 7, -1)
    return tokens, rows.view(7, batch, -1).transpose(0, 1)  # 7 steps over the whole batch


def batched_and_alone(model: OpenVLA, numerics: str, ids, pixel_values):
    model.set_numerics(numerics)
    try:
        batched = decode_with_logits(model, ids, pixel_values)
        singles = [decode_with_logits(model, [i], pixel_values[b : b + 1]) for b, i in enumerate(ids)]
    finally:
        model.set_numerics("fast")
    return batched, tuple(torch.cat(parts) for parts in zip(*singles))


def test_openvla_strict_decodes_each_sample_bit_identically_in_any_batch(openvla, openvla_batch):
    (tokens, logits), (tokens_alone, logits_alone) = batched_and_alone(openvla, "strict", *openvla_batch)
    assert torch.equal(tokens, tokens_alone) and torch.equal(logits, logits_alone)
    ids, pixel_values = openvla_batch
    order = [2, 0, 1]  # other neighbours, other positions
    openvla.set_numerics("strict")
    try:
        tokens_shuffled, logits_shuffled = decode_with_logits(openvla, [ids[b] for b in order], pixel_values[order])
    finally:
        openvla.set_numerics("fast")
    assert torch.equal(logits_shuffled, logits[order]) and torch.equal(tokens_shuffled, tokens[order])


def test_openvla_fast_logits_depend_on_the_batch(openvla, openvla_batch):
    """The control: the left-padded batch changes the logits' bits (same tokens on this tiny model)."""
    (_, logits), (_, logits_alone) = batched_and_alone(openvla, "fast", *openvla_batch)
    assert not torch.equal(logits, logits_alone)
    torch.testing.assert_close(logits, logits_alone, rtol=0, atol=1e-2)


def test_openvla_strict_attention_is_eager_on_cpu(openvla):
    openvla.set_numerics("strict")
    try:
        assert openvla.language_model.config._attn_implementation == "eager"
    finally:
        openvla.set_numerics("fast")
    assert openvla.language_model.config._attn_implementation == "sdpa"


@pytest.mark.parametrize("numerics, attention", [("strict", "eager"), ("fast", "sdpa")])
def test_openvla_policy_takes_the_spec_numerics(openvla_dir, numerics, attention):
    policy = model_policy("openvla", openvla_dir, numerics)
    try:
        assert policy.model.numerics == numerics
        assert policy.model.language_model.config._attn_implementation == attention
    finally:
        policy.close()


# ------------------------------------------------------------------------------------- FLOWER


@pytest.fixture(scope="module")
def flower_dir(tmp_path_factory):
    return make_tiny_flower(tmp_path_factory.mktemp("flower_numerics") / "tiny", seed=0)


def flower_batched_and_alone(flower_dir, numerics: str) -> tuple[np.ndarray, np.ndarray]:
    policy = model_policy("flower", flower_dir, numerics)
    rng = np.random.default_rng(0)
    frames = [{c: rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for c in policy.cameras} for _ in INSTRUCTIONS]
    slots = list(range(len(INSTRUCTIONS)))
    for s in slots:
        policy.reset_slot(s, 100 + s)
    batched = policy.predict_chunks(slots, frames, INSTRUCTIONS)
    for s in slots:
        policy.reset_slot(s, 100 + s)
    alone = np.concatenate([policy.predict_chunks([s], frames[s : s + 1], INSTRUCTIONS[s : s + 1]) for s in slots])
    policy.close()
    return batched, alone


def test_flower_strict_chunks_are_bit_identical_in_any_batch(flower_dir):
    batched, alone = flower_batched_and_alone(flower_dir, "strict")
    assert batched.shape == (3, 10, 7)
    np.testing.assert_array_equal(batched, alone)


def test_flower_fast_batch_is_not_batch_invariant(flower_dir):
    """FLOWER's batched forward over right-padded prompts changes the actions' last bits on CPU."""
    batched, alone = flower_batched_and_alone(flower_dir, "fast")
    assert not np.array_equal(batched, alone)
    np.testing.assert_allclose(batched, alone, rtol=0, atol=1e-4)


# -------------------------------------------------------------------------------- OpenVLA-OFT


@pytest.fixture(scope="module")
def oft_chunks(tiny_checkpoints):
    """Normalised chunks of three samples: alone, in a strict batch, in a strict batch in another order,
    and in one fast (right-padded) batch."""
    policy = model_policy("oft", tiny_checkpoints / "oft", "strict")
    rng = np.random.default_rng(3)
    frames = [{"agentview": rng.integers(0, 256, (256, 256, 3), dtype=np.uint8),
               "robot0_eye_in_hand": rng.integers(0, 256, (256, 256, 3), dtype=np.uint8),
               "robot0_eef_pos": rng.uniform(-0.3, 0.3, 3) + [0, 0, 1], "robot0_eef_quat": np.array([1.0, 0, 0, 0]),
               "robot0_gripper_qpos": np.array([0.02, -0.02])} for _ in INSTRUCTIONS]
    ids = [policy.input_ids(text) for text in INSTRUCTIONS]
    assert len({len(i) for i in ids}) == len(ids)
    pixel_values, proprio = policy.pixel_values(frames), policy.proprio(frames)
    model, order = policy.model, [2, 0, 1]
    chunks = {
        "alone": torch.cat([model.predict_normalized([i], pixel_values[b : b + 1], proprio[b : b + 1])
                            for b, i in enumerate(ids)]),
        "strict": model.predict_normalized(ids, pixel_values, proprio),
        "strict_reordered": model.predict_normalized([ids[b] for b in order], pixel_values[order], proprio[order]),
    }
    model.set_numerics("fast")
    chunks["fast"] = model.predict_normalized(ids, pixel_values, proprio)
    policy.close()
    return chunks, order, (ids, pixel_values, proprio)


def test_oft_strict_chunks_are_bit_identical_alone_and_in_any_batch(oft_chunks):
    chunks, order, _ = oft_chunks
    assert chunks["alone"].shape == (3, 8, 7)
    assert torch.equal(chunks["strict"], chunks["alone"])
    assert torch.equal(chunks["strict_reordered"], chunks["alone"][order])


def test_oft_fast_batch_computes_batch_one_up_to_rounding(oft_chunks, tiny_checkpoints):
    """One right-padded forward, pad keys masked. In float32 its rounding differs from batch 1's, and this
    random 32-layer model amplifies that (measured up to 3.3e-3 on the chunk); in float64 the padded batch
    gives batch 1's chunk to 1e-12, so the padding itself changes nothing."""
    chunks, _, (ids, pixel_values, proprio) = oft_chunks
    assert not torch.equal(chunks["fast"], chunks["alone"])
    model = load_oft(tiny_checkpoints / "oft", dtype=torch.float64)
    model.set_numerics("fast")
    alone = torch.cat([model.predict_normalized([i], pixel_values[b : b + 1], proprio[b : b + 1]) for b, i in enumerate(ids)])
    torch.testing.assert_close(model.predict_normalized(ids, pixel_values, proprio), alone, rtol=0, atol=1e-12)


@pytest.mark.parametrize("numerics", ["strict", "fast"])
def test_oft_policy_takes_the_spec_numerics(tiny_checkpoints, numerics):
    policy = model_policy("oft", tiny_checkpoints / "oft", numerics)
    assert policy.model.numerics == numerics
    policy.close()


# ------------------------------------------------------------------------- settings and hashes


def test_model_presets_default_to_strict_and_plumbing_has_none():
    assert load_policy_preset("openvla").numerics == "strict"
    assert load_policy_preset("flower").numerics == "strict"
    assert load_policy_preset("oft").numerics == load_policy_preset("oft_combined").numerics == "strict"
    assert load_policy_preset("random").numerics is None
    assert "numerics" not in load_policy_preset("random").with_numerics("fast").model


def test_numerics_is_in_the_policy_hash(tmp_path):
    default = build_spec(suite="goal", model="openvla", checkpoint=str(tmp_path))
    strict = build_spec(suite="goal", model="openvla", checkpoint=str(tmp_path), numerics="strict")
    fast = build_spec(suite="goal", model="openvla", checkpoint=str(tmp_path), numerics="fast")
    assert default.policy_hash == strict.policy_hash and default.spec_hash == strict.spec_hash
    assert fast.policy_hash != strict.policy_hash and fast.spec_hash != strict.spec_hash
    assert fast.protocol_hash == strict.protocol_hash
    assert fast.policy_config()["model_settings"]["numerics"] == "fast"
    random = build_spec(suite="goal", model="random")
    assert build_spec(suite="goal", model="random", numerics="fast").spec_hash == random.spec_hash


def test_a_preset_file_without_numerics_gets_strict(tmp_path):
    text = resources.files("libero_ivra.presets").joinpath("policies/openvla.toml").read_text()
    (tmp_path / "mine.toml").write_text(text.replace('numerics = "strict"', ""))
    assert load_policy_preset(str(tmp_path / "mine.toml")).numerics == "strict"
    (tmp_path / "bad.toml").write_text(text.replace('numerics = "strict"', 'numerics = "exact"'))
    with pytest.raises(UserError, match="numerics must be strict or fast, got 'exact'"):
        load_policy_preset(str(tmp_path / "bad.toml"))


def test_runs_differing_in_numerics_are_refused_as_a_pair(tmp_path):
    store = open_store(tmp_path)

    def run(**kwargs):
        return add_run(store, build_spec(suite="goal", model="openvla", tasks=(0,), trials=3, checkpoint=str(tmp_path),
                                         **kwargs), lambda k: True)

    strict_off, strict_on, fast_on = run(), run(ivra=True), run(ivra=True, numerics="fast")
    assert compare_runs(store, strict_off, strict_on).a.numerics == "strict"
    with pytest.raises(UserError, match="differ in more than the policy configuration: numerics strict vs fast"):
        compare_runs(store, strict_off, fast_on)


def test_cli_rejects_an_unknown_numerics_mode(tmp_path, capsys):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exc:
        main(["run", "--suite", "goal", "--model", "openvla", "--tasks", "0", "--trials", "1", "--numerics", "exact",
              "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and len(err.splitlines()) == 1
    assert err == "error: --numerics must be strict or fast, got 'exact'"
    assert not (out / STORE_NAME).exists()


def test_cli_records_the_numerics_mode(openvla_dir, tmp_path, capsys):
    out = tmp_path / "out"
    main(["run", "--suite", "goal", "--model", "openvla", "--checkpoint", str(openvla_dir), "--tasks", "0",
          "--trials", "1", "--max-steps", "1", "--numerics", "fast", "--device", "cpu", "--out", str(out)])
    assert "fast numerics" in capsys.readouterr().out
    with Store.open(out / STORE_NAME) as store:
        (row,) = store.runs()
        assert row.spec["policy"]["model_settings"]["numerics"] == "fast"


# ------------------------------------------------------------------------------ GPU benchmark

BENCH = Path(__file__).resolve().parent.parent / "benchmarks" / "bench_numerics_gpu.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_numerics_gpu", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_gpu_benchmark_refuses_without_cuda(bench, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(UserError, match=r"^bench_numerics_gpu.py needs a CUDA GPU \(--tiny runs a CPU dry run"):
        bench.main([])


def test_gpu_benchmark_dry_run_on_the_tiny_checkpoint(bench, capsys):
    bench.main(["--tiny", "--frames", "fixture", "--samples", "4", "--batch", "2"])
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("device: CPU, tiny random checkpoint")
    assert "strict attention: eager; fast: sdpa, batch 2" in lines
    assert "fast (batch 2) vs strict: 0.00% of 28 action tokens, 0.0% of 4 samples" in lines
