"""Simulator throughput with rendering on demand, model loading, worker start-up (``make bench``).

Measured in one run, on LIBERO-Goal task 0, with plumbing policies that act like the models:
- FLOWER protocol (agentview + wrist 224², 5 settle steps): a fixed-action chunking policy that
  replans every 10 steps. Env steps/s of the runner (one simulator worker) rendering on demand
  versus rendering every step (``--render-every-step``), and versus the physical limit of this
  machine: the same env in this process, cameras rendered at the replanning steps only, no
  runner at all.
- OpenVLA protocol (agentview 256², 10 settle steps): a fixed-action policy reading every frame;
  on demand saves the settle steps' renders and the last step's.
- Model load of tiny checkpoints on CPU: parameters on the meta device and tensors assigned,
  versus building with random initialisation and copying the tensors in (the former way).
- Worker start-up (fresh interpreter, EGL probe, simulator imports) and peak RSS, without torch
  (today's workers) and with ``import torch`` added (what each worker paid before).
- Resets: a trial's start (reset, initial state, first frame) with the fast reset versus LIBERO's
  hard reset (``--hard-reset``), trials 1-5 in order after trial 0 as a worker runs them; and
  full episodes through the runner both ways, as episodes per hour.
- A projection of a full FLOWER and a full OpenVLA evaluation's simulator time from these
  figures (formula printed with it), with fast and with hard resets.

FLOWER episodes run the protocol's full 520 policy steps (``BENCH_FLOWER_STEPS=100`` for a
quicker look: resets then weigh more, so the ratio is lower); OpenVLA episodes run LIBERO-Goal's
full 300 steps.
Timings on a shared machine are noisy: the ratios, taken within one run, are what to quote.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from libero_ivra.policies.base import ChunkingPolicy, Policy
from libero_ivra.presets import load_policy_preset, load_suite
from libero_ivra.run.scheduler import evaluate
from libero_ivra.run.workers import ProcessPool
from libero_ivra.spec import BASE_SEED, EpisodeKey

SUITE, TASK = "libero_goal", 0
CHUNK = 10
FLOWER_STEPS = int(os.environ.get("BENCH_FLOWER_STEPS", "520"))
OPENVLA_STEPS = 300  # LIBERO-Goal's limit
REPEATS = 3  # model loads, worker start-ups


class FixedChunks(ChunkingPolicy):
    """FLOWER's schedule without the model: a chunk of zero actions every ``CHUNK`` steps."""

    def predict_chunks(self, slots, frames, instructions):
        return np.zeros((len(slots), CHUNK, 7))


class FixedAction(Policy):
    """OpenVLA's schedule without the model: reads every frame, returns the zero action."""

    def reset(self, slot, seed):
        pass

    def act(self, slots, frames, instructions):
        return np.zeros((len(slots), 7))


def runner_episode_s(protocol, policy: Policy, steps: int, render_every_step: bool = False,
                     hard_reset: bool = False) -> float:
    """Seconds of one episode (trial 1, after trial 0) through the runner (one simulator worker), env construction excluded."""
    first, second = EpisodeKey(SUITE, TASK, 0), EpisodeKey(SUITE, TASK, 1)
    with ProcessPool(protocol, n_slots=1, n_workers=1, render_every_step=render_every_step,
                     hard_reset=hard_reset) as pool:
        evaluate(pool, policy, [first], max_steps=1, base_seed=BASE_SEED, on_episode=lambda r: None)  # builds the env
        return evaluate(pool, policy, [second], max_steps=steps, base_seed=BASE_SEED, on_episode=lambda r: None).wall_s


def reset_seconds(protocol, hard_reset: bool, trials: int = 5) -> tuple[float, float]:
    """Median (reset, trial start) seconds in this process, trials in order after trial 0 as a worker runs them.

    The reset: the RNG placed for the trial and the env reset; the start adds the initial state
    and the first frame. The first start (excluded) compiles the scene once per task env.
    """
    from libero_ivra.sim.layouts import place_rng
    from libero_ivra.sim.libero_env import LiberoTaskEnv

    env = LiberoTaskEnv(SUITE, TASK, protocol, hard_reset=hard_reset)

    def timed(fn) -> float:
        t0 = time.monotonic()
        fn()
        return time.monotonic() - t0

    try:
        env.start(0)
        starts = [timed(lambda k=k: env.start(k)) for k in range(1, trials + 1)]
        resets = [timed(lambda k=k: (place_rng(env._resets, protocol, SUITE, TASK, k), env._resets.reset(hard_reset)))
                  for k in range(trials + 1, 2 * trials + 1)]
    finally:
        env.close()
    return float(np.median(resets)), float(np.median(starts))


@dataclasses.dataclass
class Costs:
    """Per-call costs measured on the env in this process (seconds)."""

    reset: float  # reset + initial state (first frame rendered), fast reset
    step: float  # a step, cameras not rendered
    rendered_step: float  # a step with the cameras rendered
    steps_per_s: float  # the physical-limit loop's rate


def physical_limit(protocol, steps: int) -> Costs:
    """The env alone, in this process: settle phase and policy steps, cameras rendered at replanning steps only."""
    from libero_ivra.sim.libero_env import LiberoTaskEnv

    env = LiberoTaskEnv(SUITE, TASK, protocol)
    wait, zero = np.asarray(protocol.wait_action), np.zeros(7)
    plain, rendered = [], []
    try:
        env.start(0)  # as a worker's env after its first trial: the scene compiled, trial 0's state reached
        started = time.monotonic()
        env.start(1)
        reset = time.monotonic() - started
        schedule = [(wait, i == protocol.wait_steps - 1) for i in range(protocol.wait_steps)]
        schedule += [(zero, i % CHUNK == CHUNK - 1 and i < steps - 1) for i in range(steps)]
        for action, render in schedule:
            t0 = time.monotonic()
            env.step(action, render)
            (rendered if render else plain).append(time.monotonic() - t0)
        total = time.monotonic() - started
    finally:
        env.close()
    return Costs(reset, float(np.median(plain)), float(np.median(rendered)), len(schedule) / total)


def rendered_step_cost(protocol) -> float:
    """Median step time with the cameras rendered (the OpenVLA protocol's camera)."""
    from libero_ivra.sim.libero_env import LiberoTaskEnv

    env = LiberoTaskEnv(SUITE, TASK, protocol)
    try:
        env.start(0)
        times = []
        for _ in range(10):
            t0 = time.monotonic()
            env.step(np.zeros(7), True)
            times.append(time.monotonic() - t0)
    finally:
        env.close()
    return float(np.median(times))


def load_times(scratch: Path) -> dict[str, tuple[float, float]]:
    """(meta-device load, former load) seconds for each tiny checkpoint, best of ``REPEATS``."""
    import torch

    from libero_ivra.policies import flower, openvla
    from libero_ivra.policies.flower import keymap
    from libero_ivra.policies.flower.config import flower_config, read_hydra_config
    from libero_ivra.policies.flower.loading import _config_file, _read_weights, load_flower
    from libero_ivra.policies.openvla.loading import load_config, load_from_folder
    from libero_ivra.policies.prismatic.loading import default_dtype, from_official_key, weight_files
    from libero_ivra.policies.prismatic.processing import empty_token_id, has_tokenizer, load_tokenizer
    from safetensors.torch import load_file

    torch.set_num_threads(1)
    folders = {"openvla": scratch / "openvla", "flower": scratch / "flower"}
    openvla.make_tiny_checkpoint(folders["openvla"], seed=0)
    flower.make_tiny_checkpoint(folders["flower"], seed=0)

    def openvla_former():
        folder = folders["openvla"]
        config = load_config(folder)
        with torch.device("cpu"), default_dtype(torch.float32):
            model = openvla.OpenVLA(config)
        for file in weight_files(folder):
            model.load_state_dict({from_official_key(k): v for k, v in load_file(str(file)).items()}, strict=False)
        if has_tokenizer(folder):
            model.empty_token_id = empty_token_id(load_tokenizer(folder))

    def flower_former():
        folder = folders["flower"]
        mapped = keymap.remap(_read_weights(folder))
        cfg, _ = flower_config(folder, read_hydra_config(_config_file(folder)),
                               {k: tuple(v.shape) for k, v in mapped.tensors.items()})
        with torch.device("cpu"):
            model = flower.FLOWER(cfg)
        model.load_state_dict({k: v for k, v in mapped.tensors.items() if k != "flow_embedding"}, strict=False)
        model.use_vocabulary_mean_flow_embedding()

    def best(fn) -> float:
        times = []
        for _ in range(REPEATS):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return min(times)

    return {
        "openvla": (best(lambda: load_from_folder(folders["openvla"], load_config(folders["openvla"]))), best(openvla_former)),
        "flower": (best(lambda: load_flower(folders["flower"])), best(flower_former)),
    }


WORKER_START = """
import sys
if sys.argv[1] == "torch":
    import torch
from libero_ivra.sim.rendering import check_egl, configure_headless
configure_headless(egl_device=0)
check_egl()
from libero_ivra.run.pool import EnvSlot
from libero.libero.envs import OffScreenRenderEnv
# VmHWM is this interpreter's own peak (ru_maxrss would include the forking parent's)
print(next(line.split()[1] for line in open("/proc/self/status") if line.startswith("VmHWM:")))
"""


def worker_start(with_torch: bool) -> tuple[float, float]:
    """(seconds, peak RSS in MiB) of a fresh worker-like interpreter up to its ready point, best of ``REPEATS``."""
    runs = []
    for _ in range(REPEATS):
        t0 = time.monotonic()
        done = subprocess.run([sys.executable, "-c", WORKER_START, "torch" if with_torch else "plain"],
                              capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"worker start-up probe failed with status {done.returncode}: {done.stderr[-500:]}")
        runs.append((time.monotonic() - t0, int(done.stdout.split()[-1]) / 1024))
    return min(r[0] for r in runs), min(r[1] for r in runs)


def episode_seconds(c: Costs, wait_steps: int, steps: int, renders: int) -> float:
    """Simulator seconds of one episode: reset + unrendered steps + rendered steps."""
    return c.reset + (wait_steps + steps - renders) * c.step + renders * c.rendered_step


def projection(preset_name: str, c: Costs, renders_of) -> tuple[float, int, list[str]]:
    """Serial simulator hours of a full evaluation (every released suite x tasks x 50 trials), failures at the step limit."""
    preset = load_policy_preset(preset_name)
    protocol = preset.protocol
    seconds, episodes, parts = 0.0, 0, []
    for benchmark in preset.checkpoints:
        suite = next(load_suite(n) for n in ("spatial", "object", "goal", "long", "90") if load_suite(n).benchmark == benchmark)
        steps = protocol.max_steps or suite.max_steps
        n = suite.n_tasks * suite.trials
        seconds += n * episode_seconds(c, protocol.wait_steps, steps, renders_of(steps))
        episodes += n
        parts.append(f"{suite.name} {suite.n_tasks}x{suite.trials}x{steps}")
    return seconds / 3600, episodes, parts


def main() -> None:
    console = Console(width=130)
    load = os.getloadavg()
    machine = (f"{platform.machine()} {os.cpu_count()} cores, {platform.platform()}, "
               f"load average {load[0]:.1f}/{load[1]:.1f}/{load[2]:.1f} at start")
    flower_p, openvla_p = load_policy_preset("flower").protocol, load_policy_preset("openvla").protocol
    console.print(f"[bold]simulator speed benchmark[/]: {SUITE} task {TASK}; {machine}")
    started = time.monotonic()

    limit = physical_limit(flower_p, FLOWER_STEPS)
    flower_steps, openvla_steps = flower_p.wait_steps + FLOWER_STEPS, openvla_p.wait_steps + OPENVLA_STEPS
    flower_s = runner_episode_s(flower_p, FixedChunks(), FLOWER_STEPS)
    flower_every = flower_steps / runner_episode_s(flower_p, FixedChunks(), FLOWER_STEPS, render_every_step=True)
    flower_hard_s = runner_episode_s(flower_p, FixedChunks(), FLOWER_STEPS, hard_reset=True)
    openvla_s = runner_episode_s(openvla_p, FixedAction(), OPENVLA_STEPS)
    openvla_every = openvla_steps / runner_episode_s(openvla_p, FixedAction(), OPENVLA_STEPS, render_every_step=True)
    openvla_hard_s = runner_episode_s(openvla_p, FixedAction(), OPENVLA_STEPS, hard_reset=True)
    flower_on, openvla_on = flower_steps / flower_s, openvla_steps / openvla_s
    (hard_reset, hard_start), (fast_reset, fast_start) = reset_seconds(flower_p, True), reset_seconds(flower_p, False)
    openvla_rendered = rendered_step_cost(openvla_p)
    with tempfile.TemporaryDirectory() as tmp:
        loads = load_times(Path(tmp))
    start_plain, start_torch = worker_start(False), worker_start(True)

    table = Table(title=f"env steps per second (higher is better); FLOWER episodes of {flower_p.wait_steps} + "
                        f"{FLOWER_STEPS} steps, OpenVLA {openvla_p.wait_steps} + {OPENVLA_STEPS}")
    for col in ("measurement", "value", "ratio"):
        table.add_column(col, justify="left" if col == "measurement" else "right")
    table.add_row("FLOWER protocol, physical limit (env only, renders at replanning)", f"{limit.steps_per_s:.2f}", "1.00")
    table.add_row("FLOWER protocol, runner, render on demand", f"{flower_on:.2f}", f"{flower_on / limit.steps_per_s:.2f} of limit")
    table.add_row("FLOWER protocol, runner, render every step", f"{flower_every:.2f}",
                  f"on demand {flower_on / flower_every:.2f}x")
    table.add_row("OpenVLA protocol, runner, render on demand", f"{openvla_on:.2f}", "")
    table.add_row("OpenVLA protocol, runner, render every step", f"{openvla_every:.2f}",
                  f"on demand {openvla_on / openvla_every:.3f}x")
    table.add_row("reset (s): hard / fast", f"{hard_reset:.3f} / {fast_reset:.3f}", f"fast {hard_reset / fast_reset:.1f}x")
    table.add_row("trial start (s, reset + initial state + FLOWER frames): hard / fast",
                  f"{hard_start:.3f} / {fast_start:.3f}", f"fast {hard_start / fast_start:.1f}x")
    for name, fast_s, hard_s in (("FLOWER", flower_s, flower_hard_s), ("OpenVLA", openvla_s, openvla_hard_s)):
        table.add_row(f"{name} protocol, runner, episodes per hour: fast / hard reset",
                      f"{3600 / fast_s:.1f} / {3600 / hard_s:.1f}", f"fast {hard_s / fast_s:.3f}x")
    for name, (meta, former) in loads.items():
        table.add_row(f"tiny {name} load (s): meta device / former", f"{meta:.3f} / {former:.3f}", f"{meta / former:.2f}")
    table.add_row("worker start-up (s): without torch / with torch", f"{start_plain[0]:.2f} / {start_torch[0]:.2f}",
                  f"{start_plain[0] / start_torch[0]:.2f}")
    table.add_row("worker peak RSS (MiB): without torch / with torch", f"{start_plain[1]:.0f} / {start_torch[1]:.0f}",
                  f"{start_plain[1] / start_torch[1]:.2f}")
    console.print(table)

    console.print(f"per-call costs (FLOWER cameras): trial start {limit.reset:.3f} s (hard reset {hard_start:.2f} s), "
                  f"step {1000 * limit.step:.1f} ms, "
                  f"rendered step {1000 * limit.rendered_step:.1f} ms; OpenVLA camera: rendered step "
                  f"{1000 * openvla_rendered:.1f} ms")
    console.print("projection, one simulator worker, every episode failing at its step limit (upper bound), policy "
                  "inference excluded:\n  hours = episodes x (reset + (settle + steps - renders) x step + renders x "
                  "rendered step) / 3600; renders = 1 first frame + 1 end of settle + replanning steps")
    openvla_c = dataclasses.replace(limit, rendered_step=openvla_rendered)
    for name, c, renders_of in (
        ("flower", limit, lambda s: 2 + (s - 1) // CHUNK),
        ("openvla", openvla_c, lambda s: 1 + s),
    ):
        hours, episodes, parts = projection(name, c, renders_of)
        every, _, _ = projection(name, c, lambda s, w=load_policy_preset(name).protocol.wait_steps: 1 + w + s)
        hard, _, _ = projection(name, dataclasses.replace(c, reset=limit.reset + hard_start - fast_start), renders_of)
        console.print(f"  {name}: {episodes} episodes ({', '.join(parts)}): {hours:.1f} h on demand with fast resets, "
                      f"{hard:.1f} h with hard resets ({hard / hours:.2f}x), {every:.1f} h rendering every step "
                      f"({every / hours:.2f}x); with W workers on W free cores divide by W")
    verdicts = [("FLOWER on demand / every step", flower_on / flower_every, 5.0),
                ("FLOWER on demand / physical limit", flower_on / limit.steps_per_s, 0.9),
                ("OpenVLA on demand / every step", openvla_on / openvla_every, 1.03),
                ("reset, hard / fast", hard_reset / fast_reset, 10.0),
                ("FLOWER episodes per hour, fast / hard reset", flower_hard_s / flower_s, 1.1)]
    for name, value, goal in verdicts:
        console.print(f"{name} = {value:.3f} ({'meets' if value >= goal else 'misses'} the {goal} goal)")
    load = os.getloadavg()
    console.print(f"load average at the end {load[0]:.1f}/{load[1]:.1f}/{load[2]:.1f}; "
                  f"{(time.monotonic() - started) / 60:.0f} min")
    rusage = resource.getrusage(resource.RUSAGE_SELF)
    console.print(f"benchmark process peak RSS {rusage.ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
