"""A crosscheck's result (``campaigns/crosscheck.py`` runs it) and its renderings: the terminal table,
the JSON document and the HTML page."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table as RichTable

from libero_ivra.report.render_html import Row, Table, _render
from libero_ivra.report.writer import _write

DIMENSIONS = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")


@dataclass(frozen=True)
class TaskCheck:
    """One task's agreement: per action dimension the max and mean absolute difference."""

    task_id: int
    episodes: int
    chunks: int  # replanning steps compared
    actions: int  # actions compared
    max_abs: tuple[float, ...]
    mean_abs: tuple[float, ...]
    gripper_agreement: float  # share of compared actions whose gripper signs agree
    first_parting: int | None  # the first env step with a difference above the tolerance (None: never)
    errors: tuple[str, ...] = ()


@dataclass(frozen=True)
class Crosscheck:
    driver: str  # e.g. "goal smolvla"
    other: str  # e.g. "ws://gpu-box:8000" or "goal smolvla (checkpoint /x)"
    suite: str
    tolerance: float
    tasks: tuple[TaskCheck, ...]

    @property
    def agree(self) -> bool:
        return all(t.first_parting is None and not t.errors for t in self.tasks)


def _parting(t: TaskCheck) -> str:
    return "never" if t.first_parting is None else f"step {t.first_parting}"


def _task_cells(t: TaskCheck) -> list[str]:
    return [str(t.task_id), str(t.episodes), str(t.chunks), f"{max(t.max_abs):.3g}", f"{sum(t.mean_abs) / 7:.3g}",
            f"{100 * t.gripper_agreement:.1f}%", _parting(t), str(len(t.errors))]


TASK_HEADERS = ["task", "episodes", "chunks", "max |diff|", "mean |diff|", "gripper signs agree", "first parts", "errors"]


def _intro(check: Crosscheck) -> str:
    verdict = "they agree" if check.agree else "they part"
    return (f"{check.suite}: {check.driver} drives the episodes; {check.other} answers the same observations at "
            f"every replanning step. Tolerance {check.tolerance:g}: {verdict}.")


def to_json(check: Crosscheck) -> str:
    doc: dict[str, Any] = {"kind": "crosscheck", "generated_at": time.time(), **asdict(check),
                           "dimensions": list(DIMENSIONS), "agree": check.agree}
    return json.dumps(doc, indent=2) + "\n"


def to_html(check: Crosscheck) -> str:
    tasks = Table(TASK_HEADERS, [Row(_task_cells(t)) for t in check.tasks])
    dims = Table(["task", *DIMENSIONS], [Row([str(t.task_id), *(f"{m:.3g} | {a:.3g}" for m, a in zip(t.max_abs, t.mean_abs))])
                                          for t in check.tasks])
    warnings = [f"task {t.task_id}: {len(t.errors)} episodes ended in an error, e.g. {t.errors[0]}"
                for t in check.tasks if t.errors]
    return _render("crosscheck.html", f"Crosscheck: {check.driver} vs {check.other}", intro=_intro(check),
                   tasks=tasks, dims=dims, warnings=warnings)


def write(folder: Path, check: Crosscheck) -> Path:
    """``crosscheck.json`` and ``crosscheck.html`` in ``folder``; returns the page."""
    _write(folder, {"crosscheck.json": to_json(check), "crosscheck.html": to_html(check)})
    return folder / "crosscheck.html"


def print_crosscheck(console: Console, check: Crosscheck, page: Path) -> None:
    table = RichTable(title=_intro(check), title_justify="left")
    for h in TASK_HEADERS:
        table.add_column(h)
    for t in check.tasks:
        table.add_row(*_task_cells(t))
    console.print(table)
    console.print(f"per dimension: {page}", highlight=False)
