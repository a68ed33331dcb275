"""Set-up failures are no results: bad values are refused when the spec is built, a slot that cannot
be set up stops the run storing nothing, and error episodes are retried and reported.

The simulator tests use task 0 of LIBERO-Goal (or its swap variant) with the quick random preset.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from libero_ivra.cli import ERRORS_EXIT, main
from libero_ivra.errors import UserError
from libero_ivra.policies.plumbing import RandomPolicy
from libero_ivra.presets import load_policy_preset
from libero_ivra.run import pool as pool_module
from libero_ivra.run import runner
from libero_ivra.run.pool import EnvSlot, SetupFailure, StartResult
from libero_ivra.run.runner import execute
from libero_ivra.run.scheduler import evaluate
from libero_ivra.sim import layouts
from libero_ivra.spec import EpisodeKey, build_spec
from libero_ivra.store import STORE_NAME, Store

QUICK_RANDOM = Path(__file__).parent / "fixtures" / "quick-random.toml"  # 96 px, 2 settle steps


def _cli(capsys, *args):
    with pytest.raises(SystemExit) as exc:
        main(list(args))
    captured = capsys.readouterr()
    return exc.value.code, captured.err.strip()


PRESET = """name = "p"
kind = "zero"
[protocol]
image_size = {image_size}
cameras = {cameras}
rotate_180 = true
wait_steps = {wait_steps}
wait_action = {wait_action}
env_seed = {env_seed}
layouts = "{layouts}"
reference_loop = "{loop}"
"""
FIELDS = dict(image_size="96", cameras='["agentview"]', wait_steps="2", wait_action="[0, 0, 0, 0, 0, 0, -1]",
              env_seed="0", layouts="reference", loop="openvla")


def _preset(tmp_path: Path, **fields: str) -> str:
    path = tmp_path / "p.toml"
    path.write_text(PRESET.format(**{**FIELDS, **fields}))
    return str(path)


@pytest.mark.parametrize("fields, suite, message", [
    (dict(cameras='["agentview", "agentview"]'), "goal", "each at most once"),
    (dict(env_seed="-5"), "goal", "env_seed must be an integer from 0 to 4294967295, got -5"),
    (dict(env_seed=str(2**64)), "goal", "env_seed must be an integer from 0 to 4294967295"),
    (dict(image_size="100000"), "goal", "image_size must be an integer from 1 to 1024, got 100000"),
    (dict(wait_steps="1000000"), "goal", "wait_steps must be an integer from 0 to 1000"),
    (dict(wait_action="[0, 0, 0, 0, 0, 0, nan]"), "goal", "wait_action must be 7 finite numbers"),
    (dict(wait_action="[0, 0, 0, 0, 0, 0, inf]"), "goal", "wait_action must be 7 finite numbers"),
    (dict(loop="flower"), "goal_swap", "no FLOWER layout stream for libero_goal_swap"),
])
def test_values_that_failed_inside_every_worker_are_refused_when_the_spec_is_built(tmp_path, capsys, fields, suite,
                                                                                 message):
    out = tmp_path / "out"
    code, err = _cli(capsys, "run", "--suite", suite, "--model", _preset(tmp_path, **fields), "--tasks", "0",
                     "--trials", "2", "--max-steps", "2", "--out", str(out))
    assert code == 2 and message in err and len(err.splitlines()) == 1, err
    assert not out.exists()


@pytest.mark.parametrize("args, message", [
    (["--max-steps", "99999999999999999999"], "max steps must be at most 10000"),
    (["--max-steps", "10001"], "max steps must be at most 10000"),
])
def test_step_limits_are_bounded(tmp_path, capsys, args, message):
    out = tmp_path / "out"
    code, err = _cli(capsys, "run", "--suite", "goal", "--model", "zero", "--tasks", "0", "--trials", "1", *args,
                     "--out", str(out))
    assert code == 2 and message in err and len(err.splitlines()) == 1, err
    assert not out.exists()


@pytest.mark.parametrize("damage, message", [
    ("truncated", "BadZipFile"),
    ("wrong keys", "KeyError"),
    ("too few tasks", "3 task states for 10 tasks"),
])
def test_a_damaged_layout_stream_is_one_line_before_anything_runs(tmp_path, monkeypatch, damage, message):
    shipped = layouts.flower_stream_file("libero_goal").read_bytes()
    path = tmp_path / "flower_libero_goal.npz"
    if damage == "truncated":
        path.write_bytes(shipped[: len(shipped) // 2])
    else:
        with np.load(layouts.flower_stream_file("libero_goal")) as d:
            arrays = {k: d[k] for k in d.files}
        if damage == "wrong keys":
            arrays["state"] = arrays.pop("keys")
        else:
            arrays = {k: v[:3] if v.ndim else v for k, v in arrays.items()}
        np.savez(path, **arrays)
    monkeypatch.setattr(layouts, "flower_stream_file", lambda benchmark: path)
    protocol = load_policy_preset("flower").protocol
    with pytest.raises(UserError, match=f"the FLOWER layout stream flower_libero_goal.npz is damaged .*{message}"):
        layouts.check_layout_stream(protocol, "libero_goal", 10)


def test_a_task_env_that_does_not_build_is_a_set_up_failure(monkeypatch):
    def broken(*_args, **_kwargs):
        raise ValueError("Current sensor for observable agentview_image is invalid.")

    monkeypatch.setattr(pool_module, "LiberoTaskEnv", broken)
    result = EnvSlot(load_policy_preset("zero").protocol).start(EpisodeKey("libero_goal", 0, 0), observe=True)
    assert result.setup and "Current sensor for observable agentview_image is invalid" in result.error


class _SetupFailingPool:
    """Slot 0 starts its episode; slot 1 cannot build its env."""

    n_slots = 2

    def start(self, assignments, observe):
        return {0: StartResult({"agentview": np.zeros((2, 2, 3), np.uint8)}, "task", "h"),
                1: StartResult(None, "", None, "ValueError: no env", setup=True)}


def test_a_set_up_failure_stops_the_loop_and_records_nothing():
    done = []
    keys = [EpisodeKey("libero_goal", 0, t) for t in range(3)]
    with pytest.raises(SetupFailure, match="cannot set up libero_goal task 0: ValueError: no env"):
        evaluate(_SetupFailingPool(), RandomPolicy(load_policy_preset("random").protocol), keys, max_steps=2,
                 base_seed=7, on_episode=done.append)
    assert done == []


def test_a_worker_that_cannot_set_up_stops_the_run_storing_nothing(tmp_path):
    """The real simulator, with a protocol the spec check would have refused (defence in depth)."""
    spec = build_spec(suite="goal_swap", model=str(QUICK_RANDOM), tasks=(0,), trials=2, max_steps=2)
    protocol = dataclasses.replace(spec.preset.protocol, reference_loop="flower")  # no stream ships for goal_swap
    spec = dataclasses.replace(spec, preset=dataclasses.replace(spec.preset, protocol=protocol))
    with pytest.raises(UserError) as exc:
        execute(spec, tmp_path)
    message = str(exc.value)
    assert message.startswith("cannot set up libero_goal_swap task 0: no FLOWER layout stream for libero_goal_swap")
    assert message.endswith("(nothing stored)") and "\n" not in message
    assert list(tmp_path.iterdir()) == []  # no store, no empty run row, no lock file


class _FailingFirstCall(RandomPolicy):
    """Random actions; its first call raises, so the episode it serves ends with an error."""

    calls = 0

    def act(self, slots, frames, instructions):
        type(self).calls += 1
        if type(self).calls == 1:
            raise RuntimeError("the policy's device went away")
        return super().act(slots, frames, instructions)


_HOLD = """
import sys, time
from pathlib import Path
from libero_ivra.store import writer_lock
with writer_lock(Path(sys.argv[1])):
    print("locked", flush=True)
    time.sleep(1.0)
"""


def test_error_episodes_are_reported_in_the_last_line_and_retried_by_the_same_command(tmp_path, capsys, monkeypatch):
    args = ["run", "--suite", "goal", "--model", str(QUICK_RANDOM), "--tasks", "0", "--trials", "2", "--max-steps", "1",
            "--out", str(tmp_path), "--wait"]
    holder = subprocess.Popen([sys.executable, "-c", _HOLD, str(tmp_path / STORE_NAME)], stdout=subprocess.PIPE,
                              text=True)
    assert holder.stdout.readline().strip() == "locked"
    monkeypatch.setattr(runner, "build_policy", lambda spec, options: _FailingFirstCall(spec.preset.protocol))
    code, err = _cli(capsys, *args)
    assert holder.wait(timeout=30) == 0
    assert f"waiting for pid {holder.pid} on " in err and f"to finish writing {tmp_path / STORE_NAME}" in err
    assert code == ERRORS_EXIT
    assert err.splitlines()[-1].startswith(
        "error: 1 of 2 episodes ended with an error and are stored as errors; the same command runs them again "
        "(first: libero_goal task 0 trial 0: policy: RuntimeError: the policy's device went away at test_setup_failures")
    with Store.open(tmp_path / STORE_NAME) as store:
        (run,) = store.runs()
        assert run.ended_at is None and [e.error is not None for e in store.episodes(run.run)] == [True, False]

    monkeypatch.undo()
    main(args)  # the same command: the error episode is run again, in place of the stored error
    assert "resuming run" in capsys.readouterr().out
    with Store.open(tmp_path / STORE_NAME) as store:
        (again,) = store.runs()
        episodes = store.episodes(run.run)
    assert again.run == run.run and again.ended_at is not None
    assert [(e.trial, e.error, e.steps) for e in episodes] == [(0, None, 1), (1, None, 1)]
