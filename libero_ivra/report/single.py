"""One stored run on its own: success per task and per suite with Wilson intervals, beside the published rate.

No pairing and no test: a single run's report states what the run measured and how sure that is.
Episodes that ended with an error count as failures here (as in ``results``), and the report says how
many there were.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

from libero_ivra.report.compare import RATE_INTERVAL, RunInfo
from libero_ivra.sim.benchmarks import task_instruction
from libero_ivra.stats import wilson_interval
from libero_ivra.store import EpisodeRow, Store


@dataclass(frozen=True)
class Rate:
    """Success of one group of episodes (a task or a whole suite)."""

    suite: str  # benchmark name
    task_id: int | None  # None: the suite's pooled row
    episodes: int
    successes: int
    errors: int
    mean_steps: float | None
    instruction: str = ""  # the task's language instruction, whole ("" for a suite row or an unknown benchmark)
    videos: list[tuple[int, str]] = field(default_factory=list)  # (trial, stored video path)

    @property
    def rate(self) -> float | None:
        return self.successes / self.episodes if self.episodes else None

    @property
    def ci(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.episodes)

    def to_dict(self) -> dict[str, Any]:
        return {"suite": self.suite, **({} if self.task_id is None else {"task_id": self.task_id,
                                                                        "instruction": self.instruction}),
                "episodes": self.episodes, "successes": self.successes, "success_rate": self.rate,
                "ci95": list(self.ci), "errors": self.errors, "mean_steps": self.mean_steps,
                **({} if self.task_id is None else {"videos": [{"trial": t, "video": v} for t, v in self.videos]})}


def _rate(suite: str, task_id: int | None, rows: list[EpisodeRow], instruction: str = "") -> Rate:
    n = len(rows)
    return Rate(suite, task_id, n, sum(r.success for r in rows), sum(r.error is not None for r in rows),
                sum(r.steps for r in rows) / n if n else None, instruction,
                [(r.trial, r.video_path) for r in rows if r.video_path] if task_id is not None else [])


@dataclass(frozen=True)
class RunReport:
    """A single run's report: its configuration, per-task and per-suite success, and the published rate."""

    info: RunInfo
    tasks: list[Rate]
    suites: list[Rate]

    @property
    def full_protocol(self) -> bool:
        return not self.info.departures

    def notes(self) -> list[str]:
        """An unfinished run and a departure from the full protocol (what published rates were measured on)."""
        lines = [] if self.info.finished else [f"run {self.info.run} is {self.info.status}"]
        if self.info.departures:
            lines.append(f"{self.info.suite_name}: not the full protocol ({', '.join(self.info.departures)}); the "
                         "published rate, measured on the full protocol, is not comparable")
        return lines

    def warnings(self) -> list[str]:
        errors = sum(s.errors for s in self.suites)
        if not errors:
            return []
        return [f"{errors} episode{'s' if errors != 1 else ''} of {self.info.run} ended with an error and count as "
                "failures here (an error is no outcome; rerun the run to replace them)"]

    def to_dict(self) -> dict[str, Any]:
        return {"run": self.info.run, "tests": {"rate_interval": RATE_INTERVAL},
                "runs": {self.info.run: self.info.to_dict()}, "published_success": self.info.published,
                "published_comparable": self.full_protocol,
                "suites": [s.to_dict() for s in self.suites], "tasks": [t.to_dict() for t in self.tasks],
                "notes": self.notes()}


def run_report(store: Store, run: str) -> RunReport:
    """The report of one stored run."""
    row = store.get_run(run)
    episodes = store.episodes(run)
    by_suite: dict[str, list[EpisodeRow]] = defaultdict(list)
    by_task: dict[tuple[str, int], list[EpisodeRow]] = defaultdict(list)
    for e in sorted(episodes, key=lambda e: e.key):
        by_suite[e.suite].append(e)
        by_task[(e.suite, e.task_id)].append(e)
    return RunReport(
        info=RunInfo.of(row, episodes),
        tasks=[_rate(s, t, rows, task_instruction(s, t)) for (s, t), rows in sorted(by_task.items())],
        suites=[_rate(s, None, rows) for s, rows in sorted(by_suite.items())],
    )
