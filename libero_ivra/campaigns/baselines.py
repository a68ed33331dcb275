"""Accepted baselines of a nightly store: one accepted run per configuration.

A configuration is a ``spec_hash`` (suite, protocol, step limit, seed and policy
configuration). The accepted runs live in ``baselines.json`` next to the store's
``results.sqlite``, written atomically, so that a nightly check always compares against a
run someone chose on purpose.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from libero_ivra.errors import UserError
from libero_ivra.store import Store

BASELINES_NAME = "baselines.json"


@dataclass(frozen=True)
class Baseline:
    spec_hash: str
    run: str
    label: str
    accepted_at: float


def _path(store_dir: Path) -> Path:
    return store_dir / BASELINES_NAME


def load_baselines(store_dir: Path) -> dict[str, Baseline]:
    """Accepted baselines by spec hash (empty when none was accepted yet)."""
    path = _path(store_dir)
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        return {h: Baseline(h, b["run"], b["label"], float(b["accepted_at"])) for h, b in data["baselines"].items()}
    except (ValueError, KeyError, TypeError) as e:
        raise UserError(f"{path} is not a valid baselines file ({e}); fix or remove it") from None


def _save(store_dir: Path, baselines: dict[str, Baseline]) -> None:
    data: dict[str, Any] = {
        "baselines": {h: {"run": b.run, "label": b.label, "accepted_at": b.accepted_at}
                      for h, b in sorted(baselines.items())}
    }
    path = _path(store_dir)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def accept(store_dir: Path, store: Store, runs: list[str]) -> list[Baseline]:
    """Make each run the accepted baseline of its configuration (replacing an earlier one)."""
    baselines = load_baselines(store_dir)
    accepted = []
    for run in runs:
        row = store.get_run(run)
        if not store.finished_keys(run):
            raise UserError(f"run {run!r} has no episodes; it cannot be a baseline")
        label = row.stored_spec.label
        b = Baseline(row.spec_hash, run, label, time.time())
        baselines[row.spec_hash] = b
        accepted.append(b)
    _save(store_dir, baselines)
    return accepted


def latest_runs(store: Store) -> list[str]:
    """The most recent run with episodes of every configuration in the store."""
    latest: dict[str, str] = {}
    for row in store.runs():
        if store.finished_keys(row.run):
            latest[row.spec_hash] = row.run
    return list(latest.values())
