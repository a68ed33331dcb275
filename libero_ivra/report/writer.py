"""Report folders: ``report.md``, ``report.json`` and ``report.html`` (plus ``history.html`` for nightly),
for paired comparisons, single runs, nightly runs and IVRA sweeps.

``report.json`` records where its figures come from (the store and the run pairs), so the
folder can be rebuilt from the stored episodes at any time (``campaigns.reports.rerender``). The
store is named relative to the report folder, so an output folder that is moved or copied whole
re-renders from its own store.
"""

from __future__ import annotations

import html
import json
import os
import time
from pathlib import Path
from typing import Any
from urllib.parse import quote

from libero_ivra.errors import UserError
from libero_ivra.report.compare import Comparison
from libero_ivra.report.history import Series
from libero_ivra.report.plus import dimension_results
from libero_ivra.report.render_html import VideoLink, comparison_html, history_html, nightly_html, run_html, sweep_html
from libero_ivra.report.render_md import comparison_markdown, nightly_markdown, run_markdown, sweep_markdown
from libero_ivra.report.single import RunReport
from libero_ivra.report.sweep import Sweep
from libero_ivra.report.verdict import NightlyReport

REPORT_FILES = ("report.md", "report.json", "report.html")
NIGHTLY_FILES = (*REPORT_FILES, "history.html")


def relative_store(store: Path, report_dir: Path) -> str:
    """How ``report.json`` names a store (its file or folder): relative to the report folder."""
    return Path(os.path.relpath(store.resolve(), report_dir.resolve())).as_posix()


def stored_at(source: str, report_dir: Path) -> Path:
    """The store a ``report.json`` names; relative names (absolute ones in older reports) from the report folder."""
    return (report_dir / source).resolve()


def _video_link(store_dir: Path, report_dir: Path) -> VideoLink:
    """Videos stored relative to the store's folder (or absolute), linked relative to the report."""
    def link(path: str) -> str:
        p = Path(path)
        target = p if p.is_absolute() else store_dir / p
        return quote(Path(os.path.relpath(target.resolve(), report_dir.resolve())).as_posix())
    return link


def _write(report_dir: Path, files: dict[str, str]) -> None:
    try:
        report_dir.mkdir(parents=True, exist_ok=True)
        for name, text in files.items():
            tmp = report_dir / f".{name}.tmp"
            tmp.write_text(text, encoding="utf-8")
            os.replace(tmp, report_dir / name)
    except OSError as e:
        raise UserError(f"cannot write the report to {report_dir}: {e.strerror}") from None


def _json(kind: str, source: dict[str, Any], body: dict[str, Any], warnings: list[str]) -> str:
    doc = {"kind": kind, "generated_at": time.time(), "source": source, "warnings": warnings, **body}
    return json.dumps(doc, indent=2, sort_keys=False) + "\n"


#: Where ``compare`` and ``report --run`` write under OUT: one folder per comparison, named after its pair, one
#: per single run, named after the run, and an index page listing them all.
REPORTS_DIR = "reports"
INDEX_FILE = "index.html"


def comparison_folder(pairs: list[tuple[str, str]]) -> str:
    """The folder of a comparison, named after its (first) pair: ``A_vs_B``, ``A_vs_B_and_2_more`` for three suites."""
    (a, b), more = pairs[0], len(pairs) - 1
    return f"{a}_vs_{b}" + (f"_and_{more}_more" if more else "")


def sweep_folder(baselines: list[str]) -> str:
    """The folder of a sweep, named after its (first) baseline run: ``sweep_B``, ``sweep_B_and_1_more``."""
    more = len(baselines) - 1
    return f"sweep_{baselines[0]}" + (f"_and_{more}_more" if more else "")


def write_index(reports_dir: Path) -> Path:
    """``index.html`` listing every report folder under ``reports_dir``, newest first."""
    rows = []
    for folder in sorted(p for p in reports_dir.iterdir() if (p / "report.json").is_file()):
        try:
            doc = json.loads((folder / "report.json").read_text(encoding="utf-8"))
        except (OSError, ValueError, UnicodeDecodeError):
            continue  # a folder being written, or another tool's: the index lists the reports it can read
        source = doc.get("source", {})
        pairs = (source.get("pairs") or ([[source["run"]]] if source.get("run") else [])
                 or [[base, f"{len(cells)} grid points"] for base, cells in source.get("suites") or []])
        warnings = doc.get("warnings") or []
        rows.append((float(doc.get("generated_at") or 0), folder.name, doc.get("kind", "?"),
                     "; ".join(" vs ".join(p) for p in pairs), len(warnings)))
    rows.sort(reverse=True)
    items = "\n".join(
        f'<tr><td><a href="{html.escape(quote(name))}/report.html">{html.escape(name)}</a></td><td>{html.escape(kind)}</td>'
        f'<td>{html.escape(pairs)}</td><td>{time.strftime("%Y-%m-%d %H:%M", time.localtime(at))}</td>'
        f'<td>{warned or ""}</td></tr>'
        for at, name, kind, pairs, warned in rows)
    page = ("<!doctype html>\n<html><head><meta charset=\"utf-8\"><title>libero-ivra reports</title>"
            "<style>body{font-family:sans-serif;margin:2em}td,th{padding:.2em .8em;text-align:left}</style></head>\n"
            f"<body><h1>Reports in {html.escape(str(reports_dir.parent.name or reports_dir.parent))}</h1>\n"
            "<table><tr><th>report</th><th>kind</th><th>runs</th><th>written</th><th>warnings</th></tr>\n"
            f"{items}\n</table></body></html>\n")
    _write(reports_dir, {INDEX_FILE: page})
    return reports_dir / INDEX_FILE


def write_comparison(report_dir: Path, store_path: Path, comparison: Comparison) -> Path:
    """Write the three report files of a paired comparison; returns the HTML path."""
    source = {"store": relative_store(store_path, report_dir), "pairs": [[p.a.run, p.b.run] for p in comparison.pairs],
              "labels": [comparison.label_a, comparison.label_b]}
    link = _video_link(store_path.parent, report_dir)
    _write(report_dir, {
        "report.md": comparison_markdown(comparison),
        "report.json": _json("compare", source, {**comparison.to_dict(), "liberoplus": [
            d.to_dict() for d in dimension_results(comparison)]}, comparison.warnings()),
        "report.html": comparison_html(comparison, link),
    })
    return report_dir / "report.html"


def write_run(report_dir: Path, store_path: Path, report: RunReport) -> Path:
    """Write the three report files of one run; returns the HTML path."""
    source = {"store": relative_store(store_path, report_dir), "run": report.info.run}
    _write(report_dir, {
        "report.md": run_markdown(report),
        "report.json": _json("run", source, report.to_dict(), report.warnings()),
        "report.html": run_html(report, _video_link(store_path.parent, report_dir)),
    })
    return report_dir / "report.html"


def write_nightly(report_dir: Path, report: NightlyReport, nights: list[str], series: list[Series]) -> Path:
    """Write the nightly report files and the history page (``nights`` and ``series``); returns the HTML path."""
    store_dir = Path(report.store)
    source = {"store": relative_store(store_dir, report_dir), "night": report.night,
              "checks": [[c.run, c.baseline] for c in report.checks],
              "alpha": report.thresholds.alpha, "min_effect": report.thresholds.min_effect,
              "fail_on_drift": report.fail_on_drift}
    _write(report_dir, {
        "report.md": nightly_markdown(report),
        "report.json": _json("nightly", source, report.to_dict(), report.warnings()),
        "report.html": nightly_html(report, _video_link(store_dir, report_dir)),
        "history.html": history_html(nights, series, report.store),
    })
    return report_dir / "report.html"


def write_sweep(report_dir: Path, store_path: Path, sweep: Sweep) -> Path:
    """Write the three report files of an IVRA sweep; returns the HTML path."""
    source = {"store": relative_store(store_path, report_dir), "alpha": sweep.alpha,
              "suites": [[s.baseline.run, [c.pair.b.run for c in s.cells]] for s in sweep.suites]}
    _write(report_dir, {
        "report.md": sweep_markdown(sweep),
        "report.json": _json("sweep", source, sweep.to_dict(), sweep.warnings()),
        "report.html": sweep_html(sweep),
    })
    return report_dir / "report.html"
