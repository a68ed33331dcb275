"""Nightly regression: config, verdicts, exit codes, drift warnings and history, on planted stores."""

from __future__ import annotations

import json

import pytest
from planted_stores import STAND_IN, fake_executor, fingerprint, open_store

from libero_ivra import cli
from libero_ivra.campaigns.baselines import accept, latest_runs, load_baselines
from libero_ivra.campaigns.nightly import load_config, night, write_night
from libero_ivra.errors import UserError
from libero_ivra.report.compare import PairedResult
from libero_ivra.report.verdict import Thresholds, judge
from libero_ivra.stats import PairedTable

CONFIG = """
suites = ["goal"]
models = ["{model}"]
tasks = [0, 1]
trials = 10
max_steps = 20
[regression]
alpha = 0.05
min_effect = 5.0
{extra}
"""


def _config(tmp_path, extra: str = ""):
    path = tmp_path / "nightly.toml"
    path.write_text(CONFIG.format(extra=extra, model=STAND_IN))
    return load_config(path, store=tmp_path / "store")


def _accept_latest(store_dir):
    with open_store(store_dir) as store:
        accept(store_dir, store, latest_runs(store))


def _baseline_night(cfg):
    first = night(cfg, fake_executor(lambda k: k.trial < 8))
    assert {c.verdict.status for c in first.checks} == {"no baseline"} and first.exit_code == 0
    _accept_latest(cfg.store)
    return first


def test_config_defaults_and_validation(tmp_path):
    cfg = _config(tmp_path)
    assert cfg.ivra == (False, True) and cfg.report == tmp_path / "store" / "report"
    assert [s.label for s in cfg.specs()] == ["goal stand-in", "goal stand-in+IVRA"]
    bad = tmp_path / "bad.toml"
    bad.write_text('suites = ["goal"]\nmodels = ["random"]\nnights = 3\n')
    with pytest.raises(UserError, match="unknown keys nights"):
        load_config(bad)
    bad.write_text('models = ["random"]\n')
    with pytest.raises(UserError, match="'suites' is required"):
        load_config(bad)
    bad.write_text('suites = ["goal"]\nmodels = ["random"]\n[regression]\nalpha = 2\n')
    with pytest.raises(UserError, match="alpha"):
        load_config(bad)


def test_verdict_rules():
    th = Thresholds(alpha=0.05, min_effect=5.0)
    # 200 paired episodes, 12 lost, none gained: p = 2^-12, a 6-point drop
    lost = PairedResult.of(PairedTable(150, 12, 0, 38))
    assert judge(lost, th).status == "regressed"
    assert judge(lost, Thresholds(alpha=0.05, min_effect=10.0)).status == "unchanged"  # below the minimum effect
    gained = PairedResult.of(PairedTable(150, 0, 12, 38))
    assert judge(gained, th).status == "improved"
    noisy = PairedResult.of(PairedTable(150, 3, 1, 46))
    v = judge(noisy, th)
    assert v.status == "unchanged" and v.text.startswith("unchanged (CI ") and v.text.endswith(" pts)")


def test_unchanged_night_passes(tmp_path):
    cfg = _config(tmp_path)
    _baseline_night(cfg)
    report = night(cfg, fake_executor(lambda k: k.trial < 8))
    assert [c.verdict.status for c in report.checks] == ["unchanged", "unchanged"]
    assert report.exit_code == 0 and all("paired episodes are too few" in w for w in report.warnings())
    assert len(report.ivra_effect) == 1 and report.ivra_effect[0].overall.table.n == 20


def test_planted_regression_fails(tmp_path):
    cfg = _config(tmp_path)
    _baseline_night(cfg)
    report = night(cfg, fake_executor(lambda k: k.trial < 2))  # 12 of 16 baseline successes lost
    assert [c.verdict.status for c in report.checks] == ["regressed", "regressed"]
    assert report.exit_code == 1
    assert report.checks[0].verdict.text.startswith("regressed (-60.0 pts, one-sided p = 0.0002")


def test_drift_warnings_lead_the_report(tmp_path):
    cfg = _config(tmp_path)
    _baseline_night(cfg)
    report = night(cfg, fake_executor(lambda k: k.trial < 8, fp=fingerprint(torch="2.6.0"),
                                      frame=lambda k: f"new-{k.task_id}-{k.trial}"))
    assert report.exit_code == 0  # drift alone warns
    warnings = report.warnings()
    assert any("torch 2.5.1 -> 2.6.0" in w for w in warnings)
    assert any("different first frames" in w and "20 of 20" in w for w in warnings)
    html = write_night(cfg.report, report)
    md = (cfg.report / "report.md").read_text().splitlines()
    assert md[0].startswith("# Nightly") and md[2].startswith("> **WARNING**") and "torch" in md[2]
    assert "WARNING" in html.read_text()


def test_fail_on_drift(tmp_path):
    cfg = _config(tmp_path, "fail_on_drift = true")
    _baseline_night(cfg)
    report = night(cfg, fake_executor(lambda k: k.trial < 8, fp=fingerprint(mujoco="3.3.3")))
    assert [c.verdict.status for c in report.checks] == ["unchanged", "unchanged"] and report.exit_code == 1


def test_cli_nightly_exit_codes_baselines_and_history(tmp_path, monkeypatch, capsys):
    path = tmp_path / "nightly.toml"
    path.write_text(CONFIG.format(extra="", model=STAND_IN))
    store = tmp_path / "store"
    outcomes = {"now": lambda k: k.trial < 8}
    planted = fake_executor(lambda k: outcomes["now"](k))
    monkeypatch.setattr(cli.Executor, "_run", lambda _executor, spec, out: planted(spec, out))

    def nightly() -> int:
        with pytest.raises(SystemExit) as exc:
            cli.main(["nightly", "--config", str(path), "--store", str(store)])
        return exc.value.code

    assert nightly() == 0
    assert "no accepted baseline" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        cli.main(["baseline", "accept", "--store", str(store)])
    assert exc.value.code == 2
    cli.main(["baseline", "accept", "--latest", "--store", str(store)])
    assert len(load_baselines(store)) == 2
    cli.main(["baseline", "list", "--store", str(store)])
    assert "goal stand-in+IVRA" in capsys.readouterr().out
    assert nightly() == 0
    outcomes["now"] = lambda k: False
    assert nightly() == 1
    out = capsys.readouterr().out
    assert "regressed" in out
    report = store / "report"
    doc = json.loads((report / "report.json").read_text())
    assert doc["kind"] == "nightly" and doc["exit_code"] == 1
    assert [c["status"] for c in doc["checks"]] == ["regressed", "regressed"]
    history = (report / "history.html").read_text()
    assert history.count("<tr>") == 1 + 6 and "data:image/png;base64," in history
    cli.main(["report", str(store)])  # re-render from the stored runs
    assert json.loads((report / "report.json").read_text())["exit_code"] == 1


def test_config_takes_the_execution_options_of_run(tmp_path):
    path = tmp_path / "n.toml"
    path.write_text('suites = ["goal"]\nmodels = ["random"]\nworkers = "auto"\nbatch_size = 4\nvideo = 1\n')
    cfg = load_config(path)
    assert (cfg.execution.workers, cfg.execution.batch_size, cfg.execution.video) == ("auto", 4, 1)
    for bad, message in (('workers = 0', "'workers' must be a positive integer"), ('backend = "slurm"', "backend must be one of"),
                         ('batch_size = "x"', "'batch_size' must be an integer")):
        path.write_text(f'suites = ["goal"]\nmodels = ["random"]\n{bad}\n')
        with pytest.raises(UserError, match=message):
            load_config(path)


def test_few_episodes_warn_with_the_smallest_detectable_drop_and_an_interval_below_flags():
    th = Thresholds(alpha=0.05, min_effect=5.0)
    assert th.smallest_detectable_drop(100) == 5.0 and th.smallest_detectable_drop(50) == 10.0
    assert th.smallest_detectable_drop(4) is None  # 2^-4 > 0.05: no outcome of 4 pairs reaches alpha
    assert th.power_warning("goal random", 100) is None
    assert "smallest drop it can detect is 10.0 pts" in th.power_warning("goal random", 50)
    assert "no drop can reach it" in th.power_warning("goal random", 2)
    # The shipped nightly example: 2 paired episodes, 100 % -> 0 %: p = 0.25, but the interval lies below -5
    collapse = PairedResult.of(PairedTable(0, 2, 0, 0))
    v = judge(collapse, th)
    assert v.status == "regressed" and "lies below -5" in v.text
    assert judge(PairedResult.of(PairedTable(0, 0, 2, 0)), th).status == "improved"


def test_nightly_report_warns_when_the_matrix_is_too_small(tmp_path):
    cfg = _config(tmp_path)  # 2 tasks x 10 trials = 20 paired episodes
    _baseline_night(cfg)
    report = night(cfg, fake_executor(lambda k: False))
    assert [c.verdict.status for c in report.checks] == ["regressed", "regressed"]
    assert any("20 paired episodes are too few" in w and "25.0 pts" in w for w in report.warnings())
