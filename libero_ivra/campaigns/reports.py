"""Rebuild report folders from the runs their ``report.json`` names."""

from __future__ import annotations

import json
from pathlib import Path

from libero_ivra.campaigns.nightly import build_report, write_night
from libero_ivra.errors import UserError
from libero_ivra.report.compare import compare
from libero_ivra.report.verdict import Thresholds
from libero_ivra.report.sweep import sweep
from libero_ivra.report.writer import write_comparison, write_sweep
from libero_ivra.store import Store


def rerender(report_dir: Path) -> Path:
    """Rebuild a report folder from the runs its ``report.json`` names; returns the HTML path."""
    path = report_dir / "report.json"
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        kind, source = doc["kind"], doc["source"]
    except FileNotFoundError:
        raise UserError(f"no report.json in {report_dir}") from None
    except (ValueError, KeyError, TypeError):
        raise UserError(f"{path} is not a libero-ivra report") from None
    if kind == "compare":
        store_path = Path(source["store"])
        with Store.open(store_path) as store:
            comparison = compare(store, [tuple(p) for p in source["pairs"]], tuple(source["labels"]))
        return write_comparison(report_dir, store_path, comparison)
    if kind == "sweep":
        store_path = Path(source["store"])
        with Store.open(store_path) as store:
            result = sweep(store, [(base, list(cells)) for base, cells in source["suites"]], source["alpha"])
        return write_sweep(report_dir, store_path, result)
    if kind == "nightly":
        report = build_report(Path(source["store"]), source["night"], [tuple(c) for c in source["checks"]],
                              Thresholds(source["alpha"], source["min_effect"]), source["fail_on_drift"])
        return write_night(report_dir, report)
    raise UserError(f"{path} has unknown report kind {kind!r}")
