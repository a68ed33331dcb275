"""The last run's simulator workers serve the next run that needs the same ones, with the same episodes;
anything else (another environment, an interrupted run, the process's end) stops them."""

from __future__ import annotations

import multiprocessing as mp
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
from planted_stores import episode_records

from libero_ivra.options import ExecutionOptions
from libero_ivra.run.runner import execute
from libero_ivra.run.warm import close_warm_pool, warm_pool
from libero_ivra.spec import EpisodeKey

QUICK_RANDOM = Path(__file__).parent / "fixtures" / "quick-random.toml"
ONE = ExecutionOptions(workers=1, batch_size=1)  # quick_random_reference's layout


def sim_workers() -> set[int]:
    return {p.pid for p in mp.active_children() if p.name.startswith("libero-sim-")}


def records(spec, out: Path) -> dict:
    run, _ = execute(spec, out, ONE)
    return episode_records(out, run)


def test_an_interrupted_run_stops_its_workers(quick_random_spec, quick_random_reference, tmp_path):
    """(After the reference run, whose workers it takes.)"""

    def interrupt(_record):
        raise KeyboardInterrupt

    with pytest.raises(BaseException):
        execute(quick_random_spec, tmp_path, ONE, on_episode=interrupt)
    assert not sim_workers()


def test_a_kept_worker_gives_the_episodes_of_a_new_one(quick_random_spec, quick_random_reference, tmp_path,
                                                      monkeypatch):
    close_warm_pool()
    records(replace(quick_random_spec, max_steps=9), tmp_path / "longer")  # the same env through other episodes
    (kept,) = sim_workers()
    assert records(quick_random_spec, tmp_path / "again") == quick_random_reference
    assert sim_workers() == {kept}

    # Rendering every step is each run's own setting: a kept worker renders the frames nobody reads when
    # asked to, and stops when the next run does not ask.
    key = EpisodeKey("libero_goal", 0, 0)
    for every in (True, False):
        with warm_pool(quick_random_spec.preset.protocol, 1, 1, render_every_step=every) as pool:
            assert (pool.start({0: key}, observe=())[0].frames is not None) is every
            assert (pool.step({0: [0.0] * 7}, observe=())[0].frames is not None) is every
    assert sim_workers() == {kept}

    # Another environment, which a new worker would inherit: a new worker.
    monkeypatch.setenv("LIBERO_IVRA_UNRELATED", "1")
    assert records(quick_random_spec, tmp_path / "env") == quick_random_reference
    assert len(sim_workers()) == 1 and kept not in sim_workers()
    close_warm_pool()
    assert not sim_workers()


_TWO_RUNS = """
import sys
from libero_ivra.cli import main
for out in sys.argv[2:]:
    main(["run", "--suite", "goal", "--model", sys.argv[1], "--tasks", "0", "--trials", "1", "--max-steps", "2",
          "--out", out])
import multiprocessing as mp
print("workers:", *(p.pid for p in mp.active_children() if p.name.startswith("libero-sim-")))
"""


def test_a_command_s_kept_workers_end_with_it(tmp_path):
    proc = subprocess.run([sys.executable, "-c", _TWO_RUNS, str(QUICK_RANDOM), str(tmp_path / "a"), str(tmp_path / "b")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    (line,) = [line for line in proc.stdout.splitlines() if line.startswith("workers:")]
    (pid,) = line.split()[1:]  # one worker served both runs, and was still there after them
    assert not Path(f"/proc/{pid}").exists()  # ... and ended with the command, its frame block freed
    assert "leaked" not in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
