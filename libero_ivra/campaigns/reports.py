"""Single-run reports, and rebuilding report folders from the runs their ``report.json`` names."""

from __future__ import annotations

import json
from pathlib import Path

from libero_ivra.campaigns.nightly import build_report, write_night
from libero_ivra.errors import UserError
from libero_ivra.report.compare import compare
from libero_ivra.report.single import run_report
from libero_ivra.report.verdict import Thresholds
from libero_ivra.report.sweep import sweep
from libero_ivra.report.writer import (
    NIGHTLY_FILES,
    REPORT_FILES,
    REPORTS_DIR,
    stored_at,
    write_comparison,
    write_index,
    write_run,
    write_sweep,
)
from libero_ivra.store import Store


def report_run(store_path: Path, run: str, report_dir: Path | None = None) -> Path:
    """Write the report of one stored run (to ``OUT/reports/<run>/`` by default, listed on the index page);
    returns the HTML path."""
    with Store.open(store_path) as store:
        report = run_report(store, run)
    reports = store_path.parent / REPORTS_DIR
    html = write_run(report_dir or reports / run, store_path, report)
    if html.parent.parent == reports:
        write_index(reports)
    return html


def rerender(report_dir: Path) -> list[Path]:
    """Rebuild a report folder from the runs its ``report.json`` names; returns every file written.

    The store is found relative to the report folder (see ``report.writer.relative_store``).
    """
    path = report_dir / "report.json"
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        kind, source = doc["kind"], doc["source"]
    except FileNotFoundError:
        raise UserError(f"no report.json in {report_dir}") from None
    except (ValueError, KeyError, TypeError, UnicodeDecodeError):
        raise UserError(f"{path} is not a libero-ivra report") from None
    try:
        if kind == "compare":
            store_path = stored_at(source["store"], report_dir)
            with Store.open(store_path) as store:
                comparison = compare(store, [tuple(p) for p in source["pairs"]], tuple(source["labels"]))
            write_comparison(report_dir, store_path, comparison)
            return [report_dir / name for name in REPORT_FILES]
        if kind == "run":
            store_path = stored_at(source["store"], report_dir)
            with Store.open(store_path) as store:
                report = run_report(store, source["run"])
            write_run(report_dir, store_path, report)
            return [report_dir / name for name in REPORT_FILES]
        if kind == "sweep":
            store_path = stored_at(source["store"], report_dir)
            with Store.open(store_path) as store:
                result = sweep(store, [(base, list(cells)) for base, cells in source["suites"]], source["alpha"])
            write_sweep(report_dir, store_path, result)
            return [report_dir / name for name in REPORT_FILES]
        if kind == "nightly":
            report = build_report(stored_at(source["store"], report_dir), source["night"],
                                  [tuple(c) for c in source["checks"]],
                                  Thresholds(source["alpha"], source["min_effect"]), source["fail_on_drift"])
            write_night(report_dir, report)
            return [report_dir / name for name in NIGHTLY_FILES]
    except (KeyError, TypeError, ValueError) as e:  # an edited or damaged report.json
        raise UserError(f"{path} does not name stored runs in the expected form ({type(e).__name__}: {e}); "
                        "rebuild the report with the command that made it") from None
    raise UserError(f"{path} has unknown report kind {kind!r}")
