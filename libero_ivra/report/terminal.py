"""Short terminal summaries of comparisons, nightly reports, sweeps and plans (the files hold the detail)."""

from __future__ import annotations

from pathlib import Path

from rich.console import Console
from rich.table import Table
from rich.text import Text

from libero_ivra.report import fmt
from libero_ivra.report.compare import DETECTABLE, Comparison
from libero_ivra.planning import Plan
from libero_ivra.report.sweep import Sweep
from libero_ivra.report.verdict import NightlyReport

_STYLE = {"regressed": "bold red", "improved": "green", "unchanged": "", "no baseline": "yellow",
          "not comparable": "yellow"}


def _warn(console: Console, lines: list[str]) -> None:
    for w in lines:
        console.print(Text.assemble(("WARNING ", "bold yellow"), w))


def print_comparison(console: Console, c: Comparison, html: Path) -> None:
    _warn(console, c.warnings())
    for n in c.notes():
        console.print(Text.assemble(("NOTE ", "bold"), n))
    table = Table(title=f"A = {c.label_a}   B = {c.label_b}")
    for h in ["suite", *fmt.SUMMARY_HEADERS]:
        table.add_column(h, justify="left" if h == "suite" else "right")
    for p in c.pairs:
        table.add_row(p.suite_name, *fmt.summary_cells(p.pooled, p.detectable))
    if len(c.pairs) > 1:
        table.add_row("[bold]all suites[/]", *fmt.summary_cells(c.overall, c.overall_detectable))
    console.print(table)
    console.print(f"{DETECTABLE.format(alpha=c.alpha)}", highlight=False)
    console.print(f"report: {html.parent}/report.{{md,json,html}}", highlight=False)


def print_nightly(console: Console, r: NightlyReport, html: Path) -> None:
    _warn(console, r.warnings())
    for n in r.notes():
        console.print(Text.assemble(("NOTE ", "bold"), n))
    table = Table(title=f"nightly {r.night}")
    for h in ("configuration", "baseline", "tonight", "verdict"):
        table.add_column(h)
    for c in r.checks:
        p = c.comparison.pooled if c.comparison else None
        style = _STYLE.get(c.verdict.status, "")
        table.add_row(c.label, fmt.pct(p.rate_a) if p else "-", fmt.pct(p.rate_b if p else c.tonight_rate),
                      Text(c.verdict.text, style=style))
    console.print(table)
    console.print(f"report: {html}  (exit code {r.exit_code})", highlight=False)


def print_sweep(console: Console, s: Sweep, html: Path) -> None:
    _warn(console, s.warnings())
    for suite in s.suites:
        best = suite.best
        table = Table(title=f"{suite.suite_name}: IVRA minus baseline {suite.baseline.run} "
                            f"(detectable {fmt.detectable(suite.detectable)} pts)")
        for h in ("layers", "setting", "episodes", "delta (pts)", "delta 95% CI", "McNemar p", "Holm p", "best"):
            table.add_column(h, justify="left" if h in ("layers", "setting") else "right")
        for c in suite.cells:
            r = c.pair.pooled
            table.add_row(c.layers, c.setting, str(r.table.n), fmt.pts(r.table.delta), fmt.pts_ci(r.delta_ci),
                          fmt.pvalue(r.p_value), fmt.pvalue(c.p_holm), Text("best", style="green") if c is best else "")
        console.print(table)
    console.print(f"report: {html.parent}/report.{{md,json,html}}", highlight=False)


def print_plan(console: Console, plan: Plan) -> None:
    console.print(f"{plan.episodes} paired episodes detect a difference of {100 * plan.effect:.1f} points with "
                  f"{100 * plan.achieved_power:.1f}% power (two-sided exact McNemar, alpha {plan.alpha:g}), at "
                  f"discordance {100 * plan.discordance:.4g} points ({plan.discordance_source}): about "
                  f"{plan.discordant_pairs:.0f} discordant pairs expected.", highlight=False)
    for s in plan.suites:
        console.print(f"  {s.text()}", highlight=False, style="" if s.fits else "yellow")
