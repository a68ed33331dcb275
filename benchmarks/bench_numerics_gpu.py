"""What fast numerics cost OpenVLA: action tokens that differ from strict decoding at batch 16.

On real LIBERO frames (the OpenVLA protocol's agentview, rotated, after the settle phase) and a
released checkpoint in bf16 on CUDA, the same samples are decoded three ways:
- strict: one sample per forward, FlashAttention-2 when installed (else eager): what a
  ``--numerics strict`` run does, batch-invariant;
- fast at batch B (default 16): one left-padded SDPA forward per batch of B samples, what a
  ``--numerics fast`` run does with B env slots;
- fast at batch 1: SDPA, one sample per forward, which separates the effect of batching from
  that of the attention kernel.
It prints the fraction of action tokens (and of samples with any token) where fast at batch B
differs from strict and from fast at batch 1, the wall time per decode, and the device name.

Frames: ``--frames render`` (default) renders libero_goal tasks 0-9, trials 0, 1, ... in turn
(needs LIBERO and EGL); ``--frames fixture`` takes the two 256x256 LIBERO renders of
``tests/fixtures/openvla_preprocess`` (agentview and wrist of libero_goal task 0), each paired
with every libero_goal instruction in turn.

``--tiny``: a CPU dry run on a tiny random checkpoint (float32), to check the script; its
figures say nothing about the real model. Without CUDA and without --tiny the script refuses.

Run: .venv/bin/python benchmarks/bench_numerics_gpu.py [--checkpoint DIR_OR_HUB_ID] [--samples 64]
     .venv/bin/python benchmarks/bench_numerics_gpu.py --tiny --frames fixture --samples 16
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from libero_ivra.errors import UserError
from libero_ivra.presets import load_policy_preset, load_suite
from libero_ivra.policies.openvla import OpenVLA, make_tiny_checkpoint
from libero_ivra import hub
from libero_ivra.policies.openvla import HUB_PATTERNS
from libero_ivra.policies.openvla.loading import load_config, load_from_folder
from libero_ivra.policies.openvla.modeling import numerics_attention
from libero_ivra.policies.prismatic.observation import libero_preprocess
from libero_ivra.policies.prismatic.processing import PrismaticProcessor

SUITE = "goal"
FIXTURE = Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "openvla_preprocess" / "preprocess.npz"


def rendered_frames(n: int) -> tuple[list[np.ndarray], list[str]]:
    """Agentview frames after the settle phase: tasks 0..9 of the suite, trials 0, 1, ... in turn."""
    from libero_ivra.sim.libero_env import LiberoTaskEnv
    from libero_ivra.sim.rendering import check_egl

    check_egl()
    protocol, suite = load_policy_preset("openvla").protocol, load_suite(SUITE)
    per_task = -(-n // suite.n_tasks)
    frames, instructions = [], []
    for task in range(suite.n_tasks):
        env = LiberoTaskEnv(suite.benchmark, task, protocol)
        try:
            for trial in range(per_task):
                obs = env.start(trial)
                for _ in range(protocol.wait_steps):
                    obs, _ = env.step(np.asarray(protocol.wait_action))
                frames.append(obs[protocol.cameras[0]])
                instructions.append(env.instruction)
        finally:
            env.close()
    order = sorted(range(len(frames)), key=lambda i: (i % per_task, i))  # interleave tasks
    return [frames[i] for i in order][:n], [instructions[i] for i in order][:n]


def fixture_frames(n: int) -> tuple[list[np.ndarray], list[str]]:
    """The fixture's two LIBERO renders, each with every instruction of the suite in turn."""
    from libero_ivra.sim.libero_env import task_infos

    data = np.load(FIXTURE)
    renders = [data["input_0"], data["input_1"]]  # already rotated 180 degrees
    texts = [t.instruction for t in task_infos(load_suite(SUITE).benchmark)]
    pairs = [(renders[i % 2], texts[(i // 2) % len(texts)]) for i in range(n)]
    return [p[0] for p in pairs], [p[1] for p in pairs]


def decode(model: OpenVLA, numerics: str, batch: int, ids: list[torch.Tensor], pixel_values: torch.Tensor):
    """Greedy tokens of all samples, ``batch`` per model call; and the mean wall time per call."""
    model.set_numerics(numerics)
    tokens, times = [], []
    for start in range(0, len(ids), batch):
        if model.device.type == "cuda":
            torch.cuda.synchronize()
        began = time.perf_counter()
        tokens.append(model.predict_tokens(ids[start : start + batch], pixel_values[start : start + batch]).cpu())
        if model.device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - began)
    return torch.cat(tokens), float(np.mean(times[1:] if len(times) > 1 else times))


def differ(a: torch.Tensor, b: torch.Tensor) -> str:
    tokens = (a != b).float()
    return (f"{100 * tokens.mean().item():.2f}% of {tokens.numel()} action tokens, "
            f"{100 * tokens.amax(dim=1).mean().item():.1f}% of {len(a)} samples")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", help="Checkpoint folder or hub id (default: the openvla preset's for "
                                             "libero_goal; the tiny one with --tiny).")
    parser.add_argument("--frames", choices=("render", "fixture"), default="render")
    parser.add_argument("--samples", type=int, default=64, help="Samples to decode (a multiple of --batch).")
    parser.add_argument("--batch", type=int, default=16, help="Samples per fast forward.")
    parser.add_argument("--tiny", action="store_true", help="CPU dry run on a tiny random checkpoint.")
    args = parser.parse_args(argv)
    if args.batch < 2 or args.samples < args.batch or args.samples % args.batch:
        raise UserError(f"--samples ({args.samples}) must be a multiple of --batch ({args.batch}), which must be >= 2")
    if not args.tiny and not torch.cuda.is_available():
        raise UserError("bench_numerics_gpu.py needs a CUDA GPU (--tiny runs a CPU dry run on a tiny random checkpoint)")
    device = torch.device("cpu" if args.tiny else "cuda")
    dtype = torch.float32 if args.tiny else torch.bfloat16
    if args.tiny:
        torch.set_num_threads(1)
        folder, local = make_tiny_checkpoint(Path(tempfile.mkdtemp(prefix="openvla_tiny_"))), True
    else:
        preset = load_policy_preset("openvla")
        checkpoint = hub.resolve(args.checkpoint or preset.checkpoint_for(load_suite(SUITE)), HUB_PATTERNS)
        folder, local = checkpoint.folder, checkpoint.local
    frames, instructions = (rendered_frames if args.frames == "render" else fixture_frames)(args.samples)
    model = load_from_folder(folder, load_config(folder, local), device=device, dtype=dtype)
    processor = PrismaticProcessor.from_pretrained(folder)
    ids = processor.input_ids(instructions)
    pixel_values = processor.pixel_values([libero_preprocess(f, crop=True) for f in frames])

    strict, t_strict = decode(model, "strict", args.batch, ids, pixel_values)
    fast, t_fast = decode(model, "fast", args.batch, ids, pixel_values)
    fast_alone, _ = decode(model, "fast", 1, ids, pixel_values)
    name = f"{torch.cuda.get_device_name(device)} (bf16)" if device.type == "cuda" else "CPU, tiny random checkpoint (float32)"
    print(f"device: {name}; torch {torch.__version__}")
    print(f"checkpoint: {args.checkpoint or folder}; frames: {args.frames}, {len(ids)} samples, "
          f"prompt lengths {min(map(len, ids))}-{max(map(len, ids))} tokens")
    print(f"strict attention: {numerics_attention('strict', device)}; fast: sdpa, batch {args.batch}")
    print(f"fast (batch {args.batch}) vs strict: {differ(fast, strict)}")
    print(f"fast (batch {args.batch}) vs fast (batch 1): {differ(fast, fast_alone)}")
    print(f"wall time per {args.batch} samples: strict {t_strict:.3f} s, fast {t_fast:.3f} s "
          f"({t_strict / t_fast:.1f}x)")


if __name__ == "__main__":
    try:
        main()
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
