"""IVRA overhead: forward latency of a Llama decoder with and without the injector.

CPU (default): 7B-shaped layers (hidden 4096, intermediate 11008, 32 heads), 2 of them,
random weights, float32, a 1024-token vocabulary (unused: the inputs are embeddings, as
OpenVLA feeds its projected patches). IVRA sits at layer 1, P0, lambda 0.3; the timed "on"
pass includes the affinity computation from random 1024-d patch features (DINOv2 width).
The 32-layer projection charges the IVRA cost once against 32 layers:
``extra / (32 * per_layer)``. Because a 2-layer end-to-end difference is close to the
timing noise, the IVRA cost is also timed on its own (the same hook on an identity block).

--gpu: bf16, the full 32-layer 7B shape, IVRA at layer 20, batch 1 and 16, CUDA timing.
--quick: a tiny configuration that only checks the script runs.

Run: .venv/bin/python benchmarks/bench_ivra.py [--quick | --gpu]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn
from transformers import LlamaConfig, LlamaModel

from libero_ivra.ivra import IVRAConfig, IVRAInjector, affinity_weights

PROJECTED_LAYERS = 32


@dataclass(frozen=True)
class Setup:
    name: str
    hidden: int
    intermediate: int
    heads: int
    layers: int
    ivra_layer: int
    patches: int
    text: int
    feature_dim: int
    batches: tuple[int, ...]
    repeats: dict[int, int]  # timed pairs per batch size
    dtype: torch.dtype
    device: str


CPU = Setup("cpu", 4096, 11008, 32, 2, 1, 256, 30, 1024, (1, 8), {1: 5, 8: 2}, torch.float32, "cpu")
QUICK = Setup("quick", 128, 256, 4, 2, 1, 64, 10, 32, (1, 4), {1: 3, 4: 3}, torch.float32, "cpu")
GPU = Setup("gpu", 4096, 11008, 32, 32, 20, 256, 30, 1024, (1, 16), {1: 30, 16: 20}, torch.bfloat16, "cuda")


def build_model(setup: Setup) -> LlamaModel:
    """A randomly initialised Llama decoder, created directly on its device and dtype."""
    config = LlamaConfig(hidden_size=setup.hidden, intermediate_size=setup.intermediate,
                         num_hidden_layers=setup.layers, num_attention_heads=setup.heads,
                         num_key_value_heads=setup.heads, vocab_size=1024)
    config._attn_implementation = "sdpa"
    default_dtype = torch.get_default_dtype()
    torch.set_default_dtype(setup.dtype)
    try:
        with torch.device(setup.device):
            model = LlamaModel(config)
    finally:
        torch.set_default_dtype(default_dtype)
    return model.eval()


def synchronise(setup: Setup) -> None:
    if setup.device == "cuda":
        torch.cuda.synchronize()


def timed(setup: Setup, fn: Callable[[], object]) -> float:
    synchronise(setup)
    start = time.perf_counter()
    fn()
    synchronise(setup)
    return time.perf_counter() - start


@dataclass
class Row:
    batch: int
    off: float
    on: float
    ivra_alone: float
    per_layer: float

    @property
    def ratio(self) -> float:
        return self.on / self.off

    def projected(self, extra: float) -> float:
        return extra / (PROJECTED_LAYERS * self.per_layer)


def measure(setup: Setup, model: LlamaModel, batch: int) -> Row:
    """Interleaved off/on forwards (median of each), plus the IVRA step timed on its own."""
    g = torch.Generator(device=setup.device).manual_seed(batch)
    length = setup.patches + setup.text
    embeds = torch.randn(batch, length, setup.hidden, generator=g, device=setup.device, dtype=setup.dtype)
    features = torch.randn(batch, 1, setup.patches, setup.feature_dim, generator=g, device=setup.device,
                           dtype=setup.dtype)
    starts = torch.ones(batch, 1, dtype=torch.long)  # the patches follow BOS, as in OpenVLA
    config = IVRAConfig(enabled=True, layers=(setup.ivra_layer,), position="P0", lam=0.3)

    def off() -> None:
        model(inputs_embeds=embeds, use_cache=False)

    def on(injector: IVRAInjector) -> None:
        with injector.visual_tokens(starts, affinity_weights(features)):
            model(inputs_embeds=embeds, use_cache=False)

    with torch.inference_mode():
        off()  # warm-up: allocations for this batch size
        offs, ons = [], []
        for _ in range(setup.repeats[batch]):
            offs.append(timed(setup, off))
            injector = IVRAInjector(model.layers, config)  # attached only for the "on" pass
            ons.append(timed(setup, lambda: on(injector)))
            injector.remove()
        alone = time_ivra_alone(setup, embeds, features, starts, config)
    t_off = statistics.median(offs)
    return Row(batch, t_off, statistics.median(ons), alone, t_off / setup.layers)


def time_ivra_alone(setup: Setup, embeds: torch.Tensor, features: torch.Tensor, starts: torch.Tensor,
                    config: IVRAConfig) -> float:
    """Affinity + hook + mix on the same hidden states, through a block that does nothing else."""
    identity = nn.ModuleList([nn.Identity()])
    injector = IVRAInjector(identity, IVRAConfig(**{**config.to_dict(), "layers": [0]}))

    def step() -> None:
        with injector.visual_tokens(starts, affinity_weights(features)):
            identity[0](embeds)

    step()
    elapsed = statistics.median(timed(setup, step) for _ in range(20))
    injector.remove()
    return elapsed


def report(setup: Setup, rows: list[Row]) -> None:
    machine = torch.cuda.get_device_name() if setup.device == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    print(f"\nIVRA overhead [{setup.name}] on {machine}, {str(setup.dtype).removeprefix('torch.')}, torch {torch.__version__}")
    print(f"Llama decoder: hidden {setup.hidden}, intermediate {setup.intermediate}, {setup.heads} heads, "
          f"{setup.layers} layers; {setup.patches} visual + {setup.text} text tokens; "
          f"IVRA at layer {setup.ivra_layer}, P0, lambda 0.3, {setup.feature_dim}-d features; "
          f"medians of {', '.join(f'{setup.repeats[b]} (batch {b})' for b in setup.batches)} interleaved pairs")
    header = (f"{'batch':>5} | {'off ms':>10} | {'on ms':>10} | {'on/off':>7} | {'IVRA alone ms':>13} | "
              f"{'32-layer proj. (end-to-end)':>27} | {'32-layer proj. (IVRA alone)':>27}")
    print(header)
    print("-" * len(header))
    for r in rows:
        print(f"{r.batch:>5} | {r.off * 1e3:>10.1f} | {r.on * 1e3:>10.1f} | {r.ratio:>7.4f} | "
              f"{r.ivra_alone * 1e3:>13.3f} | {r.projected(r.on - r.off):>+26.3%} | "
              f"{r.projected(r.ivra_alone):>+26.3%}")
    if setup.layers == PROJECTED_LAYERS:
        print("The model has all 32 layers, so on/off is itself the overhead; the projections use the same formula.")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="tiny smoke configuration")
    mode.add_argument("--gpu", action="store_true", help="bf16, 32 layers, batch 1 and 16 on CUDA")
    args = parser.parse_args(argv)
    setup = QUICK if args.quick else GPU if args.gpu else CPU
    if setup.device == "cuda" and not torch.cuda.is_available():
        print("bench_ivra --gpu needs a CUDA GPU, and torch sees none", file=sys.stderr)
        return 2
    torch.manual_seed(0)
    model = build_model(setup)
    report(setup, [measure(setup, model, batch) for batch in setup.batches])
    return 0


if __name__ == "__main__":
    sys.exit(main())
