"""One's own policy by import path fails in one line (issue 35 points 3, 4, 5, 8): at import, build,
reset, act, past the policy-step deadline, or with actions that are not numbers; with a checkpoint
it loads and is fingerprinted. Nothing is left behind by a run that stops before its first episode."""

from pathlib import Path

import pytest

from libero_ivra.cli import main
from libero_ivra.store import STORE_NAME, Store


def _preset(tmp_path: Path, kind: str) -> str:
    """A preset of ``kind`` rendering agentview at 48 x 64 (H x W, issue 35 point 9), no settle steps."""
    path = tmp_path / f"{kind.replace(':', '-')}.toml"
    path.write_text(f'name = "own"\nkind = "{kind}"\n\n[protocol]\nimage_size = [48, 64]\ncameras = ["agentview"]\n'
                    'rotate_180 = true\nwait_steps = 0\nwait_action = [0, 0, 0, 0, 0, 0, -1]\n')
    return str(path)


def _run(capsys, tmp_path, kind, *extra):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exc:
        main(["run", "--suite", "goal", "--model", _preset(tmp_path, kind), "--tasks", "0", "--trials", "1",
              "--max-steps", "2", "--out", str(out), "--workers", "1", "--batch-size", "1", *extra])
    return exc.value.code, capsys.readouterr().err.strip().splitlines(), out


def test_an_own_policy_loads_and_fingerprints_the_checkpoint_it_is_given(tmp_path, monkeypatch):
    from libero_ivra.policies import build_policy
    from libero_ivra.run.runner import checkpoint_content
    from libero_ivra.spec import build_spec

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "gain.txt").write_text("0.5")
    spec = build_spec(suite="goal", model=_preset(tmp_path, "misbehaving_policies:ReadsItsCheckpoint"),
                      checkpoint=str(ckpt), tasks=(0,), trials=1, max_steps=2)
    assert set(checkpoint_content(spec)["files"]) == {"gain.txt"}  # was KeyError: 'misbehaving_policies:...'
    assert build_policy(spec).gain == 0.5


@pytest.mark.parametrize("cls, message", [
    ("RaisesInInit", "error: policy misbehaving_policies:RaisesInInit: building it raised ValueError: no such weights "
                     "at misbehaving_policies.py:"),
    ("RaisesInReset", "error: the policy's reset for libero_goal task 0 trial 0 raised RuntimeError: reset is broken "
                      "at misbehaving_policies.py:"),
])
def test_an_own_policy_that_raises_before_any_episode_is_one_line_and_leaves_nothing(tmp_path, capsys, cls, message):
    code, err, out = _run(capsys, tmp_path, f"misbehaving_policies:{cls}")
    assert code == 2 and len(err) == 1 and err[0].startswith(message), err
    assert not out.exists()


@pytest.mark.parametrize("source, message", [
    ("raise RuntimeError('no GPU here')\n",
     "importing 'own_module' raised RuntimeError: no GPU here at own_module.py:1"),
    ("def act(:\n", "own_module.py:1: SyntaxError: "),
])
def test_an_own_module_that_fails_to_import_is_one_line(tmp_path, capsys, monkeypatch, source, message):
    (tmp_path / "own_module.py").write_text(source)
    monkeypatch.syspath_prepend(str(tmp_path))
    code, err, out = _run(capsys, tmp_path, "own_module:Policy")
    assert code == 2 and len(err) == 1 and message in err[0], err
    assert not out.exists()


def test_an_act_that_returns_no_numbers_exits_or_hangs_never_ends_the_run_cleanly(tmp_path, capsys, monkeypatch):
    """Strings, ``sys.exit(0)`` and a reset that raises mid-run are episode errors; an act past the policy-step deadline ends the run in
    one line, keeping what is stored (a rerun resumes it: the run is not marked ended). The first episode
    also checks that its frames are rendered 48 x 64 as the preset asks."""
    monkeypatch.setenv("LIBERO_IVRA_POLICY_TIMEOUT_S", "2")
    code, err, out = _run(capsys, tmp_path, "misbehaving_policies:MisbehavesInAct", "--trials", "4")
    with Store.open(out / STORE_NAME) as store:
        (run,) = store.runs()
        episodes = {e.key.trial: e.error for e in store.episodes(run.run)}
    assert set(episodes) == {0, 1, 2} and run.ended_at is None
    assert episodes[0].startswith(
        "policy: ValueError: policy returned actions of dtype <U3 ('U'), expected real numbers")
    assert episodes[1].startswith("policy: SystemExit: 0 at misbehaving_policies.py:")
    assert episodes[2].startswith("policy: the policy's reset for libero_goal task 0 trial 2 raised RuntimeError: "
                                  "reset is broken at misbehaving_policies.py:")  # during a run: an episode error
    assert code == 2 and err == [
        "error: the policy's act at step 0 for the batch libero_goal task 0 trial 3 did not return within 2 s "
        f"($LIBERO_IVRA_POLICY_TIMEOUT_S); the run stops (3 episodes of run {run.run} stored; rerunning resumes)"], err
