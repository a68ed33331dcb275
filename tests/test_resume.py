"""A run killed with SIGKILL resumes without losing or duplicating an episode; its orphaned workers go quietly
and leave no frame block in /dev/shm."""

import os
import signal
import subprocess
import sys
import time

from frame_blocks import left_in_dev_shm, mapped_frame_blocks
from planted_stores import stored_episode_count

from libero_ivra.store import Store

ARGS = ["run", "--suite", "goal", "--model", "random", "--tasks", "0", "--trials", "3", "--max-steps", "2"]


def _cli(out):
    return [sys.executable, "-c", "from libero_ivra.cli import main; main()", *ARGS, "--out", str(out)]


def test_sigkill_then_resume(tmp_path):
    store_path = tmp_path / "results.sqlite"
    proc = subprocess.Popen(_cli(tmp_path), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    deadline = time.monotonic() + 240
    while stored_episode_count(store_path) < 1 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.2)
    blocks = mapped_frame_blocks(proc.pid)
    os.kill(proc.pid, signal.SIGKILL)  # the main process alone: its simulator workers are orphaned
    # The pipe ends once the workers (and the resource tracker) are gone: they end by themselves, in silence
    # (no BrokenPipeError, no "leaked shared_memory objects": a ready worker's frame block has no name).
    _, orphans_said = proc.communicate(timeout=120)
    assert orphans_said == "", orphans_said
    assert blocks and not any(blocks.values()), f"frame blocks still named in /dev/shm mid-run: {blocks}"
    assert left_in_dev_shm(blocks) == []
    killed_at = stored_episode_count(store_path)
    assert 1 <= killed_at < 3, f"expected the kill mid-run, found {killed_at} episodes"
    with Store.open(store_path) as store:
        (run,) = store.run_names()
        before = {r.key: r for r in store.episodes(run)}

    done = subprocess.run(_cli(tmp_path), capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert f"{killed_at} of 3 episodes already stored" in done.stdout
    with Store.open(store_path) as store:
        assert store.run_names() == [run]
        rows = store.episodes(run)
    assert sorted(r.trial for r in rows) == [0, 1, 2]
    assert all(before[r.key] == r for r in rows if r.key in before)  # committed episodes are untouched
