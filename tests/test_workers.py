"""Simulator worker processes: layout independence, recovery from a killed worker, retry limit, bad input.

The LIBERO tests use task 0 of LIBERO-Goal with a small render size and a short settle phase
so that they stay quick on a 2-core machine.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
from pathlib import Path

import numpy as np
import pytest
from planted_stores import episode_records

from libero_ivra.cli import main
from libero_ivra.options import ExecutionOptions
from libero_ivra.policies.plumbing import RandomPolicy
from libero_ivra.presets import load_policy_preset
from libero_ivra.run import runner
from libero_ivra.run.pool import StartResult, StepResult
from libero_ivra.run.runner import execute
from libero_ivra.run.scheduler import MAX_RETRIES, evaluate
from libero_ivra.run.workers import layout
from libero_ivra.spec import EpisodeKey
from libero_ivra.store import STORE_NAME, Store

QUICK_RANDOM = Path(__file__).parent / "fixtures" / "quick-random.toml"  # quick_random_spec's preset
MAX_STEPS = 6  # of quick_random_spec (conftest.py): 3 trials of LIBERO-Goal task 0, 6 steps each


def test_reference_run_is_complete(quick_random_spec, quick_random_reference):
    assert set(quick_random_reference) == set(quick_random_spec.episode_keys())
    assert all(error is None and steps == MAX_STEPS for _, steps, _, _, _, error in quick_random_reference.values())


def test_two_workers_batch_three_and_hard_resets_give_the_same_records(quick_random_spec, quick_random_reference,
                                                                     tmp_path):
    """The reference run's fast resets and LIBERO's own hard reset (``--hard-reset``, as a user types it)."""
    main(["run", "--suite", "goal", "--model", str(QUICK_RANDOM), "--tasks", "0", "--trials", str(quick_random_spec.trials),
          "--max-steps", str(MAX_STEPS), "--workers", "2", "--batch-size", "3", "--hard-reset", "--out", str(tmp_path)])
    with Store.open(tmp_path / STORE_NAME) as store:
        (run,) = store.run_names()
    assert episode_records(tmp_path, run) == quick_random_reference


class KillingPolicy(RandomPolicy):
    """Random actions; on its third call it SIGKILLs simulator worker 0 (mid-episode)."""

    def __init__(self, protocol) -> None:
        super().__init__(protocol)
        self.calls = 0
        self.killed: int | None = None

    def act(self, slots, frames, instructions):
        self.calls += 1
        if self.calls == 3:
            worker = next(p for p in mp.active_children() if p.name == "libero-sim-0")
            os.kill(worker.pid, signal.SIGKILL)
            self.killed = worker.pid
        return super().act(slots, frames, instructions)


def test_sigkilled_worker_is_replaced_and_its_episode_rerun(quick_random_spec, quick_random_reference, tmp_path,
                                                            monkeypatch):
    policy = KillingPolicy(quick_random_spec.preset.protocol)
    monkeypatch.setattr(runner, "build_policy", lambda *a, **k: policy)
    run, _ = execute(quick_random_spec, tmp_path, ExecutionOptions(workers=2, batch_size=2))
    assert policy.killed is not None
    assert episode_records(tmp_path, run) == quick_random_reference


class LosingPool:
    """A pool whose process serving slot 0 dies on every step."""

    n_slots = 2

    def __init__(self) -> None:
        self.starts: list[EpisodeKey] = []

    def start(self, assignments, observe):
        self.starts += assignments.values()
        return {s: StartResult({"agentview": np.zeros((2, 2, 3), np.uint8)}, "task", "h") for s in assignments}

    def step(self, actions, observe):
        return {s: StepResult(None, False, "simulator worker 0 died during step: killed by SIGSEGV", lost=True)
                if s == 0 else StepResult({"agentview": np.zeros((2, 2, 3), np.uint8)}, False) for s in actions}


def test_episode_is_retried_twice_then_stored_with_the_cause():
    pool, done = LosingPool(), []
    keys = [EpisodeKey("libero_goal", 0, t) for t in range(2)]
    stats = evaluate(pool, RandomPolicy(load_policy_preset("random").protocol), keys, max_steps=3, base_seed=7,
                     on_episode=done.append)
    lost = next(r for r in done if r.error)
    assert sorted(r.key for r in done) == keys
    assert pool.starts.count(lost.key) == MAX_RETRIES + 1
    assert "SIGSEGV" in lost.error and f"gave up after {MAX_RETRIES + 1} attempts" in lost.error
    assert stats.retries == MAX_RETRIES


def test_auto_layout_fits_cores_batch_and_episodes():
    assert layout(None, None, episodes=10, cores=4) == (4, 4)
    assert layout(None, 3, episodes=10, cores=8) == (3, 3)
    assert layout(None, None, episodes=2, cores=16) == (2, 2)
    assert layout(2, 6, episodes=10) == (2, 6)
    assert layout(2, None, episodes=1) == (1, 1)


@pytest.mark.parametrize("flags, message", [
    (["--workers", "0"], "workers must be at least 1"),
    (["--workers", "many"], "workers must be a positive integer or 'auto'"),
    (["--workers", "3", "--batch-size", "2"], "must not exceed the batch size"),
    (["--batch-size", "0"], "batch size must be at least 1"),
    (["--video", "-1"], "--video must be 0 or more"),
    (["--backend", "slurm"], "backend must be one of"),
])
def test_bad_layout_is_one_line_and_exit_2(flags, message, tmp_path, capsys):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exc:
        main(["run", "--suite", "goal", "--model", "zero", "--tasks", "0", "--trials", "1", "--out", str(out), *flags])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err
    assert not out.exists()


class StoppingPolicy(RandomPolicy):
    """Random actions; on its third call it freezes simulator worker 0 with SIGSTOP (a hung driver)."""

    def __init__(self, protocol) -> None:
        super().__init__(protocol)
        self.calls = 0
        self.stopped: int | None = None

    def act(self, slots, frames, instructions):
        self.calls += 1
        if self.calls == 3:
            worker = next(p for p in mp.active_children() if p.name == "libero-sim-0")
            os.kill(worker.pid, signal.SIGSTOP)
            self.stopped = worker.pid
        return super().act(slots, frames, instructions)


def test_stopped_worker_misses_its_deadline_and_is_replaced(quick_random_spec, quick_random_reference, tmp_path,
                                                            monkeypatch):
    import threading

    from libero_ivra.run.workers import TIMEOUT_ENV

    monkeypatch.setenv(TIMEOUT_ENV, "3")
    policy = StoppingPolicy(quick_random_spec.preset.protocol)
    monkeypatch.setattr(runner, "build_policy", lambda *a, **k: policy)
    # Without a deadline the run would wait forever: resume the worker after a while so it ends.
    rescued = []

    def rescue():
        rescued.append(True)
        os.kill(policy.stopped, signal.SIGCONT)

    timer = threading.Timer(300, rescue)
    timer.start()
    try:
        run, _ = execute(quick_random_spec, tmp_path, ExecutionOptions(workers=2, batch_size=2))
    finally:
        timer.cancel()
    assert policy.stopped is not None and not rescued
    assert episode_records(tmp_path, run) == quick_random_reference


def test_worker_deadline_is_settable_and_checked(monkeypatch):
    from libero_ivra.errors import UserError
    from libero_ivra.run.workers import TIMEOUT_ENV, call_deadline_s

    monkeypatch.setenv(TIMEOUT_ENV, "2.5")
    assert call_deadline_s("step", 2) == 5.0 and call_deadline_s("start", 1) == 25.0
    for bad in ("0", "-1", "soon"):
        monkeypatch.setenv(TIMEOUT_ENV, bad)
        with pytest.raises(UserError, match=TIMEOUT_ENV):
            call_deadline_s("step", 1)
