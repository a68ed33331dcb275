"""Self-contained HTML reports: inline CSS, figures as PNG data URIs, no external requests.

The pages are Jinja2 templates beside this module (``page.html`` and the page kinds that extend
it, their building blocks in ``parts.html``, the stylesheet ``report.css``), rendered with
autoescaping: every value reaching a page is text, escaped by construction, whatever a run
name, checkpoint path or label holds. This module decides what the pages show (numbers,
figures, links); the templates hold the markup. The only links leaving the page are to episode
videos, given relative to the report folder.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jinja2

from libero_ivra.report import fmt
from libero_ivra.report.compare import (
    DELTA_INTERVAL,
    DETECTABLE,
    PAIRED_TEST,
    RATE_INTERVAL,
    Comparison,
    PairComparison,
)
from libero_ivra.report.history import Series
from libero_ivra.report.plots import (
    HeatCell,
    SuccessGroup,
    delta_plot,
    heatmap,
    history_plot,
    rate_plot,
    success_plot,
)
from libero_ivra.report.plus import dimension_results, dimension_table
from libero_ivra.report.published import PUBLISHED_NOTE
from libero_ivra.report.render_md import PLUS_METHOD, sweep_detectable, sweep_method
from libero_ivra.report.single import RunReport
from libero_ivra.report.sweep import MULTIPLE_COMPARISONS, SuiteSweep, Sweep
from libero_ivra.report.verdict import NightlyReport

VideoLink = Callable[[str], str]  # stored video path -> href relative to the report

#: The page templates, beside this module; autoescape is on for every one of them.
TEMPLATES = jinja2.Environment(
    loader=jinja2.PackageLoader("libero_ivra.report", "."), autoescape=True, undefined=jinja2.StrictUndefined,
    trim_blocks=True, lstrip_blocks=True)
TEMPLATES.globals.update(RATE_INTERVAL=RATE_INTERVAL, DELTA_INTERVAL=DELTA_INTERVAL, PAIRED_TEST=PAIRED_TEST,
                         PUBLISHED_NOTE=PUBLISHED_NOTE, MULTIPLE_COMPARISONS=MULTIPLE_COMPARISONS)


@dataclass(frozen=True)
class Figure:
    uri: str  # a PNG data URI
    alt: str
    caption: str


@dataclass(frozen=True)
class Link:
    text: str
    href: str


@dataclass(frozen=True)
class Row:
    cells: list[str]
    css: str = ""  # the row's class, e.g. a verdict
    links: list[Link] | None = None  # a last cell of links (episode videos), in tables that have one


@dataclass(frozen=True)
class Table:
    headers: list[str]
    rows: list[Row]


def _render(template: str, title: str, **context: Any) -> str:
    return TEMPLATES.get_template(template).render(title=title, **context) + "\n"


def _runs_table(pair: PairComparison, label_a: str, label_b: str) -> Table:
    a, b = fmt.run_rows(pair.a), fmt.run_rows(pair.b)
    return Table(["", f"A: {label_a}", f"B: {label_b}"], [Row([n, va, vb]) for (n, va), (_, vb) in zip(a, b)])


def _pair_section(pair: PairComparison, label_a: str, label_b: str, link: VideoLink) -> dict[str, Any]:
    tasks = fmt.sorted_tasks(pair)
    items = [(f"task {t.task_id}", t.result.table.delta, t.result.delta_ci) for t in tasks]
    rows = [Row([str(t.task_id), fmt.short(t.instruction), *fmt.result_cells(t.result)],
                links=[Link(f"{side}{trial}", link(v)) for trial, va, vb in t.videos
                       for side, v in (("A", va), ("B", vb)) if v]) for t in tasks]
    return {
        "suite_name": pair.suite_name,
        "deltas": Figure(delta_plot(items, label_a, label_b), f"{pair.suite_name} per-task deltas",
                         f"{label_b} minus {label_a} per task, largest gain first; whiskers: paired 95% interval."),
        "tasks": Table(["task", "instruction", *fmt.RESULT_HEADERS, "videos"], rows),
        "only_a": pair.only_a, "only_b": pair.only_b,
        "runs": _runs_table(pair, label_a, label_b),
    }


def _comparison(c: Comparison, link: VideoLink) -> dict[str, Any]:
    groups = [SuccessGroup(p.suite_name, p.pooled.rate_a or 0.0, p.pooled.ci_a, p.pooled.rate_b or 0.0, p.pooled.ci_b,
                           p.a.published, p.b.published, fmt.full_protocol(p)) for p in c.pairs]
    rows = [Row([p.suite_name, *fmt.summary_cells(p.pooled, p.detectable), fmt.published(p.a.published, fmt.full_protocol(p)),
                 fmt.published(p.b.published, fmt.full_protocol(p))]) for p in c.pairs]
    if len(c.pairs) > 1:
        o = c.overall
        groups.append(SuccessGroup("all suites", o.rate_a or 0.0, o.ci_a, o.rate_b or 0.0, o.ci_b))
        rows.append(Row(["all suites", *fmt.summary_cells(o, c.overall_detectable), "", ""]))
    return {
        "label_a": c.label_a, "label_b": c.label_b, "detectable": DETECTABLE.format(alpha=c.alpha),
        "success": Figure(success_plot(groups, c.label_a, c.label_b, "success per suite"), "success per suite",
                          "Bars: measured success of A and B; whiskers: Wilson 95% intervals."),
        "suites": Table(["suite", *fmt.SUMMARY_HEADERS, f"A {PUBLISHED_NOTE}", f"B {PUBLISHED_NOTE}"], rows),
        "pairs": [_pair_section(p, c.label_a, c.label_b, link) for p in c.pairs],
        "plus": _plus_table(c), "plus_method": PLUS_METHOD,
    }


def _plus_table(c: Comparison) -> Table | None:
    """The LIBERO-Plus table, a column per dimension (None without LIBERO-Plus suites)."""
    if not (dimensions := dimension_results(c)):
        return None
    headers, rows = dimension_table(dimensions, c.label_a, c.label_b)
    return Table(headers, [Row(r) for r in rows])


def comparison_html(c: Comparison, link: VideoLink) -> str:
    return _render("comparison.html", f"Paired comparison: {c.label_a} vs {c.label_b}", warnings=c.warnings(),
                   notes=c.notes(), comparison=_comparison(c, link))


def run_html(r: RunReport, link: VideoLink) -> str:
    info = r.info
    suites = Table(["suite", *fmt.RATE_HEADERS, PUBLISHED_NOTE],
                   [Row([s.suite, *fmt.rate_cells(s), fmt.published(info.published, r.full_protocol)])
                    for s in r.suites])
    tasks = Table(["suite", "task", "instruction", *fmt.RATE_HEADERS, "videos"],
                  [Row([t.suite, str(t.task_id), fmt.short(t.instruction), *fmt.rate_cells(t)],
                       links=[Link(f"trial {trial}", link(v)) for trial, v in t.videos]) for t in r.tasks])
    items = [(f"task {t.task_id}", t.rate or 0.0, t.ci) for t in r.tasks]
    success = Figure(rate_plot(items, info.published, r.full_protocol, f"{info.run}: success per task"),
                     "success per task", "Bars: measured success per task; whiskers: Wilson 95% intervals; dashed "
                     f"line: the suite's rate, {PUBLISHED_NOTE}.")
    return _render("run.html", f"Run report: {info.run}", warnings=r.warnings(), notes=r.notes(),
                   intro=f"{info.policy_text} on {info.suite_name}. Success intervals: {RATE_INTERVAL}, 95%. "
                         "Episodes that ended with an error count as failures.",
                   success=success, suites=suites, tasks=tasks,
                   runs=Table(["", info.run], [Row([n, v]) for n, v in fmt.run_rows(info)]))


def nightly_html(r: NightlyReport, link: VideoLink) -> str:
    judged = [c for c in r.checks if c.comparison is not None]
    success = None
    if judged:
        groups = [SuccessGroup(c.label, c.comparison.pooled.rate_a or 0.0, c.comparison.pooled.ci_a,
                               c.comparison.pooled.rate_b or 0.0, c.comparison.pooled.ci_b) for c in judged]
        success = Figure(success_plot(groups, "baseline", "tonight", "baseline vs tonight"), "baseline vs tonight",
                         "Bars: success of the accepted baseline and of tonight's run on shared episodes; "
                         "whiskers: Wilson 95% intervals.")
    verdicts = [Row(fmt.verdict_row(c), c.verdict.status.replace(" ", "") if c.comparison else "nobaseline")
                for c in r.checks]
    return _render(
        "nightly.html", f"Nightly regression report: {r.night}", warnings=r.warnings(), notes=r.notes(),
        counts={s: sum(c.verdict.status == s for c in r.checks) for s in ("regressed", "improved", "unchanged")},
        configurations=len(r.checks), exit_code=r.exit_code, store=r.store, thresholds=r.thresholds.describe(),
        success=success, verdicts=Table(fmt.VERDICT_HEADER, verdicts),
        ivra_effect=[_comparison(c, link) for c in r.ivra_effect],
        against_baseline=[(c.label, _pair_section(c.comparison, "baseline", "tonight", link)) for c in judged])


def history_html(nights: list[str], series: list[Series], store: str) -> str:
    success = points = None
    if series:
        success = Figure(history_plot(nights, series), "success across nights",
                         "Success per configuration and night; whiskers: Wilson 95% intervals.")
        points = Table(["configuration", "night", "run", "success", "95% CI", ""], [
            Row([s.label, nights[p.night], p.run, f"{fmt.pct(p.rate)} ({p.successes}/{p.episodes})", fmt.ci(p.ci),
                 "accepted baseline" if p.baseline else ""]) for s in series for p in s.points])
    return _render("history.html", "Nightly history", store=store, success=success, points=points)


def _sweep_suite(s: SuiteSweep) -> dict[str, Any]:
    base = s.cells[0].pair.pooled
    best = s.best
    cells = {(c.layers, c.setting): HeatCell(c.pair.pooled.table.delta, c.pair.pooled.delta_ci,
                                             c.pair.pooled.p_value, c.p_holm, c is best) for c in s.cells}
    rows = [Row([c.layers, c.setting, str(c.pair.pooled.table.n),
                 f"{fmt.pct(c.pair.pooled.rate_b)} ({c.pair.pooled.table.successes_b})",
                 fmt.pts(c.pair.pooled.table.delta), fmt.pts_ci(c.pair.pooled.delta_ci),
                 str(c.pair.pooled.table.a_only), str(c.pair.pooled.table.b_only), fmt.pvalue(c.pair.pooled.p_value),
                 fmt.pvalue(c.p_holm), c.pair.b.run], "best" if c is best else "") for c in s.cells]
    return {
        "suite_name": s.suite_name, "baseline_run": s.baseline.run,
        "baseline_success": f"{fmt.pct(base.rate_a)} ({base.table.successes_a}/{base.table.n})",
        "detectable": sweep_detectable(s),
        "best": f"{best.layers}, {best.setting} (outlined)" if best else "none (no interval excludes 0)",
        "heatmap": Figure(heatmap(s.rows, s.columns, cells, f"{s.suite_name}: IVRA minus baseline", "IVRA layers",
                                  "position, lambda"), f"{s.suite_name} sweep heatmap",
                          "Colour and first line: paired delta in points; brackets: Newcombe 95% interval; exact "
                          "McNemar p and Holm-adjusted p across the suite's cells."),
        "cells": Table(["layers", "setting", "episodes", "IVRA success", "delta (pts)", "delta 95% CI", "b", "c",
                        "McNemar p", "Holm p", "run"], rows),
        "baseline": Table(["", "baseline"], [Row([n, v]) for n, v in fmt.run_rows(s.baseline)]),
    }


def sweep_html(s: Sweep) -> str:
    return _render("sweep.html", f"IVRA sweep: {s.model}", warnings=s.warnings(), method=sweep_method(s),
                   suites=[_sweep_suite(suite) for suite in s.suites])
