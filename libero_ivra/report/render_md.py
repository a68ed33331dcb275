"""Markdown reports: a paired comparison, a nightly regression report and an IVRA sweep."""

from __future__ import annotations

import html

from libero_ivra.report import fmt
from libero_ivra.report.compare import (
    DELTA_INTERVAL,
    DETECTABLE,
    PAIRED_TEST,
    RATE_INTERVAL,
    Comparison,
    PairComparison,
)
from libero_ivra.report.plus import dimension_results, dimension_table
from libero_ivra.report.published import PUBLISHED_NOTE
from libero_ivra.report.single import RunReport
from libero_ivra.report.sweep import MULTIPLE_COMPARISONS, SuiteSweep, Sweep, SweepCell
from libero_ivra.report.verdict import NightlyReport


def _text(value: str) -> str:
    """Text from data (paths, labels, messages) as Markdown shows it: raw HTML in it is escaped,
    so a checkpoint path holding ``<img ...>`` is shown, not rendered."""
    return html.escape(value, quote=False)


def _table(headers: list[str], rows: list[list[str]]) -> list[str]:
    def line(cells: list[str]) -> str:
        return "| " + " | ".join(_text(c).replace("|", "\\|") for c in cells) + " |"

    return [line(headers), "|" + "|".join("---" for _ in headers) + "|", *(line(r) for r in rows), ""]


def _warnings(lines: list[str]) -> list[str]:
    return [f"> **WARNING** {_text(w)}" for w in lines] + ([""] if lines else [])


def _notes(lines: list[str]) -> list[str]:
    return [f"> **NOTE** {n}" for n in lines] + ([""] if lines else [])


def _method(label_a: str, label_b: str, alpha: float) -> list[str]:
    return [
        f"A = {label_a}, B = {label_b}, paired on identical episode keys (same initial state and seed).",
        f"Success intervals: {RATE_INTERVAL}, 95%. Delta = B - A in percentage points; its interval: "
        f"{DELTA_INTERVAL}, 95%. b = episodes A solved and B failed, c = the reverse. Test: {PAIRED_TEST}. "
        f"{DETECTABLE.format(alpha=alpha)}.",
        "",
    ]


def _summary(comparison: Comparison) -> list[str]:
    rows = [[p.suite_name, *fmt.summary_cells(p.pooled, p.detectable), fmt.published(p.a.published, fmt.full_protocol(p)),
             fmt.published(p.b.published, fmt.full_protocol(p))] for p in comparison.pairs]
    if len(comparison.pairs) > 1:
        rows.append(["all suites", *fmt.summary_cells(comparison.overall, comparison.overall_detectable), "", ""])
    headers = ["suite", *fmt.SUMMARY_HEADERS, f"A {PUBLISHED_NOTE}", f"B {PUBLISHED_NOTE}"]
    return _table(headers, rows)


def _tasks(pair: PairComparison, heading: str) -> list[str]:
    rows = [[str(t.task_id), fmt.short(t.instruction), *fmt.result_cells(t.result)] for t in fmt.sorted_tasks(pair)]
    out = [f"{heading} {pair.suite_name}: per task, by delta", ""]
    out += _table(["task", "instruction", *fmt.RESULT_HEADERS], rows)
    if pair.only_a or pair.only_b:
        out += [f"Left out (not in both runs): {pair.only_a} episodes of A, {pair.only_b} of B.", ""]
    return out


def _runs(pair: PairComparison, label_a: str, label_b: str) -> list[str]:
    a, b = fmt.run_rows(pair.a), fmt.run_rows(pair.b)
    return _table(["", f"A: {label_a}", f"B: {label_b}"], [[n, va, vb] for (n, va), (_, vb) in zip(a, b)])


PLUS_METHOD = ("Each dimension pooled over its base suites, as the leaderboard scores it; in parentheses the "
               "episodes. The published rows are the upstream leaderboard's, on every task of the dimension.")


def comparison_body(c: Comparison, heading: str = "##") -> list[str]:
    out = _method(c.label_a, c.label_b, c.alpha) + [f"{heading} Per suite", ""] + _summary(c)
    if dimensions := dimension_results(c):
        out += [f"{heading} LIBERO-Plus per dimension", "", PLUS_METHOD, ""]
        out += _table(*dimension_table(dimensions, c.label_a, c.label_b))
    for pair in c.pairs:
        out += _tasks(pair, heading + "#")
    out += [f"{heading} Runs", ""]
    for pair in c.pairs:
        out += [f"{heading}# {pair.suite_name}", ""] + _runs(pair, c.label_a, c.label_b)
    return out


def comparison_markdown(c: Comparison) -> str:
    out = [f"# Paired comparison: {c.label_a} vs {c.label_b}", ""] + _warnings(c.warnings()) + _notes(c.notes()) + comparison_body(c)
    return "\n".join(out)


def run_markdown(r: RunReport) -> str:
    info = r.info
    out = [f"# Run report: {info.run}", ""] + _warnings(r.warnings()) + _notes(r.notes())
    out += [f"{info.policy_text} on {info.suite_name}. Success intervals: {RATE_INTERVAL}, 95%. Episodes that "
            "ended with an error count as failures.", "", "## Per suite", ""]
    out += _table(["suite", *fmt.RATE_HEADERS, PUBLISHED_NOTE],
                  [[s.suite, *fmt.rate_cells(s), fmt.published(info.published, r.full_protocol)] for s in r.suites])
    out += ["## Per task", ""]
    out += _table(["suite", "task", "instruction", *fmt.RATE_HEADERS],
                  [[t.suite, str(t.task_id), fmt.short(t.instruction), *fmt.rate_cells(t)] for t in r.tasks])
    out += ["## Run", ""] + _table(["", info.run], [[n, v] for n, v in fmt.run_rows(info)])
    return "\n".join(out)


def nightly_markdown(r: NightlyReport) -> str:
    counts = {s: sum(c.verdict.status == s for c in r.checks) for s in ("regressed", "improved", "unchanged")}
    out = [f"# Nightly regression report: {r.night}", ""] + _warnings(r.warnings()) + _notes(r.notes())
    out += [f"**{counts['regressed']} regressed, {counts['improved']} improved, {counts['unchanged']} unchanged** "
            f"of {len(r.checks)} configurations (exit code {r.exit_code}). Store: `{r.store}`.", "",
            f"Each configuration is compared with its accepted baseline on the shared episodes. Regression: "
            f"{r.thresholds.describe()}. Unchanged rows show the 95% interval of the difference "
            f"({DELTA_INTERVAL}).", "", "History: [history.html](history.html)", "", "## Verdicts", ""]
    out += _table(fmt.VERDICT_HEADER, [fmt.verdict_row(c) for c in r.checks])
    for comparison in r.ivra_effect:
        out += [f"## IVRA effect tonight: {comparison.label_a} vs {comparison.label_b}", ""]
        out += comparison_body(comparison, heading="###")
    details = [c for c in r.checks if c.comparison is not None]
    if details:
        out += ["## Per task against the baseline (A = baseline, B = tonight)", ""]
        for c in details:
            out += [f"### {c.label}", ""] + _table(
                ["task", "instruction", *fmt.RESULT_HEADERS],
                [[str(t.task_id), fmt.short(t.instruction), *fmt.result_cells(t.result)]
                 for t in fmt.sorted_tasks(c.comparison)])
            out += _runs(c.comparison, "baseline", "tonight")
    return "\n".join(out)


def sweep_method(s: Sweep) -> str:
    return (f"Each cell pairs one IVRA setting (B) with the suite's baseline, {s.model} without IVRA (A), on "
            f"identical episode keys. Delta = B - A in points with the {DELTA_INTERVAL}, 95%; p: {PAIRED_TEST}; "
            f"Holm: p-values adjusted across the suite's cells. The best cell (largest delta) is marked only when "
            f"its interval excludes 0. Detectable difference: the smallest paired difference a cell's episodes "
            f"detect with 80% power by the two-sided exact McNemar test at alpha {s.alpha:g}, at the rate of "
            f"discordant pairs pooled over the suite's cells.")


def sweep_detectable(s: SuiteSweep) -> str:
    if s.detectable is None:
        return "none at 80% power (too few discordant pairs)"
    return f"{fmt.detectable(s.detectable)} points"


def sweep_cell_text(cell: SweepCell, best: bool) -> str:
    r = cell.pair.pooled
    mark = "**best** " if best else ""
    return f"{mark}{fmt.pts(r.table.delta)} ({fmt.pts_ci(r.delta_ci)}; Holm p {fmt.pvalue(cell.p_holm)})"


def _sweep_suite(s: SuiteSweep) -> list[str]:
    base = s.cells[0].pair.pooled
    best = s.best
    out = [f"## {s.suite_name}", "",
           f"Baseline {s.baseline.run}: {fmt.pct(base.rate_a)} ({base.table.successes_a}/{base.table.n}). "
           f"Detectable difference: {sweep_detectable(s)}. "
           f"Best cell: {f'{best.layers}, {best.setting}' if best else 'none (no interval excludes 0)'}.", ""]
    grid = [[row] + [sweep_cell_text(c, c is best) if (c := s.cell(row, col)) else "-" for col in s.columns]
            for row in s.rows]
    out += _table(["layers", *s.columns], grid)
    rows = [[c.layers, c.setting, str(c.pair.pooled.table.n), f"{fmt.pct(c.pair.pooled.rate_b)} "
             f"({c.pair.pooled.table.successes_b})", fmt.pts(c.pair.pooled.table.delta),
             fmt.pts_ci(c.pair.pooled.delta_ci), str(c.pair.pooled.table.a_only), str(c.pair.pooled.table.b_only),
             fmt.pvalue(c.pair.pooled.p_value), fmt.pvalue(c.p_holm), c.pair.b.run] for c in s.cells]
    out += _table(["layers", "setting", "episodes", "IVRA success", "delta (pts)", "delta 95% CI", "b", "c",
                   "McNemar p", "Holm p", "run"], rows)
    return out


def sweep_markdown(s: Sweep) -> str:
    out = [f"# IVRA sweep: {s.model}", ""] + _warnings(s.warnings())
    out += [sweep_method(s), "", f"**Multiple comparisons.** {MULTIPLE_COMPARISONS}", ""]
    for suite in s.suites:
        out += _sweep_suite(suite)
    return "\n".join(out)
