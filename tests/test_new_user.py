"""What a new user meets first, through the CLI: settings that mean what they say, the no-weights path,
progress in logs, report folders, unfinished runs marked, a policy of one's own, help from the registry."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from libero_ivra.cli import main

ROOT = Path(__file__).parent.parent
SMALL = ["--suite", "goal", "--tasks", "0", "--trials", "1", "--max-steps", "2"]


def _cli(capsys, *args):
    with pytest.raises(SystemExit) as exc:
        main(list(args))
    captured = capsys.readouterr()
    return exc.value.code, captured.out, captured.err.strip()


def _ok(capsys, *args):
    main(list(args))
    captured = capsys.readouterr()
    return captured.out, captured.err


@pytest.mark.parametrize("args, message", [
    (["run", *SMALL, "--model", "zero", "--ivra-lambda", "0.5"], "--ivra-lambda sets IVRA, which is off: add --ivra"),
    (["run", *SMALL, "--model", "openvla", "--ivra-layer", "19"], "--ivra-layer sets IVRA, which is off"),
    (["run", *SMALL, "--model", "zero", "--ivra"], "the zero policy loads no model, so IVRA would change nothing"),
    (["compare", *SMALL, "--model", "random"], "the random policy loads no model"),
    (["sweep", *SMALL, "--model", "zero", "--ivra-lambda", "0.3"], "the zero policy loads no model"),
    (["affinity", "--suite", "goal", "--model", "zero"], "the zero policy loads no model"),
])
def test_settings_that_would_do_nothing_are_one_line_exit_2(tmp_path, capsys, args, message):
    out = tmp_path / "out"
    code, _, err = _cli(capsys, *args, *(["--out", str(out)] if args[0] != "affinity" else []))
    assert code == 2 and err.startswith("error: ") and message in err and len(err.splitlines()) == 1, err
    assert not (out / "results.sqlite").exists()


def test_a_device_that_is_not_there_is_refused_for_every_policy(tmp_path, capsys, monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    out = tmp_path / "out"
    code, _, err = _cli(capsys, "run", *SMALL, "--model", "zero", "--device", "cuda", "--out", str(out))
    assert code == 2 and "device 'cuda' requested but CUDA is not available" in err and len(err.splitlines()) == 1
    assert not (out / "results.sqlite").exists()  # refused before any episode ran


def test_the_shipped_nightly_config_asks_only_for_what_it_can_run():
    from libero_ivra.campaigns.nightly import load_config

    specs = load_config(ROOT / "nightly.toml").specs()  # build_spec refuses IVRA on a plumbing policy
    assert specs and all(not s.ivra.enabled for s in specs if s.preset.kind in ("zero", "random"))


def test_a_policy_of_ones_own_runs_by_import_path_as_docs_policies_md_shows(tmp_path, capsys, monkeypatch):
    """The example of docs/policies.md, through the CLI: its preset names the class by import path."""
    from libero_ivra.store import Store, store_path

    monkeypatch.syspath_prepend(str(ROOT / "docs" / "examples"))
    out = tmp_path / "out"
    text, _ = _ok(capsys, "run", *SMALL[:4], "--trials", "1", "--max-steps", "3", "--model",
                  str(ROOT / "docs" / "examples" / "lift.toml"), "--out", str(out))
    assert "libero_goal" in text
    with Store.open(store_path(out)) as store:
        (row,) = store.episodes(store.runs()[0].run)
    assert row.error is None and row.steps == 3  # it ran (no success in 3 steps), nothing failed
    code, _, err = _cli(capsys, "run", *SMALL, "--model", str(ROOT / "docs" / "examples" / "lift.toml"), "--ivra",
                        "--out", str(out))
    assert code == 2 and "does not apply IVRA (its class sets no applies_ivra = True)" in err


@pytest.mark.parametrize("kind, message", [
    ("openvlaa", "unknown kind 'openvlaa'; valid: openvla, oft, flower"),
    ("nosuchmodule_xyz:Policy", "cannot import 'nosuchmodule_xyz'"),
    ("libero_ivra.options:ExecutionOptions", "has no Policy subclass 'ExecutionOptions'"),
])
def test_an_unknown_kind_lists_the_valid_ones(tmp_path, capsys, kind, message):
    preset = tmp_path / "mine.toml"
    preset.write_text((ROOT / "docs" / "examples" / "lift.toml").read_text().replace("lift_policy:LiftPolicy", kind))
    code, _, err = _cli(capsys, "run", *SMALL, "--model", str(preset), "--out", str(tmp_path / "out"))
    assert code == 2 and message in err and len(err.splitlines()) == 1, err
    if ":" not in kind:
        assert "zero, random, or module.path:ClassName" in err


def test_help_lists_come_from_the_registry(capsys, monkeypatch):
    from libero_ivra.policies import MODEL_KINDS
    from libero_ivra.presets import policy_names

    monkeypatch.setenv("COLUMNS", "400")  # one help line per option: names are not wrapped apart
    for command, names in (("run", policy_names()), ("compare", policy_names()), ("make-tiny", MODEL_KINDS),
                           ("affinity", MODEL_KINDS)):
        text, _ = _ok(capsys, command, "--help")
        assert all(n in text for n in names), (command, text)
    assert "oft_combined" in policy_names() and "oft" in MODEL_KINDS


@pytest.mark.parametrize("args", [
    ["run", "--suite", "libero_goal", "--model", "openvla", "--tasks", "0", "--trials", "1"],
    ["compare", "--suite", "libero_10", "--model", "openvla", "--tasks", "0", "--trials", "1"],
])
def test_libero_suite_names_are_accepted_everywhere(tmp_path, capsys, monkeypatch, args):
    # Past the suite: the (absent) checkpoint is the first thing missing, and its line names both ways out.
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    code, _, err = _cli(capsys, *args, "--out", str(tmp_path))
    assert code == 2 and "unknown suite" not in err and "--checkpoint" in err and "make-tiny openvla" in err, err
    out, _ = _ok(capsys, "plan", "--effect", "5", "--discordance", "0.1", "--suite", "libero_spatial")
    assert "spatial" in out


def test_progress_in_a_log_one_line_per_episode_a_summary_and_a_log_file(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("LIBERO_IVRA_SUMMARY_S", "0")  # a summary after every episode (default: every 5 minutes)
    out = tmp_path / "out"
    text, _ = _ok(capsys, "run", "--suite", "goal", "--model", "zero", "--tasks", "0", "--trials", "2",
                  "--max-steps", "2", "--out", str(out))
    lines = text.splitlines()
    run = lines[0].split()[1].rstrip(":")
    episodes = [ln for ln in lines if ln.startswith(f"{run}: libero_goal task 0 trial ")]
    assert [ln.split(": ")[2] for ln in episodes] == ["failure, 2 steps, " + ln.split(", ")[-1] for ln in episodes]
    assert len(episodes) == 2 and all(ln.endswith(" s") for ln in episodes)
    assert f"{run}: 2/2 episodes, success 0/2 (0.0%), elapsed 0:00:" in text
    log = (out / "logs" / f"{run}.log").read_text()
    assert log.count(" libero_goal task 0 trial ") == 2 and f"run {run}: 2 episodes" in log


def test_the_terminal_bar_keeps_its_times_at_80_columns():
    import io

    from libero_ivra.run.progress import RunProgress
    from libero_ivra.run.runner import RunPlan

    screen = io.StringIO()
    console = __import__("rich.console").console.Console(file=screen, force_terminal=True, width=80, color_system=None)
    run = "goal_swap-oft_combined-ivra-0123abcd-456789"
    with RunProgress(console) as progress:
        progress.start(run, RunPlan(run, [object()] * 500, 500))
    last = [ln for ln in screen.getvalue().replace("\r", "\n").splitlines() if "ETA" in ln][-1]
    assert "0:00:00 ETA" in last and "0/500" in last and len(last.rstrip()) <= 80, last


def test_each_comparison_keeps_its_own_report_folder_listed_on_an_index_page(tmp_path, capsys):
    from planted_stores import add_run, open_store, spec

    store = open_store(tmp_path)
    first = (add_run(store, spec(), lambda k: k.trial < 5), add_run(store, spec(ivra=True), lambda k: k.trial < 7))
    second = (add_run(store, spec(trials=4), lambda k: True), add_run(store, spec(trials=4, ivra=True), lambda k: False))
    store.close()
    for a, b in (first, second):
        _ok(capsys, "compare", "--runs", a, b, "--out", str(tmp_path))
    folders = sorted(p.name for p in (tmp_path / "reports").iterdir() if p.is_dir())
    assert folders == sorted(f"{a}_vs_{b}" for a, b in (first, second))
    for a, b in (first, second):  # the later comparison replaced nothing
        doc = json.loads((tmp_path / "reports" / f"{a}_vs_{b}" / "report.json").read_text())
        assert doc["source"]["pairs"] == [[a, b]]
        assert (tmp_path / "reports" / f"{a}_vs_{b}" / "report.html").is_file()
    index = (tmp_path / "reports" / "index.html").read_text()
    assert all(f'href="{a}_vs_{b}/report.html"' in index and f"{a} vs {b}" in index for a, b in (first, second))
