"""Self-contained HTML reports: inline CSS, figures as PNG data URIs, no external requests.

The only links leaving the page are to episode videos, given relative to the report folder.
"""

from __future__ import annotations

import html
from collections.abc import Callable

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
from libero_ivra.report.plots import HeatCell, SuccessGroup, delta_plot, heatmap, history_plot, success_plot
from libero_ivra.report.published import PUBLISHED_NOTE
from libero_ivra.report.render_md import sweep_detectable, sweep_method
from libero_ivra.report.sweep import MULTIPLE_COMPARISONS, SuiteSweep, Sweep
from libero_ivra.report.verdict import NightlyReport

VideoLink = Callable[[str], str]  # stored video path -> href relative to the report

_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 1.5rem auto; max-width: 1200px;
       color: #1d232a; padding: 0 1rem; }
h1 { font-size: 1.5rem; } h2 { font-size: 1.2rem; margin-top: 2rem; border-bottom: 1px solid #ddd; }
h3 { font-size: 1.02rem; }
table { border-collapse: collapse; margin: 0.6rem 0 1rem; font-size: 0.85rem; }
th, td { border: 1px solid #d5d9de; padding: 0.25rem 0.5rem; text-align: right; }
th { background: #f1f3f5; } td:first-child, th:first-child { text-align: left; }
td.text { text-align: left; font-family: ui-monospace, monospace; font-size: 0.8rem; }
.warn { background: #fff4e5; border-left: 4px solid #e67e22; padding: 0.5rem 0.8rem; margin: 0.3rem 0; }
.method { color: #4a525a; font-size: 0.88rem; }
.regressed { background: #fde2e1; font-weight: 600; } .improved { background: #e3f6e8; }
.unchanged { background: #f6f7f8; } .nobaseline { background: #fff8d6; }
.published { color: #6b7178; font-style: italic; }
.best { background: #e3f6e8; font-weight: 600; } .note { background: #eef4fb; padding: 0.5rem 0.8rem; }
img { max-width: 100%; } figure { margin: 0.5rem 0 1rem; } figcaption { font-size: 0.8rem; color: #555; }
details { margin: 0.4rem 0; } .videos a { margin-right: 0.4rem; }
"""


def _e(x: object) -> str:
    return html.escape(str(x), quote=True)


def _page(title: str, body: list[str]) -> str:
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{_e(title)}</title><style>{_CSS}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n")


def _table(headers: list[str], rows: list[list[str]], row_classes: list[str] | None = None,
           raw_last: bool = False) -> str:
    """A table of escaped cells; with ``raw_last`` the last cell of each row is trusted HTML."""
    out = ["<table><thead><tr>" + "".join(f"<th>{_e(h)}</th>" for h in headers) + "</tr></thead><tbody>"]
    for i, row in enumerate(rows):
        cls = f' class="{row_classes[i]}"' if row_classes and row_classes[i] else ""
        cells = [f"<td>{_e(c)}</td>" for c in (row[:-1] if raw_last else row)]
        if raw_last:
            cells.append(f'<td class="videos">{row[-1]}</td>')
        out.append(f"<tr{cls}>" + "".join(cells) + "</tr>")
    return "\n".join(out + ["</tbody></table>"])


def _figure(uri: str, alt: str, caption: str) -> str:
    return f'<figure><img src="{uri}" alt="{_e(alt)}"><figcaption>{_e(caption)}</figcaption></figure>'


def _warnings(lines: list[str]) -> list[str]:
    return [f'<div class="warn"><strong>WARNING</strong> {_e(w)}</div>' for w in lines]


def _method(label_a: str, label_b: str, alpha: float) -> str:
    return (f'<p class="method">A = {_e(label_a)}, B = {_e(label_b)}, paired on identical episode keys (same '
            f"initial state and seed). Success intervals: {_e(RATE_INTERVAL)}, 95%. Delta = B - A in percentage "
            f"points; its interval: {_e(DELTA_INTERVAL)}, 95%. b = episodes A solved and B failed, c = the reverse. "
            f"Test: {_e(PAIRED_TEST)}. {_e(DETECTABLE.format(alpha=alpha))}. Diamonds and the last columns are "
            f"{PUBLISHED_NOTE}.</p>")


def _videos(pair: PairComparison, link: VideoLink) -> dict[int, str]:
    out = {}
    for t in pair.tasks:
        parts = []
        for trial, va, vb in t.videos:
            for side, v in (("A", va), ("B", vb)):
                if v:
                    parts.append(f'<a href="{_e(link(v))}">{side}{trial}</a>')
        out[t.task_id] = " ".join(parts)
    return out


def _runs_table(pair: PairComparison, label_a: str, label_b: str) -> str:
    a, b = fmt.run_rows(pair.a), fmt.run_rows(pair.b)
    return _table(["", f"A: {label_a}", f"B: {label_b}"], [[n, va, vb] for (n, va), (_, vb) in zip(a, b)])


def _pair_section(pair: PairComparison, label_a: str, label_b: str, link: VideoLink, heading: str) -> list[str]:
    tasks = fmt.sorted_tasks(pair)
    videos = _videos(pair, link)
    items = [(f"task {t.task_id}", t.result.table.delta, t.result.delta_ci) for t in tasks]
    rows = [[str(t.task_id), *fmt.result_cells(t.result), videos.get(t.task_id, "")] for t in tasks]
    out = [f"<{heading}>{_e(pair.suite_name)}: per-task deltas, by size</{heading}>",
           _figure(delta_plot(items, label_a, label_b), f"{pair.suite_name} per-task deltas",
                   f"{label_b} minus {label_a} per task, largest gain first; whiskers: paired 95% interval."),
           _table(["task", *fmt.RESULT_HEADERS, "videos"], rows, raw_last=True)]
    if pair.only_a or pair.only_b:
        out.append(f"<p>Left out (not in both runs): {pair.only_a} episodes of A, {pair.only_b} of B.</p>")
    out += [f"<details open><summary>runs and fingerprints ({_e(pair.suite_name)})</summary>",
            _runs_table(pair, label_a, label_b), "</details>"]
    return out


def comparison_body(c: Comparison, link: VideoLink, heading: int = 2) -> list[str]:
    h, h2 = f"h{heading}", f"h{heading + 1}"
    groups = [SuccessGroup(p.suite_name, p.pooled.rate_a or 0.0, p.pooled.ci_a, p.pooled.rate_b or 0.0, p.pooled.ci_b,
                           p.a.published, p.b.published) for p in c.pairs]
    if len(c.pairs) > 1:
        o = c.overall
        groups.append(SuccessGroup("all suites", o.rate_a or 0.0, o.ci_a, o.rate_b or 0.0, o.ci_b))
    rows = [[p.suite_name, *fmt.summary_cells(p.pooled, p.detectable), fmt.published(p.a.published),
             fmt.published(p.b.published)] for p in c.pairs]
    if len(c.pairs) > 1:
        rows.append(["all suites", *fmt.summary_cells(c.overall, c.overall_detectable), "", ""])
    out = [_method(c.label_a, c.label_b, c.alpha), f"<{h}>Per suite</{h}>",
           _figure(success_plot(groups, c.label_a, c.label_b, "success per suite"), "success per suite",
                   "Bars: measured success of A and B; whiskers: Wilson 95% intervals."),
           _table(["suite", *fmt.SUMMARY_HEADERS, f"A {PUBLISHED_NOTE}", f"B {PUBLISHED_NOTE}"], rows)]
    for pair in c.pairs:
        out += _pair_section(pair, c.label_a, c.label_b, link, h2)
    return out


def comparison_html(c: Comparison, link: VideoLink) -> str:
    title = f"Paired comparison: {c.label_a} vs {c.label_b}"
    return _page(title, [f"<h1>{_e(title)}</h1>", *_warnings(c.warnings()), *comparison_body(c, link)])


def nightly_html(r: NightlyReport, link: VideoLink) -> str:
    title = f"Nightly regression report: {r.night}"
    counts = {s: sum(c.verdict.status == s for c in r.checks) for s in ("regressed", "improved", "unchanged")}
    body = [f"<h1>{_e(title)}</h1>", *_warnings(r.warnings()),
            f"<p><strong>{counts['regressed']} regressed, {counts['improved']} improved, {counts['unchanged']} "
            f"unchanged</strong> of {len(r.checks)} configurations (exit code {r.exit_code}). "
            f"Store: <code>{_e(r.store)}</code>. <a href=\"history.html\">History across nights</a>.</p>",
            f'<p class="method">Each configuration is compared with its accepted baseline on the shared episodes. '
            f"Regression: {_e(r.thresholds.describe())}. Unchanged rows show the 95% interval of the difference "
            f"({_e(DELTA_INTERVAL)}).</p>", "<h2>Verdicts</h2>"]
    judged = [c for c in r.checks if c.comparison is not None]
    if judged:
        groups = [SuccessGroup(c.label, c.comparison.pooled.rate_a or 0.0, c.comparison.pooled.ci_a,
                               c.comparison.pooled.rate_b or 0.0, c.comparison.pooled.ci_b) for c in judged]
        body.append(_figure(success_plot(groups, "baseline", "tonight", "baseline vs tonight"), "baseline vs tonight",
                            "Bars: success of the accepted baseline and of tonight's run on shared episodes; "
                            "whiskers: Wilson 95% intervals."))
    classes = [c.verdict.status.replace(" ", "") if c.comparison else "nobaseline" for c in r.checks]
    body.append(_table(fmt.VERDICT_HEADER, [fmt.verdict_row(c) for c in r.checks], classes))
    for comparison in r.ivra_effect:
        body.append(f"<h2>IVRA effect tonight: {_e(comparison.label_a)} vs {_e(comparison.label_b)}</h2>")
        body += comparison_body(comparison, link, heading=3)
    if judged:
        body.append("<h2>Per task against the baseline (A = baseline, B = tonight)</h2>")
        for c in judged:
            body.append(f"<h3>{_e(c.label)}</h3>")
            body += _pair_section(c.comparison, "baseline", "tonight", link, "h4")
    return _page(title, body)


def history_html(nights: list[str], series: list[Series], store: str) -> str:
    title = "Nightly history"
    body = [f"<h1>{title}</h1>", f"<p>Store: <code>{_e(store)}</code>. <a href=\"report.html\">Latest report</a>.</p>"]
    if not series:
        return _page(title, body + ["<p>The store holds no runs yet.</p>"])
    body.append(_figure(history_plot(nights, series), "success across nights",
                        "Success per configuration and night; whiskers: Wilson 95% intervals."))
    rows = [[s.label, nights[p.night], p.run, f"{fmt.pct(p.rate)} ({p.successes}/{p.episodes})", fmt.ci(p.ci),
             "accepted baseline" if p.baseline else ""] for s in series for p in s.points]
    body.append(_table(["configuration", "night", "run", "success", "95% CI", ""], rows))
    return _page(title, body)


def _sweep_suite(s: SuiteSweep) -> list[str]:
    base = s.cells[0].pair.pooled
    best = s.best
    cells = {(c.layers, c.setting): HeatCell(c.pair.pooled.table.delta, c.pair.pooled.delta_ci,
                                             c.pair.pooled.p_value, c.p_holm, c is best) for c in s.cells}
    rows = [[c.layers, c.setting, str(c.pair.pooled.table.n),
             f"{fmt.pct(c.pair.pooled.rate_b)} ({c.pair.pooled.table.successes_b})", fmt.pts(c.pair.pooled.table.delta),
             fmt.pts_ci(c.pair.pooled.delta_ci), str(c.pair.pooled.table.a_only), str(c.pair.pooled.table.b_only),
             fmt.pvalue(c.pair.pooled.p_value), fmt.pvalue(c.p_holm), c.pair.b.run] for c in s.cells]
    best_text = f"{best.layers}, {best.setting} (outlined)" if best else "none (no interval excludes 0)"
    return [f"<h2>{_e(s.suite_name)}</h2>",
            f"<p>Baseline <code>{_e(s.baseline.run)}</code>: {fmt.pct(base.rate_a)} ({base.table.successes_a}/"
            f"{base.table.n}). Detectable difference: <strong>{_e(sweep_detectable(s))}</strong>. "
            f"Best cell: {_e(best_text)}.</p>",
            _figure(heatmap(s.rows, s.columns, cells, f"{s.suite_name}: IVRA minus baseline",
                            "IVRA layers", "position, lambda"), f"{s.suite_name} sweep heatmap",
                    "Colour and first line: paired delta in points; brackets: Newcombe 95% interval; exact McNemar "
                    "p and Holm-adjusted p across the suite's cells."),
            _table(["layers", "setting", "episodes", "IVRA success", "delta (pts)", "delta 95% CI", "b", "c",
                    "McNemar p", "Holm p", "run"], rows, ["best" if c is best else "" for c in s.cells]),
            f"<details><summary>baseline run and fingerprint ({_e(s.suite_name)})</summary>",
            _table(["", "baseline"], [[n, v] for n, v in fmt.run_rows(s.baseline)]), "</details>"]


def sweep_html(s: Sweep) -> str:
    title = f"IVRA sweep: {s.model}"
    body = [f"<h1>{_e(title)}</h1>", *_warnings(s.warnings()), f'<p class="method">{_e(sweep_method(s))}</p>',
            f'<p class="note"><strong>Multiple comparisons.</strong> {_e(MULTIPLE_COMPARISONS)}</p>']
    for suite in s.suites:
        body += _sweep_suite(suite)
    return _page(title, body)
