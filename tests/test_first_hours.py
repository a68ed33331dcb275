"""A LeRobot user's first hours, through the CLI: every arm checked before the first episode, --dry-run,
--n-action-steps and where its value comes from, eval_info.json in lerobot-eval's layout, presets one can
start from, reports that say what a run was, the sweep's episode cap, and the small things (no <bool>
metavar, did-you-mean)."""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import pytest
from planted_stores import STAND_IN, add_run, fake_executor, open_store

from libero_ivra import cli
from libero_ivra.cli import main
from libero_ivra.store import STORE_NAME, Store

FIXTURES = Path(__file__).parent / "fixtures"
SMALL = ["--tasks", "0", "--trials", "1", "--max-steps", "2"]


def _cli(capsys, *args):
    with pytest.raises(SystemExit) as exc:
        main(list(args))
    captured = capsys.readouterr()
    return exc.value.code, captured.out, captured.err.strip()


# 1. Every arm is checked before the first episode; --dry-run prints the plan.

@pytest.mark.parametrize("model, layer, message", [
    ("pi05", "12", "π0.5 IVRA settings: IVRA layer 12 is out of range for a model with 10 layers"),
    ("smolvla", "40", "SmolVLA IVRA settings: layer 40 is out of range for a VLM with"),
])
def test_compare_refuses_arm_b_before_arm_a_spends_an_episode(tiny_checkpoints, tmp_path, capsys, model, layer, message):
    out = tmp_path / "out"
    code, _, err = _cli(capsys, "compare", "--suite", "long", "--model", model, "--checkpoint",
                        str(tiny_checkpoints / model), "--ivra-layer", layer, *SMALL, "--out", str(out))
    assert code == 2 and message in err and len(err.splitlines()) == 1, err
    assert not (out / STORE_NAME).exists()  # arm A (IVRA off) did not run


def test_nightly_and_sweep_check_every_arm_first(tiny_checkpoints, tmp_path, capsys):
    preset = tmp_path / "deep.toml"  # the π0.5 preset with IVRA past the tiny model's 10 layers
    shipped = (Path(__file__).parent.parent / "libero_ivra" / "presets" / "policies" / "pi05.toml").read_text()
    assert "\nlayers = [9]\n" in shipped
    preset.write_text(shipped.replace("\nlayers = [9]\n", "\nlayers = [12]\n"))
    config = tmp_path / "nightly.toml"
    config.write_text(f'suites = ["long"]\nmodels = ["{preset}"]\ntasks = [0]\ntrials = 1\nmax_steps = 2\n'
                      f'[checkpoints]\n"{preset}" = "{tiny_checkpoints / "pi05"}"\n')
    code, _, err = _cli(capsys, "nightly", "--config", str(config), "--store", str(tmp_path / "night"))
    assert code == 2 and "IVRA layer 12 is out of range for a model with 10 layers" in err, err
    assert not (tmp_path / "night" / STORE_NAME).exists()
    code, _, err = _cli(capsys, "sweep", "--suite", "long", "--model", "pi05", "--checkpoint", str(tiny_checkpoints / "pi05"),
                        "--ivra-layer", "3,12", *SMALL, "--out", str(tmp_path / "sweep"))
    assert code == 2 and "IVRA layer 12 is out of range" in err and not (tmp_path / "sweep" / STORE_NAME).exists()


def test_dry_run_prints_the_plan_with_an_estimate_and_runs_nothing(tmp_path, capsys):
    from libero_ivra.run.runner import run_fingerprint
    from libero_ivra.spec import build_spec

    out = tmp_path / "out"
    stored = build_spec(suite="goal", model=STAND_IN, tasks=(0,), trials=2, max_steps=2)
    with open_store(out) as store:  # arm A ran before, here: 2 of its 3 episodes stored, at 0.1 s each
        run_a = add_run(store, stored, lambda k: True, fp=run_fingerprint(stored, None))
    main(["compare", "--suite", "goal", "--model", STAND_IN, "--tasks", "0", "--trials", "3", "--max-steps", "2",
          "--out", str(out), "--dry-run"])
    text = capsys.readouterr().out
    assert text.startswith("plan: 2 arms, 4 episodes to run")
    assert f"goal stand-in: 1 of 3 episodes to run, resumes {run_a}; about 0:00:00 at 0.1 s per episode" in text
    assert "goal stand-in+IVRA: 3 of 3 episodes to run, a new run; time unknown" in text
    with Store.open(out / STORE_NAME) as store:
        assert store.run_names() == [run_a] and len(store.episodes(run_a)) == 2
    config = tmp_path / "nightly.toml"
    config.write_text(f'suites = ["goal"]\nmodels = ["{STAND_IN}"]\ntasks = [0]\ntrials = 2\nmax_steps = 2\n')
    main(["nightly", "--config", str(config), "--store", str(tmp_path / "night"), "--dry-run"])
    assert capsys.readouterr().out.startswith("plan: 2 arms, 4 episodes to run")
    assert not (tmp_path / "night" / STORE_NAME).exists()


# 4. lerobot-eval's counterparts: --n-action-steps, and eval_info.json.

def test_n_action_steps_is_a_policy_setting_shown_with_its_source(tiny_checkpoints, tmp_path, capsys):
    from libero_ivra.spec import build_spec

    common = dict(suite="long", tasks=(0,), trials=1, max_steps=2)
    set_here = build_spec(model="pi05", checkpoint=str(tiny_checkpoints / "pi05"), n_action_steps=4, **common)
    preset = build_spec(model="pi05", checkpoint=str(tiny_checkpoints / "pi05"), **common)
    from_checkpoint = build_spec(model="smolvla", checkpoint=str(tiny_checkpoints / "smolvla"), **common)
    assert set_here.policy_hash != preset.policy_hash  # another configuration: never resumes the other's run
    out = tmp_path / "out"
    with open_store(out) as store:
        runs = [add_run(store, s, lambda k: False) for s in (set_here, preset, from_checkpoint)]
    main(["results", str(out), "--json"])
    shown = {r["run"]: r["n_action_steps"] for r in json.loads(capsys.readouterr().out)}
    checkpoint_value = json.loads((tiny_checkpoints / "smolvla" / "config.json").read_text())["n_action_steps"]
    assert [shown[r] for r in runs] == [{"value": 4, "source": "--n-action-steps"}, {"value": 10, "source": "preset pi05"},
                                        {"value": checkpoint_value, "source": "checkpoint config.json"}]
    main(["results", str(out)])
    assert "n_action_steps 4 (--n-action-steps)" in capsys.readouterr().out
    main(["report", "--run", runs[2], "--out", str(out)])
    capsys.readouterr()
    assert f"| n_action_steps | {checkpoint_value} (checkpoint config.json) |" in (
        out / "reports" / runs[2] / "report.md").read_text()
    code, _, err = _cli(capsys, "run", "--suite", "goal", "--model", "zero", *SMALL, "--n-action-steps", "4",
                        "--out", str(tmp_path / "z"))
    assert code == 2 and "--n-action-steps applies to smolvla and pi05, not to 'zero'" in err


@pytest.fixture(scope="module")
def resumed_run(tmp_path_factory):
    """A zero-policy run of 1 trial, then resumed to 2 (one real episode each), with its output."""
    import io
    from contextlib import redirect_stdout

    out = tmp_path_factory.mktemp("resumed")
    args = ["run", "--suite", "goal", "--model", "zero", "--tasks", "0", "--max-steps", "2", "--out", str(out)]
    main([*args, "--trials", "1"])
    text = io.StringIO()
    with redirect_stdout(text):
        cli.console.file = text  # the rich console writes where stdout now is
        try:
            main([*args, "--trials", "2"])
        finally:
            cli.console.file = None
    return out, text.getvalue()


def test_eval_info_in_lerobot_evals_layout(resumed_run):
    out, _ = resumed_run
    info = json.loads((out / "eval_info.json").read_text())
    layout = json.loads((FIXTURES / "lerobot_eval_info_layout.json").read_text())
    assert set(layout["top"]) <= set(info) and set(info["overall"]) == set(layout["overall"])
    ((group, aggregate),) = info["per_group"].items()
    assert group == "libero_goal" and set(aggregate) == set(layout["per_group"])
    (task,) = info["per_task"]
    assert set(task) >= set(layout["per_task"]) and set(layout["metrics"]) <= set(task["metrics"])
    assert task["task_group"] == "libero_goal" and task["task_id"] == 0
    assert task["metrics"]["successes"] == [False, False] and task["metrics"]["sum_rewards"] == [0.0, 0.0]
    with Store.open(out / STORE_NAME) as store:
        (run,) = store.run_names()
        seeds = [e.seed for e in store.episodes(run)]
    assert all(set(e) == set(layout["per_episode"]) for e in task["per_episode"])
    assert [e["episode_ix"] for e in task["per_episode"]] == [0, 1] and [e["seed"] for e in task["per_episode"]] == seeds
    assert info["overall"]["n_episodes"] == 2 and info["overall"]["pc_success"] == 0.0 and info["run"] == run
    assert info["overall"]["eval_s"] > 0 and math.isclose(info["overall"]["eval_ep_s"], info["overall"]["eval_s"] / 2)


# 6. Reports that say what a run was.

def test_a_resumed_run_counts_the_runs_episodes_and_records_its_own_start(resumed_run):
    out, text = resumed_run
    with Store.open(out / STORE_NAME) as store:
        (run,) = store.run_names()
        started = store.get_run(run).started_at
        first = store._conn.execute("SELECT MIN(finished_at - wall_s) FROM episodes WHERE run=?", (run,)).fetchone()[0]
    assert started <= first  # the run started before its first episode did, not when that episode was stored
    assert f"{run}: 2/2 episodes (1 new), success 0/1 new (0.0%)" in text


def test_the_first_nightly_shows_tonights_rate_and_the_protocol_note(tmp_path, monkeypatch, capsys):
    config = tmp_path / "nightly.toml"
    config.write_text(f'suites = ["goal"]\nmodels = ["{STAND_IN}"]\nivra = [false]\ntasks = [0]\ntrials = 4\n'
                      "max_steps = 20\n")
    planted = fake_executor(lambda k: k.trial < 3)
    monkeypatch.setattr(cli.Executor, "_run", lambda _executor, spec, out: planted(spec, out))
    code, text, _ = _cli(capsys, "nightly", "--config", str(config), "--store", str(tmp_path / "night"))
    assert code == 0 and "75.0%" in text and "not the full protocol (1 of 10 tasks, 4 of 50 trials" in text
    report = (tmp_path / "night" / "report" / "report.md").read_text()
    assert "| 75.0% (3/4) |" in report and "not the full protocol (1 of 10 tasks" in report
    doc = json.loads((tmp_path / "night" / "report" / "report.json").read_text())
    assert doc["checks"][0]["tonight_success"] == 0.75 and doc["notes"]
    assert "not the full protocol" in (tmp_path / "night" / "report" / "report.html").read_text()


def test_counts_and_thresholds_read_right():
    from libero_ivra.report.verdict import Thresholds

    warning = Thresholds(alpha=0.05, min_effect=5.0).power_warning("goal x", 1)
    assert "1 paired episode is too few" in warning and "wholly below -5 pts" in warning
    assert "wholly below -5 or above +5 points" in Thresholds().describe()


def test_suites_names_each_protocols_step_limits(capsys):
    import re

    main(["suites"])
    (line,) = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("spatial: max steps ")]
    assert re.search(r"220 \([^)]*\bopenvla\b[^)]*\)", line) and "280 (pi05, smolvla)" in line, line
    main(["suites", "--json"])
    (spatial,) = [s for s in json.loads(capsys.readouterr().out) if s["name"] == "spatial"]
    assert spatial["max_steps_by_preset"]["smolvla"] == 280 and spatial["max_steps_by_preset"]["openvla"] == 220


# 5. One's own preset.

def test_a_preset_names_every_missing_field_and_preset_show_prints_one_whole(tmp_path, capsys):
    from libero_ivra.presets import load_policy_preset

    mine = tmp_path / "mine.toml"
    mine.write_text('kind = "zero"\n[protocol]\nimage_size = 64\ncameras = ["agentview"]\n')
    code, _, err = _cli(capsys, "run", "--suite", "goal", "--model", str(mine), *SMALL, "--out", str(tmp_path / "o"))
    assert code == 2 and "[protocol] lacks rotate_180, wait_steps, wait_action" in err, err
    for name in ("smolvla", "pi05", "openvla", "zero"):
        main(["preset", "show", name])
        text = capsys.readouterr().out
        assert "layouts = " in text and "simulator = " in text and "env_seed = " in text  # the defaults, written out
        copy = tmp_path / f"{name}.toml"
        copy.write_text(text)
        assert load_policy_preset(str(copy)) == load_policy_preset(name)
        tomllib.loads(text)


# 7. Sweeps: a stated episode cap.

def test_a_sweep_over_the_episode_cap_needs_yes(tmp_path, capsys):
    code, _, err = _cli(capsys, "sweep", "--suite", "goal", "--model", STAND_IN, "--ivra-lambda", "0.1,0.3",
                        "--trials", "50", "--out", str(tmp_path))  # 10 tasks x 50 trials x 3 runs
    assert code == 2 and "the sweep runs 1500 episodes, over 1000" in err and "--yes" in err, err
    assert not (tmp_path / STORE_NAME).exists()


# 8. Small things.

def test_flags_show_no_metavar_and_typos_get_a_suggestion(capsys):
    main(["run", "--help"])
    text = capsys.readouterr().out
    assert "--fresh" in text and "<bool>" not in text
    code, _, err = _cli(capsys, "run", "--suite", "gaol", "--model", "zero")
    assert code == 2 and "unknown suite 'gaol' (did you mean 'goal'?)" in err
    code, _, err = _cli(capsys, "run", "--suite", "goal", "--model", "smolvl")
    assert code == 2 and "unknown model 'smolvl' (did you mean 'smolvla'?)" in err
    code, _, err = _cli(capsys, "compaer")
    assert code == 2 and "Did you mean 'compare'?" in err


def test_the_policies_doc_lists_every_protocol_field_with_its_default():
    from dataclasses import MISSING, fields

    from libero_ivra.presets import PRESET_FIELDS, REQUIRED_FIELDS, Protocol

    text = (Path(__file__).parent.parent / "docs" / "policies.md").read_text()
    table = text.split("`[protocol]` fields and what a preset gets")[1].split("\n\n")[1]
    rows = dict(line.split(" | ")[:2] for line in table.splitlines() if line.startswith("| `"))
    documented = {name.strip("|` "): default for name, default in rows.items()}
    assert set(documented) == set(PRESET_FIELDS)
    assert {n for n, d in documented.items() if d == "required"} == set(REQUIRED_FIELDS)
    for f in fields(Protocol):
        if f.name in PRESET_FIELDS and f.default is not MISSING and f.default not in (None, ()):
            assert documented[f.name] == f"`{json.dumps(f.default)}`", f.name


def test_a_long_episode_shows_its_step_in_a_terminal_and_the_bar_fits_80_columns():
    import io

    from rich.console import Console

    from libero_ivra.run.progress import RunProgress
    from libero_ivra.run.runner import RunPlan

    screen = io.StringIO()
    console = Console(file=screen, force_terminal=True, width=80, color_system=None)
    run = "long-pi05-ivra-0123abcd-456789"
    with RunProgress(console) as progress:
        progress.start(run, RunPlan(run, [object()] * 500, 500))
        progress.step(123, 520)
    last = [ln for ln in screen.getvalue().replace("\r", "\n").splitlines() if "ETA" in ln][-1]
    assert "step 123/520" in last and "0:00:00 ETA" in last and len(last.rstrip()) <= 80, last


def test_the_scheduler_reports_the_furthest_step_in_flight():
    import numpy as np

    from libero_ivra.policies.plumbing import ZeroPolicy
    from libero_ivra.presets import load_policy_preset
    from libero_ivra.run.pool import StartResult, StepResult
    from libero_ivra.run.scheduler import evaluate
    from libero_ivra.spec import EpisodeKey

    frame = {"agentview": np.zeros((8, 8, 3), np.uint8)}

    class NeverDone:  # one slot whose episodes never succeed
        n_slots = 1

        def start(self, assignments, observe):
            return {0: StartResult(frame, "task", "h")}

        def step(self, actions, observe):
            return {0: StepResult(frame, False)}

    heard = []
    evaluate(NeverDone(), ZeroPolicy(load_policy_preset("zero").protocol), [EpisodeKey("libero_goal", 0, 0)],
             max_steps=3, base_seed=7, on_episode=lambda rec: None, on_step=lambda n, limit: heard.append((n, limit)))
    assert heard == [(1, 3), (2, 3)]  # after the third step the episode has ended: none in flight


def test_every_model_kind_checks_its_arms_without_weights():
    import importlib

    from libero_ivra.kinds import MODEL_KINDS

    assert all(callable(getattr(importlib.import_module(f"libero_ivra.policies.{k}"), "check_policy", None))
               for k in MODEL_KINDS)
