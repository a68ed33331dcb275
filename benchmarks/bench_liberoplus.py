"""The simulator cost of LIBERO-Plus with the zero policy, and a full buildable pass projected per worker.

    python benchmarks/bench_liberoplus.py [STEPS]

Per built dimension, on the first buildable LIBERO-Goal task, with OpenVLA's protocol (agentview
256 px, read at every step): the env's build and first start (LIBERO-Plus runs one trial per task,
so every episode builds its env), and STEPS (default 20) zero-action steps rendered. Sensor noise
is timed per kind on a rendered frame (its cost is added to every step of a noise task). The
projection (an upper bound: every episode fails at its step limit; policy inference excluded):

    hours = sum over suites and dimensions of n_buildable x (start + (settle + max_steps) x (step + noise)) / 3600

with the noise kinds of each suite's noise tasks as they are. Divide by W for W workers on W free cores.
"""

from __future__ import annotations

import sys
import time
import numpy as np

from libero_ivra.presets import load_policy_preset, load_suite
from libero_ivra.presets.plus import BASE_SUITES, DIMENSIONS, plus_tasks
from libero_ivra.sim.libero_env import LiberoTaskEnv
from libero_ivra.sim.noise import add_noise, noise_kind, noise_rng

BUILT = [d for d in DIMENSIONS if any(t.buildable for t in plus_tasks(f"libero_goal_plus_{d}"))]


def main(steps: int = 20) -> None:
    protocol = load_policy_preset("openvla").protocol
    start_s, step_s, frame = {}, {}, None
    for dimension in BUILT:
        task = next(t for t in plus_tasks(f"libero_goal_plus_{dimension}") if t.buildable)
        t0 = time.perf_counter()
        env = LiberoTaskEnv(f"libero_goal_plus_{dimension}", task.task_id, protocol)
        env.noise = 0  # the noise is timed per kind below
        frames = env.start(0)
        start_s[dimension] = time.perf_counter() - t0
        t0 = time.perf_counter()
        for _ in range(steps):
            frames, _ = env.step(np.zeros(7), render=True)
        step_s[dimension] = (time.perf_counter() - t0) / steps
        frame = frames["agentview"]
        env.close()
        print(f"{dimension:>9}: build + start {start_s[dimension]:.2f} s, "
              f"rendered step {1000 * step_s[dimension]:.1f} ms",
              flush=True)
    noise_s = {}
    for n in range(1, 51, 10):  # one severity per kind: the kinds' costs differ far more than their severities'
        kind = noise_kind(n)[0]
        t0 = time.perf_counter()
        for rep in range(3):
            add_noise(frame, n + 4, noise_rng("bench", 0, 0, rep))
        noise_s[kind] = (time.perf_counter() - t0) / 3
        print(f"{kind:>13}: {1000 * noise_s[kind]:.0f} ms per frame (severity 5)", flush=True)
    hours, episodes = {d: 0.0 for d in BUILT}, {d: 0 for d in BUILT}
    for base in BASE_SUITES:
        suite_steps = protocol.wait_steps + load_suite(base).max_steps
        for dimension in BUILT:
            for task in (t for t in plus_tasks(f"{base}_plus_{dimension}") if t.buildable):
                per_step = step_s[dimension] + (noise_s[noise_kind(task.noise)[0]] if task.noise else 0.0)
                hours[dimension] += (start_s[dimension] + suite_steps * per_step) / 3600
                episodes[dimension] += 1
    print("\n| dimension | episodes | hours, one worker | episodes/h |\n|---|---|---|---|")
    for dimension in BUILT:
        print(f"| {dimension} | {episodes[dimension]:,} | {hours[dimension]:.1f} | "
              f"{episodes[dimension] / hours[dimension]:.1f} |")
    total_h, total = sum(hours.values()), sum(episodes.values())
    print(f"| **all** | **{total:,}** | **{total_h:.1f}** | **{total / total_h:.1f}** |")


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:]))
