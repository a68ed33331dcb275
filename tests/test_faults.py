"""Faults: interrupts, a second writer, a full disk, damaged and read-only stores. Nothing lost, nothing mixed.

The simulator tests use task 0 of LIBERO-Goal with the quick random preset (96 px, 2 settle steps).
"""

from __future__ import annotations

import errno
import json
import multiprocessing as mp
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from planted_stores import STAND_IN, add_run, fake_executor, open_store, spec, stored_episode_count

from libero_ivra import cli
from libero_ivra.cli import main
from libero_ivra.errors import Stopped
from libero_ivra.store import STORE_NAME, Store, store_error, writer_lock

QUICK_RANDOM = str(Path(__file__).parent / "fixtures" / "quick-random.toml")


def _run_args(trials: int, max_steps: int = 3) -> list[str]:
    return ["run", "--suite", "goal", "--model", QUICK_RANDOM, "--tasks", "0", "--trials", str(trials),
            "--max-steps", str(max_steps)]


def _cli(capsys, *args):
    with pytest.raises(SystemExit) as exc:
        main(list(args))
    captured = capsys.readouterr()
    return exc.value.code, captured.err.strip()


def _subprocess_cli(args: list[str]) -> list[str]:
    return [sys.executable, "-c", "from libero_ivra.cli import main; main()", *args]


# -- 2. interrupts ------------------------------------------------------------------------------


@pytest.mark.parametrize("sig, to_group, code", [(signal.SIGINT, True, 130), (signal.SIGTERM, False, 143)])
def test_interrupted_run_keeps_its_episodes_and_says_so(tmp_path, sig, to_group, code):
    """Ctrl-C (SIGINT to the whole process group, workers included) and SIGTERM to the command alone."""
    store_path = tmp_path / STORE_NAME
    proc = subprocess.Popen(_subprocess_cli(_run_args(trials=30) + ["--out", str(tmp_path)]),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 240
    while stored_episode_count(store_path) < 1 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.1)
    (os.killpg if to_group else os.kill)(proc.pid, sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == code, err
    with Store.open(store_path) as store:
        (row,) = store.runs()
        stored = len(store.episodes(row.run))
    assert 1 <= stored < 30 and row.ended_at is None
    assert "Traceback" not in err and "BrokenPipeError" not in err
    last = err.strip().splitlines()[-1]
    assert last == f"interrupted: {stored} episode{'s' if stored > 1 else ''} of run {row.run} stored in {tmp_path}, rerun to resume"


def test_ctrl_c_between_the_runs_of_a_sweep_counts_what_they_stored(tmp_path):
    """SIGINT to the whole process group while the sweep's second run starts (its workers, its policy)."""
    store_path = tmp_path / STORE_NAME
    args = ["sweep", "--suite", "goal", "--model", STAND_IN, "--tasks", "0", "--trials", "1", "--max-steps", "2",
            "--ivra-lambda", "0.5", "--out", str(tmp_path)]
    tests = os.pathsep.join(p for p in (str(Path(__file__).parent), os.environ.get("PYTHONPATH")) if p)
    proc = subprocess.Popen(_subprocess_cli(args), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, env={**os.environ, "PYTHONPATH": tests})  # the stand-in's module
    deadline = time.monotonic() + 240
    while stored_episode_count(store_path) < 1 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    with Store.open(store_path) as store:
        (row,) = store.runs()  # the second run stored nothing, so it has no row
        assert len(store.episodes(row.run)) == 1
    assert err.strip() == f"interrupted: 1 episode of run {row.run} stored in {tmp_path}, rerun to resume"


def test_an_unfinished_run_is_no_baseline_unless_allowed(tmp_path, capsys):
    store_dir = tmp_path / "store"
    with open_store(store_dir) as store:
        finished = add_run(store, spec(), lambda k: True)
        unfinished = add_run(store, spec(), lambda k: True)
        store._conn.execute("UPDATE runs SET ended_at=NULL WHERE run=?", (unfinished,))
        store._conn.commit()
    code, err = _cli(capsys, "baseline", "accept", unfinished, "--store", str(store_dir))
    assert code == 2 and "did not finish" in err and "--allow-unfinished" in err
    main(["baseline", "accept", "--latest", "--store", str(store_dir)])
    assert f"accepted {finished}" in capsys.readouterr().out
    main(["baseline", "accept", "--latest", "--allow-unfinished", "--store", str(store_dir)])
    assert f"accepted {unfinished}" in capsys.readouterr().out


def test_accept_latest_on_an_empty_store(tmp_path, capsys):
    open_store(tmp_path).close()
    code, err = _cli(capsys, "baseline", "accept", "--latest", "--store", str(tmp_path))
    assert code == 2 and "holds no finished run" in err and "pass --latest" not in err


def test_interrupted_nightly_writes_no_report(tmp_path, monkeypatch, capsys):
    config = tmp_path / "nightly.toml"
    config.write_text(f'suites = ["goal"]\nmodels = ["{STAND_IN}"]\ntasks = [0]\ntrials = 2\nmax_steps = 5\n')
    store_dir = tmp_path / "store"
    finished = fake_executor(lambda k: True)
    calls = []

    def run(_executor, run_spec, out):
        calls.append(run_spec)
        if len(calls) == 2:
            raise Stopped(signal.SIGINT, "1 episode of run x stored in y, rerun to resume")
        return finished(run_spec, out)

    monkeypatch.setattr(cli.Executor, "_run", run)
    code, err = _cli(capsys, "nightly", "--config", str(config), "--store", str(store_dir))
    assert code == 130 and err.startswith("interrupted: ")
    assert not (store_dir / "report").exists() and not (store_dir / "nights.json").exists()


# -- 4. one writer per store --------------------------------------------------------------------

_HOLD = """
import sys, time
from pathlib import Path
from libero_ivra.store import writer_lock
with writer_lock(Path(sys.argv[1])):
    print("locked", flush=True)
    time.sleep(float(sys.argv[2]))
"""


def _holder(store: Path, seconds: float) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", _HOLD, str(store), str(seconds)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "locked"
    return proc


def test_a_second_writer_is_told_who_holds_the_store(tmp_path, capsys):
    holder = _holder(tmp_path / STORE_NAME, 60)
    try:
        code, err = _cli(capsys, *_run_args(trials=1), "--out", str(tmp_path))
    finally:
        holder.kill()
        holder.wait()
    assert code == 2 and len(err.splitlines()) == 1
    assert f"is being written by pid {holder.pid} on {os.uname().nodename}" in err and "--wait" in err
    assert not (tmp_path / STORE_NAME).exists()


def test_wait_takes_the_lock_once_the_holder_is_done(tmp_path):
    holder = _holder(tmp_path / STORE_NAME, 2)
    started = time.monotonic()
    with writer_lock(tmp_path / STORE_NAME, wait=True):
        waited = time.monotonic() - started
    assert waited > 1 and holder.wait(timeout=10) == 0
    assert list(tmp_path.iterdir()) == []  # the lock file goes with its holder


def _create_and_open(folder: str) -> str:
    try:
        Store.open(Path(folder) / STORE_NAME, create=True).close()
        return ""
    except Exception as e:  # noqa: BLE001 - reported by the test
        return f"{type(e).__name__}: {e}"


def test_concurrent_creation_never_sees_a_half_made_store(tmp_path):
    folders = [tmp_path / f"s{i}" for i in range(40)]
    for f in folders:
        f.mkdir()
    # Fresh interpreters: a fork of this process, which has run threads (torch's, Ray's, the tests'), can
    # deadlock in a lock another thread held at the fork.
    with mp.get_context("spawn").Pool(4) as pool:
        failures = [f for f in pool.map(_create_and_open, [str(f) for f in folders for _ in range(4)]) if f]
    assert failures == []
    assert all(sorted(p.name for p in f.iterdir()) == [STORE_NAME] for f in folders)


# -- 5. a full disk -----------------------------------------------------------------------------


def test_full_disk_mid_run_stops_with_what_is_stored_and_resumes(tmp_path, capsys, monkeypatch):
    real_add = Store._insert_episode  # every commit of an episode, the run's first included
    calls = []

    def add_then_fill(self, run, rec):
        calls.append(rec.key)
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        real_add(self, run, rec)

    monkeypatch.setattr(Store, "_insert_episode", add_then_fill)
    code, err = _cli(capsys, *_run_args(trials=3, max_steps=2), "--out", str(tmp_path))
    assert code == 2 and len(err.splitlines()) == 1, err
    with Store.open(tmp_path / STORE_NAME) as store:
        (run,) = store.run_names()
        assert len(store.episodes(run)) == 1 and store.get_run(run).ended_at is None
    assert "no space left" in err and f"(1 episode of run {run} stored; rerunning resumes)" in err
    monkeypatch.setattr(Store, "_insert_episode", real_add)
    main(_run_args(trials=3, max_steps=2) + ["--out", str(tmp_path)])
    with Store.open(tmp_path / STORE_NAME) as store:
        assert store.run_names() == [run] and len(store.episodes(run)) == 3 and store.get_run(run).ended_at


def test_full_disk_on_a_new_folder_leaves_nothing_behind(tmp_path, capsys, monkeypatch):
    def full(*_args):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "link", full)
    code, err = _cli(capsys, *_run_args(trials=1, max_steps=2), "--out", str(tmp_path))
    assert code == 2 and "no space left" in err and len(err.splitlines()) == 1
    assert list(tmp_path.iterdir()) == []


_ON_A_SMALL_TMPFS = """
import json, os, sys
from pathlib import Path
from libero_ivra.errors import UserError
from libero_ivra.policies.plumbing import ZeroPolicy
from libero_ivra.run import runner
from libero_ivra.run.pool import StartResult, StepResult
from libero_ivra.spec import build_spec
from libero_ivra.store import Store

class OneStepPool:  # a simulator whose episodes succeed at their first step
    n_slots = 1
    def __init__(self, *args, **kwargs): pass
    def start(self, assignments, observe): return {s: StartResult(None, "task", "h") for s in assignments}
    def step(self, actions, observe): return {s: StepResult(None, True) for s in actions}
    def close(self): pass

runner.ProcessPool = OneStepPool
runner.build_policy = lambda spec, options: ZeroPolicy(spec.preset.protocol)
folder = Path(sys.argv[1])
assert os.system(f"mount -t tmpfs -o size=100k tmpfs {folder}") == 0
spec = build_spec(suite="goal", model="zero", tasks=(0,), trials=1, max_steps=2)
outcomes = {}
for fill_kib in (0, 40, 60, 90):
    (folder / "fill").write_bytes(bytes(fill_kib * 1024))
    try:
        run, _ = runner.execute(spec, folder)
        with Store.open(folder / "results.sqlite") as store:
            outcome = "stored" if len(store.episodes(run)) == 1 else "lost"
    except UserError as e:
        outcome = str(e)
    outcomes[fill_kib] = (outcome, sorted(p.name for p in folder.iterdir()))
    for p in folder.iterdir():
        p.unlink()
print(json.dumps(outcomes))
"""


def test_a_store_on_a_nearly_full_disk_is_made_whole_or_not_at_all(tmp_path):
    """A 100 KiB tmpfs in a private mount namespace, filled to 0, 40, 60 and 90 KiB before a one-episode run."""
    done = subprocess.run(["unshare", "--mount", "--map-root-user", sys.executable, "-c", _ON_A_SMALL_TMPFS,
                           str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    outcomes = json.loads(done.stdout)
    for fill, (outcome, files) in outcomes.items():
        if outcome == "stored":
            assert files == ["fill", STORE_NAME], (fill, files)
        else:  # nothing left behind, and the line says why
            assert outcome.startswith("no space left on the device of") and outcome.endswith("(nothing stored)")
            assert files == ["fill"], (fill, outcome, files)
    assert outcomes["0"][0] == "stored" and outcomes["90"][0] != "stored", outcomes


def _real_sqlite_error(path: Path, sql: str, uri: str = "") -> sqlite3.Error:
    conn = sqlite3.connect(uri or str(path), uri=bool(uri))
    try:
        conn.executescript(sql)
    except sqlite3.Error as e:
        return e
    finally:
        conn.close()
    raise AssertionError(f"{sql} did not fail")


def test_no_space_read_only_and_corrupt_are_told_apart(tmp_path):
    path = tmp_path / "x.sqlite"
    full = _real_sqlite_error(path, "PRAGMA max_page_count=2; CREATE TABLE a (x); CREATE TABLE b (x); CREATE TABLE c (x);")
    assert full.sqlite_errorname == "SQLITE_FULL"
    read_only = _real_sqlite_error(path, "CREATE TABLE d (x);", uri=f"file:{path}?mode=ro")
    assert "no space left" in str(store_error(path, full))
    assert "no space left" in str(store_error(path, OSError(errno.ENOSPC, "No space left on device")))
    assert "is read-only" in str(store_error(path, read_only))
    assert "corrupt" not in str(store_error(path, full)) + str(store_error(path, read_only))


def test_a_damaged_page_is_one_line_and_left_untouched(tmp_path, capsys):
    with open_store(tmp_path) as store:
        add_run(store, spec(tasks=tuple(range(10)), trials=20), lambda k: True)
    path = tmp_path / STORE_NAME
    data = bytearray(path.read_bytes())
    page = 4096
    data[5 * page: 6 * page] = b"\xa5" * page
    path.write_bytes(bytes(data))
    for args in (["results", str(tmp_path)], _run_args(trials=1) + ["--out", str(tmp_path)]):
        code, err = _cli(capsys, *args)
        assert code == 2 and len(err.splitlines()) == 1 and ("damaged" in err or "corrupt" in err), err
    assert path.read_bytes() == bytes(data)


def test_a_read_only_store_is_refused_before_the_run(tmp_path, capsys, monkeypatch):
    with open_store(tmp_path):
        pass
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: False if Path(p).name == STORE_NAME and mode & os.W_OK
                        else real_access(p, mode))
    code, err = _cli(capsys, *_run_args(trials=1), "--out", str(tmp_path))
    assert code == 2 and "is read-only" in err and len(err.splitlines()) == 1
