"""Fixture displacement between trials under the reference layouts, and what the layout settings cost.

    python benchmarks/bench_layouts.py [trials]   (default 6 trials per task)

For every task of Spatial, Object, Goal and Long: the fixtures' poses of trials 0..trials-1 as
OpenVLA's loop samples them (env.seed(0), then one reset per trial), and the largest displacement
of any fixture versus trial 0. Then, on libero_goal task 0, in a fresh env: the start of trial 49
(49 replayed resets, then the reset) under the reference and the first layouts, and 49 replays.
"""

import sys
import time

import numpy as np

from libero_ivra.presets import load_policy_preset
from libero_ivra.sim.libero_env import LiberoTaskEnv, task_infos
from libero_ivra.sim.rendering import configure_headless


def fixture_poses(env) -> np.ndarray:
    inner = env._env.env
    return np.array([inner.sim.model.body_pos[inner.sim.model.body_name2id(f.root_body)] for f in inner.fixtures_dict.values()])


def displacement(benchmark: str, protocol, trials: int) -> list[float]:
    """Per task: the largest fixture displacement (cm) of trials 1.. versus trial 0."""
    out = []
    for info in task_infos(benchmark):
        env = LiberoTaskEnv(benchmark, info.task_id, protocol)
        try:
            poses = []
            for trial in range(trials):
                env.start(trial)
                poses.append(fixture_poses(env))
            out.append(max((100 * np.linalg.norm(p - poses[0], axis=1).max() for p in poses[1:]), default=0.0)
                       if poses[0].size else 0.0)
        finally:
            env.close()
    return out


def costs(protocol) -> None:
    from dataclasses import replace

    for label, proto in (("first", replace(protocol, layouts="first")), ("reference", protocol)):
        env = LiberoTaskEnv("libero_goal", 0, proto)  # fresh: no reset states reached yet
        try:
            t0 = time.perf_counter()
            env.start(49)
            print(f"start(trial 49), layouts {label}: {time.perf_counter() - t0:.2f} s")
            if label == "reference":
                t0 = time.perf_counter()
                env.replay_resets(49)
                print(f"49 replayed resets: {time.perf_counter() - t0:.2f} s")
        finally:
            env.close()


def main() -> None:
    configure_headless()
    trials = int(sys.argv[1]) if len(sys.argv) > 1 else 6
    protocol = load_policy_preset("openvla").protocol
    for benchmark in ("libero_spatial", "libero_object", "libero_goal", "libero_10"):
        per_task = displacement(benchmark, protocol, trials)
        moved = [d for d in per_task if d > 0]
        print(f"{benchmark}: max {max(per_task):.2f} cm, {len(moved)}/{len(per_task)} tasks move "
              f"({trials} trials each)", flush=True)
    costs(protocol)


if __name__ == "__main__":
    main()
