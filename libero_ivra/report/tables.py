"""Per-task and per-suite success tables from the store (terminal and JSON)."""

from __future__ import annotations

from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table
from rich.text import Text

from libero_ivra.report.compare import protocol_departures
from libero_ivra.report.fmt import short
from libero_ivra.sim.benchmarks import task_instruction
from libero_ivra.spec import RunSpec
from libero_ivra.stats import wilson_interval
from libero_ivra.store import EpisodeRow, Store


def _summarise(rows: list[EpisodeRow]) -> dict[str, Any]:
    n = len(rows)
    s = sum(r.success for r in rows)
    low, high = wilson_interval(s, n)
    return {
        "episodes": n,
        "successes": s,
        "success_rate": s / n if n else None,
        "ci95": [low, high],
        "errors": sum(r.error is not None for r in rows),
        "mean_steps": sum(r.steps for r in rows) / n if n else None,
    }


def run_summary(store: Store, run: str) -> dict[str, Any]:
    rows = store.episodes(run)
    by_suite: dict[str, list[EpisodeRow]] = defaultdict(list)
    by_task: dict[tuple[str, int], list[EpisodeRow]] = defaultdict(list)
    for r in rows:
        by_suite[r.suite].append(r)
        by_task[(r.suite, r.task_id)].append(r)
    meta = store.get_run(run)
    spec = meta.stored_spec
    asked = len(spec.tasks) * spec.trials
    return {
        "run": run,
        # An interrupted run has no end time: it is marked in every table and in the JSON.
        "finished": meta.ended_at is not None,
        "episodes_stored": len(rows),
        "episodes_asked": asked,
        "departures": protocol_departures(meta.spec, spec),
        "label": meta.stored_spec.label,
        "policy": meta.stored_spec.policy_text,
        "numerics": meta.stored_spec.numerics,
        "n_action_steps": spec.action_steps.to_dict() if spec.action_steps else None,
        "spec": meta.spec,
        "spec_hash": meta.spec_hash,
        "settings": meta.stored_spec.protocol.settings,
        "settings_text": meta.stored_spec.protocol.settings_text,
        "suites": {suite: _summarise(rs) for suite, rs in sorted(by_suite.items())},
        "tasks": [{"suite": s, "task_id": t, "instruction": task_instruction(s, t), **_summarise(rs)}
                  for (s, t), rs in sorted(by_task.items())],
        "nodes": node_counts(store, run),
        "episodes": [{"suite": r.suite, "task_id": r.task_id, "trial": r.trial, "success": r.success, "steps": r.steps,
                      "wall_s": r.wall_s, "error": r.error, "seed": r.seed, "video": r.video_path}
                     for r in sorted(rows, key=lambda r: r.key)],
    }


def node_counts(store: Store, run: str) -> list[dict[str, Any]]:
    """The Ray nodes that ran the stored episodes of ``run``, most episodes first (empty for local runs)."""
    nodes = store.episode_nodes(run)
    counts = Counter(nodes.values())
    return [{"node_id": n.node_id, "ip": n.ip, "host": n.host, "label": n.label, "episodes": c}
            for n, c in sorted(counts.items(), key=lambda item: (-item[1], item[0].node_id))]


def results_summary(store: Store) -> list[dict[str, Any]]:
    return [run_summary(store, run) for run in store.run_names()]


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f}%"


def _task_table(summary: dict[str, Any]) -> Table:
    numerics = f", {summary['numerics']} numerics" if summary["numerics"] else ""
    steps = summary["n_action_steps"]
    numerics += f", n_action_steps {steps['value']} ({steps['source']})" if steps else ""
    title = f"{summary['run']}  ({summary['policy']}{numerics})"
    if not summary["finished"]:
        title += f"  UNFINISHED: {summary['episodes_stored']} of {summary['episodes_asked']} episodes"
    caption = summary["settings_text"]
    if summary["departures"]:
        caption += f"; not the full protocol: {', '.join(summary['departures'])}"
    table = Table(title=title, caption=caption)
    for col, justify in (("suite", "left"), ("task", "right"), ("instruction", "left"), ("success", "right"),
                         ("rate", "right"), ("95% CI", "right"), ("errors", "right"), ("mean steps", "right")):
        table.add_column(col, justify=justify)
    for t in summary["tasks"]:
        lo, hi = t["ci95"]
        table.add_row(t["suite"], str(t["task_id"]), Text(short(t["instruction"])), f"{t['successes']}/{t['episodes']}",
                      _pct(t["success_rate"]), f"{100 * lo:.1f}-{100 * hi:.1f}", str(t["errors"]),
                      f"{t['mean_steps']:.1f}")
    for suite, s in summary["suites"].items():
        lo, hi = s["ci95"]
        table.add_row(f"[bold]{suite}[/]", "all", "", f"{s['successes']}/{s['episodes']}", _pct(s["success_rate"]),
                      f"{100 * lo:.1f}-{100 * hi:.1f}", str(s["errors"]), f"{s['mean_steps']:.1f}", end_section=True)
    return table


def _node_table(summary: dict[str, Any]) -> Table:
    table = Table(title=f"{summary['run']}: episodes per Ray node")
    for col, justify in (("node", "left"), ("address", "left"), ("node id", "left"), ("episodes", "right")):
        table.add_column(col, justify=justify)
    for n in summary["nodes"]:
        table.add_row(n["host"], n["ip"], n["node_id"], str(n["episodes"]))
    return table


def _print_summary(console: Console, summary: dict[str, Any]) -> None:
    console.print(_task_table(summary))
    if summary["nodes"]:
        console.print(_node_table(summary))


def print_results(console: Console, summaries: list[dict[str, Any]]) -> None:
    if not summaries:
        console.print("the store holds no runs")
    for summary in summaries:
        _print_summary(console, summary)


def print_run_table(console: Console, store_path: Path, run: str, spec: RunSpec) -> None:
    """The per-task table of one run, restricted to the tasks the spec asked for."""
    if not run or not store_path.exists():
        return
    with Store.open(store_path) as store:
        summary = run_summary(store, run)
    wanted = set(spec.tasks)
    summary["tasks"] = [t for t in summary["tasks"] if t["task_id"] in wanted]
    _print_summary(console, summary)
