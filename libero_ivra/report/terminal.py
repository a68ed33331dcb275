"""Short terminal summaries of a comparison and of a nightly report (the files hold the detail)."""

from __future__ import annotations

from pathlib import Path

from rich.console import Console
from rich.table import Table
from rich.text import Text

from libero_ivra.report import fmt
from libero_ivra.report.compare import Comparison
from libero_ivra.report.verdict import NightlyReport

_STYLE = {"regressed": "bold red", "improved": "green", "unchanged": "", "no baseline": "yellow",
          "not comparable": "yellow"}


def _warn(console: Console, lines: list[str]) -> None:
    for w in lines:
        console.print(Text.assemble(("WARNING ", "bold yellow"), w))


def print_comparison(console: Console, c: Comparison, html: Path) -> None:
    _warn(console, c.warnings())
    table = Table(title=f"A = {c.label_a}   B = {c.label_b}")
    for h in ["suite", *fmt.RESULT_HEADERS]:
        table.add_column(h, justify="left" if h == "suite" else "right")
    for p in c.pairs:
        table.add_row(p.suite_name, *fmt.result_cells(p.pooled))
    if len(c.pairs) > 1:
        table.add_row("[bold]all suites[/]", *fmt.result_cells(c.overall))
    console.print(table)
    console.print(f"report: {html.parent}/report.{{md,json,html}}", highlight=False)


def print_nightly(console: Console, r: NightlyReport, html: Path) -> None:
    _warn(console, r.warnings())
    table = Table(title=f"nightly {r.night}")
    for h in ("configuration", "baseline", "tonight", "verdict"):
        table.add_column(h)
    for c in r.checks:
        p = c.comparison.pooled if c.comparison else None
        style = _STYLE.get(c.verdict.status, "")
        table.add_row(c.label, fmt.pct(p.rate_a) if p else "-", fmt.pct(p.rate_b) if p else "-",
                      Text(c.verdict.text, style=style))
    console.print(table)
    console.print(f"report: {html}  (exit code {r.exit_code})", highlight=False)
