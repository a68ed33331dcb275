"""Paired comparison of stored runs: statistics, refusals, drift warnings and report files."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
from planted_stores import PLANTED_CHECKPOINT, add_run, add_sweep, fingerprint, open_store, report_dir, spec

from libero_ivra.cli import main
from libero_ivra.errors import UserError
from libero_ivra.report.compare import compare, compare_runs
from libero_ivra.campaigns.reports import rerender
from libero_ivra.report.writer import REPORT_FILES, write_comparison
from libero_ivra.store import STORE_NAME, Store
from libero_ivra.stats import mcnemar_exact, mcnemar_power, min_detectable_difference


def _planted(tmp_path):
    """Task 0: A solves trials 0-7, B solves 0-5 and 8-9 (b=2, c=2); task 1: A solves 0-1, B solves 0-9 (c=8)."""
    store = open_store(tmp_path)
    a = add_run(store, spec(), lambda k: k.trial < 8 if k.task_id == 0 else k.trial < 2)
    b = add_run(store, spec(ivra=True), lambda k: (k.trial < 6 or k.trial >= 8) if k.task_id == 0 else True)
    return store, a, b


def test_per_task_and_pooled_paired_statistics(tmp_path):
    store, a, b = _planted(tmp_path)
    pair = compare_runs(store, a, b)
    t0, t1 = pair.tasks
    assert (t0.result.table.a_only, t0.result.table.b_only) == (2, 2)
    assert (t1.result.table.a_only, t1.result.table.b_only) == (0, 8)
    assert t1.result.table.delta == pytest.approx(0.8)
    assert t1.result.p_value == pytest.approx(mcnemar_exact(0, 8))
    pooled = pair.pooled
    assert (pooled.table.n, pooled.table.successes_a, pooled.table.successes_b) == (20, 10, 18)
    assert (pooled.table.a_only, pooled.table.b_only) == (2, 10)
    assert round(pooled.p_value, 4) == 0.0386  # the pooled discordant pairs 2 vs 10
    low, high = pooled.delta_ci
    assert low < 0.4 < high and low > 0
    assert pair.warnings("A", "B") == []


def test_overall_pools_suites(tmp_path):
    store = open_store(tmp_path)
    pairs = []
    for suite in ("goal", "spatial"):
        pairs.append((add_run(store, spec(suite=suite), lambda k: k.trial < 5),
                      add_run(store, spec(suite=suite, ivra=True), lambda k: k.trial < 7)))
    c = compare(store, pairs)
    assert [p.suite_name for p in c.pairs] == ["goal", "spatial"]
    assert (c.overall.table.n, c.overall.table.b_only, c.overall.table.a_only) == (40, 8, 0)
    assert c.label_a == "random" and c.label_b.startswith("random + IVRA")


def test_refuses_runs_with_different_protocol(tmp_path):
    store = open_store(tmp_path)
    a = add_run(store, spec(max_steps=20), lambda k: True)
    b = add_run(store, spec(max_steps=30, ivra=True), lambda k: True)
    with pytest.raises(UserError, match="differ in more than the policy configuration: max_steps 20 vs 30"):
        compare_runs(store, a, b)
    c = add_run(store, spec(suite="spatial", ivra=True), lambda k: True)
    with pytest.raises(UserError, match="suite libero_goal vs libero_spatial"):
        compare_runs(store, a, c)


def test_refuses_runs_with_different_layouts_or_simulator(tmp_path):
    store = open_store(tmp_path)
    a = add_run(store, spec(), lambda k: True)
    for setting, value in (("layouts", "first"), ("simulator", "robosuite-1.4.0")):
        s = spec(ivra=True)
        s = replace(s, preset=replace(s.preset, protocol=replace(s.preset.protocol, **{setting: value})))
        b = add_run(store, s, lambda k: True)
        with pytest.raises(UserError, match=f"protocol {setting} "):
            compare_runs(store, a, b)


def test_refuses_runs_without_shared_keys(tmp_path):
    store = open_store(tmp_path)
    a = add_run(store, spec(tasks=(0,)), lambda k: True)
    b = add_run(store, spec(tasks=(1,), ivra=True), lambda k: True)
    with pytest.raises(UserError, match="share no episode keys"):
        compare_runs(store, a, b)
    with pytest.raises(UserError, match="with itself"):
        compare_runs(store, a, a)


def test_partial_overlap_compares_shared_keys_only(tmp_path):
    store = open_store(tmp_path)
    a = add_run(store, spec(trials=10), lambda k: True)
    b = add_run(store, spec(trials=4, ivra=True), lambda k: False)
    pair = compare_runs(store, a, b)
    assert (pair.pooled.table.n, pair.only_a, pair.only_b) == (8, 12, 0)


def test_drift_warnings_for_fingerprint_and_first_frames(tmp_path):
    store = open_store(tmp_path)
    a = add_run(store, spec(), lambda k: True)
    b = add_run(store, spec(ivra=True), lambda k: True, fp=fingerprint(mujoco="3.3.3"),
                frame=lambda k: "other" if k.trial == 3 else f"frame-{k.task_id}-{k.trial}")
    c = compare(store, [(a, b)])
    warnings = c.warnings()
    assert any("mujoco 3.3.2 -> 3.3.3" in w for w in warnings)
    assert any("different first frames" in w and "2 of 20" in w for w in warnings)
    write_comparison(tmp_path / "report", tmp_path / STORE_NAME, c)
    head = (tmp_path / "report" / "report.md").read_text().splitlines()[:5]
    assert sum("WARNING" in line for line in head) == 2


def test_published_reference_columns(tmp_path):
    store = open_store(tmp_path)
    a = add_run(store, spec(model="openvla", checkpoint=PLANTED_CHECKPOINT), lambda k: True)
    b = add_run(store, spec(model="openvla", checkpoint=PLANTED_CHECKPOINT, ivra=True), lambda k: True)
    c = compare(store, [(a, b)])
    assert (c.pairs[0].a.published, c.pairs[0].b.published) == (79.2, 81.2)
    write_comparison(tmp_path / "report", tmp_path / STORE_NAME, c)
    md = (tmp_path / "report" / "report.md").read_text()
    assert "published, not measured here" in md and "79.2%" in md and "81.2%" in md


def test_published_rates_of_smolvla():
    from libero_ivra.report.published import published_rate

    assert [published_rate("smolvla", "smolvla", False, b) for b in ("libero_spatial", "libero_object", "libero_goal",
                                                                     "libero_10", "libero_90")] == [90.0, 96.0, 92.0, 71.0, None]
    assert published_rate("smolvla", "smolvla", True, "libero_goal") is None  # no IVRA result on SmolVLA is published


def test_published_rates_of_openvla_oft():
    """Per-suite OFT checkpoints have published rates; the combined one (another checkpoint of the kind) has none."""
    from libero_ivra.report.published import published_rate

    assert [published_rate("oft", "oft", False, b) for b in ("libero_spatial", "libero_object", "libero_goal",
                                                             "libero_10", "libero_90")] == [97.6, 98.4, 97.9, 94.5, None]
    assert published_rate("oft_combined", "oft", False, "libero_goal") is None
    assert published_rate("oft", "oft", True, "libero_goal") is None  # no IVRA result on OFT is published
    assert published_rate("my_openvla", "openvla", False, "libero_goal") == 79.2  # a custom preset of a kind


def test_cli_compare_runs_writes_reports_and_rerenders(tmp_path, capsys):
    store, a, b = _planted(tmp_path)
    store.close()
    main(["compare", "--runs", a, b, "--out", str(tmp_path)])
    for name in REPORT_FILES:
        assert (report_dir(tmp_path) / name).is_file()
    doc = json.loads((report_dir(tmp_path) / "report.json").read_text())
    assert doc["kind"] == "compare" and doc["source"]["pairs"] == [[a, b]]
    assert doc["overall"]["b"] == 2 and doc["overall"]["c"] == 10
    assert "McNemar" in doc["tests"]["paired_test"] and "Newcombe" in doc["tests"]["delta_interval"]
    (report_dir(tmp_path) / "report.html").unlink()
    rerender(report_dir(tmp_path))
    assert (report_dir(tmp_path) / "report.html").is_file()


def test_results_and_reports_show_layouts_and_simulator(tmp_path, capsys):
    store, a, b = _planted(tmp_path)
    store.close()
    main(["results", str(tmp_path)])
    assert "layouts reference (openvla loop), simulator robosuite-1.4.1" in capsys.readouterr().out
    main(["results", str(tmp_path), "--json"])
    settings = json.loads(capsys.readouterr().out)[0]["settings"]
    assert settings == {"layouts": "reference", "reference_loop": "openvla", "simulator": "robosuite-1.4.1"}
    main(["compare", "--runs", a, b, "--out", str(tmp_path)])
    md = (report_dir(tmp_path) / "report.md").read_text()
    assert "layouts reference (openvla loop), simulator robosuite-1.4.1" in md


def test_cli_refusal_is_one_line_exit_2(tmp_path, capsys):
    store = open_store(tmp_path)
    a = add_run(store, spec(tasks=(0,)), lambda k: True)
    b = add_run(store, spec(tasks=(1,), ivra=True), lambda k: True)
    store.close()
    with pytest.raises(SystemExit) as exc:
        main(["compare", "--runs", a, b, "--out", str(tmp_path)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "share no episode keys" in err and len(err.splitlines()) == 1
    with pytest.raises(SystemExit) as exc:
        main(["compare", "--out", str(tmp_path)])
    assert exc.value.code == 2


def test_every_report_states_the_detectable_difference(tmp_path, capsys):
    store, a, b = _planted(tmp_path)  # 20 pairs, 12 discordant
    bigger = [add_run(store, spec(suite="spatial", trials=50), lambda k: k.trial < 30),
              add_run(store, spec(suite="spatial", trials=50, ivra=True), lambda k: 3 <= k.trial < 35)]
    store.close()
    main(["compare", "--runs", a, b, "--out", str(tmp_path)])
    small = min_detectable_difference(20, 12 / 20)
    assert small is not None and mcnemar_power(20, 0.6, small) >= 0.8
    terminal = capsys.readouterr().out
    assert "Detectable (pts)" in terminal and f"{100 * small:.1f}" in terminal and "80% power" in terminal
    doc = json.loads((report_dir(tmp_path) / "report.json").read_text())
    assert doc["suites"][0]["detectable_difference"] == pytest.approx(small)
    assert doc["alpha"] == 0.05 and "80% power" in doc["tests"]["detectable"]
    md = (report_dir(tmp_path) / "report.md").read_text()
    assert "| delta 95% CI | detectable (pts) |" in md and f"| {100 * small:.1f} |" in md
    assert f"<td>{100 * small:.1f}</td>" in (report_dir(tmp_path) / "report.html").read_text()

    with Store.open(tmp_path / STORE_NAME) as s:
        c = compare(s, [(a, b), tuple(bigger)])
    large = min_detectable_difference(100, 16 / 100)  # 2 tasks x 50 trials, b = 6 and c = 10
    assert c.pairs[1].detectable == pytest.approx(large) and large < small
    assert c.overall_detectable == pytest.approx(min_detectable_difference(120, 28 / 120))


def test_a_moved_output_folder_rerenders_from_its_own_store_and_lists_every_file(tmp_path, capsys):
    first = tmp_path / "first"
    store, a, b = _planted(first)
    store.close()
    main(["compare", "--runs", a, b, "--out", str(first)])
    moved = tmp_path / "moved"
    first.rename(moved)  # the store the report was made from is not where it was
    (report_dir(moved) / "report.md").unlink()
    capsys.readouterr()
    main(["report", str(moved)])
    assert capsys.readouterr().out.splitlines() == [f"re-rendered {report_dir(moved) / name}" for name in REPORT_FILES] + [
        f"re-rendered {moved / 'reports' / 'index.html'}"]
    doc = json.loads((report_dir(moved) / "report.json").read_text())
    assert doc["source"]["store"] == f"../../{STORE_NAME}" and doc["overall"]["c"] == 10
    assert (report_dir(moved) / "report.md").is_file()


def test_a_sweep_report_with_a_nan_alpha_is_refused(tmp_path, capsys):
    """The cell agrees with its baseline everywhere: no discordant pair, so no test on the way reads alpha."""
    with open_store(tmp_path) as store:
        baseline, cells = add_sweep(store, [(dict(ivra_lambda=0.3), lambda k: k.trial < 5)], lambda k: k.trial < 5)
    (tmp_path / "report.json").write_text(json.dumps({"kind": "sweep", "source": {
        "store": str(tmp_path / STORE_NAME), "alpha": float("nan"), "suites": [[baseline, cells]]}}))
    with pytest.raises(SystemExit) as exc:
        main(["report", str(tmp_path)])
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and "alpha must lie strictly between 0 and 1, got nan" in err, err


def test_a_protocols_own_step_limits_decide_the_departure_note():
    """LeRobot's protocols stop spatial at 280 steps (OpenVLA's at 220), X-VLA's every suite at 800."""
    from types import SimpleNamespace

    from libero_ivra.presets import load_policy_preset
    from libero_ivra.report.compare import protocol_departures

    def steps(model: str, max_steps: int) -> list[str]:
        spec = SimpleNamespace(tasks=tuple(range(10)), trials=50, max_steps=max_steps, suite_name="spatial",
                               protocol=load_policy_preset(model).protocol)
        return protocol_departures({"suite_file": {"n_tasks": 10, "trials": 50}}, spec)

    assert steps("openvla", 20) == ["20 of 220 steps"] and steps("openvla", 220) == []
    assert steps("smolvla", 20) == ["20 of 280 steps"] and steps("smolvla", 250) == ["250 of 280 steps"]
    assert steps("xvla", 300) == ["300 of 800 steps"]
