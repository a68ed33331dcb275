"""IVRA sweeps: grid expansion, pairing with one baseline, Holm-adjusted cells and the report files."""

from __future__ import annotations

import json

import pytest
from planted_stores import PLANTED_CHECKPOINT, STAND_IN, add_sweep, fake_executor, open_store

from libero_ivra.campaigns.reports import rerender
from libero_ivra.cli import main
from libero_ivra.campaigns.sweep import SweepGrid, run_sweep, sweep_specs
from libero_ivra.errors import UserError
from libero_ivra.report.sweep import sweep
from libero_ivra.report.writer import REPORT_FILES, write_sweep
from libero_ivra.stats import holm_adjust, mcnemar_exact, mcnemar_power
from libero_ivra.store import STORE_NAME


def _specs(grid: SweepGrid, suites=("goal",)):
    return sweep_specs(list(suites), "openvla", grid, tasks=(0, 1), trials=3, max_steps=10,
                       checkpoint=PLANTED_CHECKPOINT)


def test_grid_is_the_product_of_its_axes_paired_on_one_baseline():
    (plan,) = _specs(SweepGrid(first_layers=(19, 21), layer_counts=(1, 2), lambdas=(0.3, 0.7), positions=("P0",)))
    assert [(c.ivra.layers, c.ivra.lam) for c in plan.cells] == [
        ((19,), 0.3), ((19,), 0.7), ((19, 20), 0.3), ((19, 20), 0.7),
        ((21,), 0.3), ((21,), 0.7), ((21, 22), 0.3), ((21, 22), 0.7)]
    assert not plan.baseline.ivra.enabled and all(c.ivra.enabled for c in plan.cells)
    assert len({c.spec_hash for c in plan.cells} | {plan.baseline.spec_hash}) == 9
    assert {c.protocol_hash for c in plan.cells} == {plan.baseline.protocol_hash}  # paired: only the policy differs
    assert all(c.episode_keys() == plan.baseline.episode_keys() for c in plan.cells)
    assert plan.episodes == 6 * 9  # episodes x (cells + baseline)


def test_axes_left_out_keep_the_preset():
    (plan,) = _specs(SweepGrid(layer_counts=(1, 2, 3)))  # the paper's number-of-layers ablation from layer 20
    assert [c.ivra.layers for c in plan.cells] == [(20,), (20, 21), (20, 21, 22)]
    assert {(c.ivra.lam, c.ivra.position, c.ivra.source) for c in plan.cells} == {(0.3, "P0", "dino:-2")}
    (plan,) = _specs(SweepGrid(positions=("P0", "P2")))
    assert [(c.ivra.layers, c.ivra.position) for c in plan.cells] == [((20,), "P0"), ((20,), "P2")]


@pytest.mark.parametrize("grid, message", [
    (dict(lambdas=(0.3, 0.3)), "--ivra-lambda repeats a value"),
    (dict(layer_counts=(0, 1)), "--ivra-layer-count values must be at least 1"),
    (dict(first_layers=(-1,)), "--ivra-layer values must be 0 or more"),
])
def test_bad_grids_are_refused(grid, message):
    with pytest.raises(UserError, match=message):
        SweepGrid(**grid)


def test_bad_axis_value_is_refused_by_the_spec():
    with pytest.raises(UserError, match="IVRA lambda must lie in"):
        _specs(SweepGrid(lambdas=(0.3, 1.5)))


def test_baseline_runs_once_per_suite(tmp_path):
    calls = []
    executor = fake_executor(lambda k: k.trial < 2)

    def counting(spec, out):
        calls.append(spec.ivra.enabled)
        return executor(spec, out)

    plans = _specs(SweepGrid(lambdas=(0.3, 0.7)), suites=("goal", "spatial"))
    runs = run_sweep(plans, tmp_path, counting)
    assert calls == [True, False, True, False, True, True]  # the deepest grid point first (all equal here)
    assert [len(cells) for _, cells in runs] == [2, 2]


def _planted(tmp_path, strong: bool = True):
    """Baseline solves trials 0-4 of each task; cell lambda 0.7 adds trials 5-9 (c = 10) when ``strong``."""
    store = open_store(tmp_path)
    cells = [(dict(ivra_lambda=0.3), lambda k: k.trial < 5 or k.trial == 9),  # c = 2
             (dict(ivra_lambda=0.7), (lambda k: True) if strong else (lambda k: k.trial < 7)),  # c = 10 or 4
             (dict(ivra_lambda=0.3, ivra_layers=(19,)), lambda k: k.trial < 4),  # b = 2
             (dict(ivra_lambda=0.7, ivra_layers=(19,)), lambda k: k.trial < 5)]  # no change
    return store, add_sweep(store, cells, lambda k: k.trial < 5)


def test_cells_are_paired_with_the_baseline_and_holm_adjusted(tmp_path):
    store, (base, runs) = _planted(tmp_path)
    (suite,) = sweep(store, [(base, runs)]).suites
    assert suite.rows == ["20", "19"] and suite.columns == ["P0, lambda 0.3", "P0, lambda 0.7"]
    counts = [(c.pair.pooled.table.a_only, c.pair.pooled.table.b_only) for c in suite.cells]
    assert counts == [(0, 2), (0, 10), (2, 0), (0, 0)]
    raw = [mcnemar_exact(b, c) for b, c in counts]
    assert [c.pair.pooled.p_value for c in suite.cells] == raw
    assert [c.p_holm for c in suite.cells] == pytest.approx(holm_adjust(raw))
    assert suite.cells[1].p_holm == pytest.approx(4 * raw[1])  # the smallest p times the 4 cells
    assert suite.best is suite.cells[1] and suite.best.pair.pooled.delta_ci[0] > 0
    assert suite.cell("20", "P0, lambda 0.7") is suite.cells[1]
    # 20 episodes at the cells' pooled discordance 14/80 expect 3.5 discordant pairs: even all favouring
    # one side fall short of 80% power, so no difference is detectable
    assert suite.detectable is None and mcnemar_power(20, 14 / 80, 14 / 80) < 0.8


def test_best_cell_is_not_marked_when_its_interval_covers_zero(tmp_path):
    store, (base, runs) = _planted(tmp_path, strong=False)
    result = sweep(store, [(base, runs)])
    top = max(result.suites[0].cells, key=lambda c: c.pair.pooled.table.delta)
    assert top.pair.pooled.table.delta == pytest.approx(0.2) and top.pair.pooled.delta_ci[0] <= 0
    assert result.suites[0].best is None


def test_holm_adjustment():
    assert holm_adjust([0.01, 0.04, 0.03, 0.5]) == pytest.approx([0.04, 0.09, 0.09, 0.5])
    assert holm_adjust([0.5, 0.6]) == pytest.approx([1.0, 1.0])
    assert holm_adjust([]) == []


def test_report_files_and_rerender(tmp_path):
    store, (base, runs) = _planted(tmp_path)
    result = sweep(store, [(base, runs)])
    store.close()
    report = tmp_path / "sweep"
    write_sweep(report, tmp_path / STORE_NAME, result)
    assert sorted(p.name for p in report.iterdir()) == sorted(REPORT_FILES)
    doc = json.loads((report / "report.json").read_text())
    assert doc["kind"] == "sweep" and doc["source"]["suites"] == [[base, runs]]
    (suite,) = doc["suites"]
    assert suite["best"] == runs[1] and [c["c"] for c in suite["cells"]] == [2, 10, 0, 0]
    assert suite["cells"][1]["p_holm"] == pytest.approx(4 * mcnemar_exact(0, 10))
    assert doc["multiple_comparisons"].startswith("Each cell is its own test")
    md = (report / "report.md").read_text()
    assert "**best** +50.0" in md and "Holm" in md and "Multiple comparisons" in md
    assert "| 19 | +0.0 " not in md and "| 19 | -10.0 (" in md  # the grid row of layer 19
    html = (report / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 1 and 'class="best"' in html
    (report / "report.json").write_text(json.dumps({**doc, "suites": []}))
    rerender(report)
    assert json.loads((report / "report.json").read_text())["suites"][0]["best"] == runs[1]


def test_a_sweep_needs_a_baseline_without_ivra(tmp_path):
    store, (base, runs) = _planted(tmp_path)
    with pytest.raises(UserError, match="baseline without IVRA"):
        sweep(store, [(runs[0], runs[1:])])


@pytest.mark.parametrize("args, message", [
    (["--ivra-lambda", "x"], "--ivra-lambda must be a comma-separated list of numbers"),
    (["--ivra-lambda", "0.3,0.3"], "--ivra-lambda repeats a value"),
    (["--ivra-position", "P0,P9"], "IVRA position must be one of"),
    (["--ivra-layers-from", "20", "--ivra-layer-count", "0"], "--ivra-layer-count values must be at least 1"),
    (["--ivra-layer", "19,21", "--ivra-layer-count", "2,x"], "--ivra-layer-count must be a comma-separated list"),
    (["--workers", "0"], "workers must be at least 1"),
])
def test_bad_sweep_input_is_one_line_exit_2(tmp_path, capsys, args, message):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exc:
        main(["sweep", "--suite", "goal", "--model", STAND_IN, "--tasks", "0", "--trials", "1", *args,
              "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and err.startswith("error: ") and message in err and len(err.splitlines()) == 1
    assert not out.exists()
