"""Success per configuration across nights, from every run in a nightly store.

The nightly store's ``nights.json`` lists which runs each night made; a run that no night
lists (e.g. one added with ``libero-ivra run --out STORE``) stands for a night of its own,
named by its start time.
"""

from __future__ import annotations

import json
import os
import time
from collections import defaultdict
from pathlib import Path

from libero_ivra.campaigns.baselines import load_baselines
from libero_ivra.errors import UserError
from libero_ivra.report.history import HistoryPoint, Series
from libero_ivra.stats import wilson_interval
from libero_ivra.store import Store

NIGHTS_NAME = "nights.json"


def load_nights(store_dir: Path) -> list[tuple[str, list[str]]]:
    """The nights in the order they ran: (night, e.g. ``2025-06-01 02:00:05``, its run names)."""
    path = store_dir / NIGHTS_NAME
    if not path.exists():
        return []
    try:
        return [(n["night"], list(n["runs"])) for n in json.loads(path.read_text(encoding="utf-8"))["nights"]]
    except (ValueError, KeyError, TypeError) as e:
        raise UserError(f"{path} is not a valid nights file ({e}); fix or remove it") from None


def record_night(store_dir: Path, night: str, runs: list[str]) -> None:
    """Append a night and its runs to ``nights.json`` (written atomically)."""
    path = store_dir / NIGHTS_NAME
    nights = json.loads(path.read_text(encoding="utf-8"))["nights"] if path.exists() else []
    nights.append({"night": night, "runs": runs})
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"nights": nights}, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def history(store: Store) -> tuple[list[str], list[Series]]:
    """The nights in time order and one series per configuration (spec hash); runs without episodes are left out."""
    store_dir = store.path.parent
    accepted = {b.run for b in load_baselines(store_dir).values()}
    recorded = load_nights(store_dir)
    night_of = {run: i for i, (_, runs) in enumerate(recorded) for run in runs}
    starts: dict[int, float] = {}
    runs = []
    for row in store.runs():
        episodes = store.episodes(row.run)
        if not episodes:
            continue
        index = night_of.get(row.run, len(recorded) + len(runs))  # an unlisted run is a night of its own
        starts[index] = min(starts.get(index, row.started_at), row.started_at)
        runs.append((row, index, episodes))
    order = sorted(starts, key=lambda i: (starts[i], i))
    position = {night: k for k, night in enumerate(order)}
    names = [recorded[i][0] if i < len(recorded) else time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(starts[i]))
             for i in order]
    grouped: dict[str, list[HistoryPoint]] = defaultdict(list)
    labels: dict[str, str] = {}
    for row, index, episodes in runs:
        s = sum(e.success for e in episodes)
        grouped[row.spec_hash].append(HistoryPoint(position[index], row.run, s, len(episodes),
                                                   wilson_interval(s, len(episodes)), row.run in accepted))
        labels[row.spec_hash] = row.stored_spec.label
    return names, sorted((Series(labels[h], h, pts) for h, pts in grouped.items()), key=lambda s: s.label)
