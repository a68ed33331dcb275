"""Make the FLOWER layout streams shipped in libero_ivra/sim/layout_streams/ (one file per suite).

flower_eval_libero.py seeds once (seed_everything(0)) and runs every task of a suite in order,
so trial k of task t starts from the RNG state left by all earlier tasks. This replays that
stream (the env constructors for real, the resets with LIBERO's sampling step alone) and stores
the state after each task env's constructor; a run restores it and replays k resets.

    python benchmarks/make_layout_streams.py libero_goal libero_spatial ...   (about 1 min per 10 tasks)
"""

import sys
import time
from pathlib import Path

import numpy as np

from libero_ivra.presets import load_policy_preset
from libero_ivra.sim.layouts import flower_stream
from libero_ivra.sim.libero_env import LiberoTaskEnv, task_infos
from libero_ivra.sim.rendering import configure_headless

OUT = Path(__file__).resolve().parent.parent / "libero_ivra" / "sim" / "layout_streams"


def task_envs(benchmark: str, protocol):
    """A builder of each task's env, in suite order (the stream builds each when it reaches it)."""
    for info in task_infos(benchmark):
        yield lambda task_id=info.task_id: LiberoTaskEnv(benchmark, task_id, protocol)


def main(benchmarks: list[str]) -> None:
    configure_headless()
    protocol = load_policy_preset("flower").protocol
    OUT.mkdir(exist_ok=True)
    for benchmark in benchmarks:
        t0 = time.perf_counter()
        np.savez_compressed(OUT / f"flower_{benchmark}.npz", **flower_stream(protocol, task_envs(benchmark, protocol)))
        print(f"{benchmark}: {time.perf_counter() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
