"""Runner throughput against raw LIBERO stepping, measured in one run (``make bench``).

Prints:
- raw env steps/s: LIBERO's ``OffScreenRenderEnv`` stepped in this process with the cameras
  and render size of the ``zero`` preset, resets and settle phase included;
- the runner's env steps/s with the ``zero`` policy (scheduler, simulator worker processes,
  shared-memory frames, store commits) at workers=1 and workers=2, and their ratios;
- where the runner's loop time goes: the policy call versus waiting for the simulator.

The same episodes (task 0 of LIBERO-Goal, trials 0..EPISODES-1) are run everywhere. Env
construction is left out of every figure (it is paid once per worker and task). Timings on a
shared machine are noisy; the ratios, taken within one run, are the figures to quote.
"""

from __future__ import annotations

import os
import platform
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from libero_ivra.policies.plumbing import ZeroPolicy
from libero_ivra.presets import load_policy_preset
from libero_ivra.run.scheduler import LoopStats, evaluate
from libero_ivra.run.workers import ProcessPool
from libero_ivra.spec import BASE_SEED, EpisodeKey
from libero_ivra.store import Store

SUITE, TASK = "libero_goal", 0
EPISODES = 4
POLICY_STEPS = 15


def raw_steps_per_s(protocol) -> float:
    """Plain LIBERO env in this process: reset, initial state, settle phase, then zero actions."""
    from libero_ivra.sim.rendering import configure_headless

    configure_headless(egl_device=0)
    from libero.libero import benchmark, get_libero_path
    from libero.libero.envs import OffScreenRenderEnv

    suite = benchmark.get_benchmark_dict()[SUITE]()
    task = suite.get_task(TASK)
    init_states = suite.get_task_init_states(TASK)
    env = OffScreenRenderEnv(
        bddl_file_name=os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file),
        camera_heights=protocol.image_size, camera_widths=protocol.image_size, camera_names=list(protocol.cameras),
    )
    wait = list(protocol.wait_action)
    steps = 0
    started = time.monotonic()
    for trial in range(EPISODES):
        env.seed(protocol.env_seed)
        env.reset()
        env.set_init_state(init_states[trial])
        for _ in range(protocol.wait_steps + POLICY_STEPS):
            env.step(wait)
            steps += 1
    elapsed = time.monotonic() - started
    env.close()
    return steps / elapsed


def runner_run(protocol, workers: int, scratch: Path) -> tuple[float, LoopStats]:
    """Runner env steps/s over the same episodes, after a warm-up that builds every slot's env."""
    keys = [EpisodeKey(SUITE, TASK, t) for t in range(EPISODES)]
    store = Store.open(scratch / f"bench-w{workers}.sqlite", create=True)
    store.create_run("bench", {}, "-", "-", "-", {})
    with ProcessPool(protocol, n_slots=workers, n_workers=workers) as pool:
        evaluate(pool, ZeroPolicy(protocol), keys[:workers], max_steps=1, base_seed=BASE_SEED, on_episode=lambda r: None)
        steps = []

        def commit(rec):
            store.add_episode("bench", rec)
            steps.append(rec.steps + protocol.wait_steps)

        stats = evaluate(pool, ZeroPolicy(protocol), keys, max_steps=POLICY_STEPS, base_seed=BASE_SEED,
                         on_episode=commit)
    store.close()
    return sum(steps) / stats.wall_s, stats


def main() -> None:
    console = Console(width=120)
    protocol = load_policy_preset("zero").protocol
    machine = f"{platform.machine()} {os.cpu_count()} cores, {platform.platform()}"
    console.print(f"[bold]runner benchmark[/]: {SUITE} task {TASK}, {EPISODES} episodes x ({protocol.wait_steps} settle"
                  f" + {POLICY_STEPS} policy steps), {protocol.image_size}px {','.join(protocol.cameras)}; {machine}")
    with tempfile.TemporaryDirectory() as tmp:
        raw = raw_steps_per_s(protocol)
        w1, s1 = runner_run(protocol, 1, Path(tmp))
        w2, s2 = runner_run(protocol, 2, Path(tmp))

    table = Table(title="env steps per second (higher is better)")
    for col in ("measurement", "steps/s", "ratio", "policy call", "waiting for sim", "other"):
        table.add_column(col, justify="left" if col == "measurement" else "right")

    def fractions(s: LoopStats) -> list[str]:
        other = max(0.0, s.wall_s - s.policy_s - s.sim_s)
        return [f"{100 * x / s.wall_s:.2f}%" for x in (s.policy_s, s.sim_s, other)]

    table.add_row("raw LIBERO env, in process", f"{raw:.2f}", "1.00", "-", "-", "-")
    table.add_row("runner, zero policy, workers=1", f"{w1:.2f}", f"{w1 / raw:.2f} of raw", *fractions(s1))
    table.add_row("runner, zero policy, workers=2", f"{w2:.2f}", f"{w2 / w1:.2f}x workers=1", *fractions(s2))
    console.print(table)
    verdict = "meets" if w1 / raw >= 0.9 else "misses"
    console.print(f"workers=1 runner/raw = {w1 / raw:.2f} ({verdict} the 0.9 goal); workers=2 speedup = {w2 / w1:.2f}x")


if __name__ == "__main__":
    main()
