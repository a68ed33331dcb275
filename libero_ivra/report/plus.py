"""A comparison's LIBERO-Plus results per dimension, as the leaderboard has them: IVRA off and on, paired.

The pairs of a comparison whose suites are LIBERO-Plus suites are pooled per dimension over the
base suites (the leaderboard scores each category over the four suites pooled), and per
difficulty level within a dimension. Coverage is the share of the dimension's classified tasks
(all four base suites) that ran in both runs. The published leaderboard rows (upstream README) are
shown beside them, marked not comparable where coverage is below 100 %; its noise column is
unverified (upstream issue #61: the official π0 scores 16.4-17.6 on sensor noise against the
reported 79.0).
"""

from __future__ import annotations

from dataclasses import dataclass

from libero_ivra.presets.plus import BASE_SUITES, DIMENSIONS, is_plus, plus_task, plus_tasks
from libero_ivra.report.compare import Comparison, PairedResult
from libero_ivra.stats import PairedTable

#: The upstream README leaderboard (%), per dimension in ``DIMENSIONS`` order, then the total.
LEADERBOARD = {
    "OpenVLA": (0.8, 3.5, 23.0, 8.1, 34.8, 15.2, 28.5, 15.6),
    "OpenVLA-OFT": (56.4, 31.9, 79.5, 88.7, 93.3, 75.8, 74.2, 69.6),
    "π0": (13.8, 6.0, 58.8, 85.0, 81.4, 79.0, 68.9, 53.6),
    "π0-FAST": (65.1, 21.6, 61.0, 73.2, 73.2, 74.4, 68.8, 61.6),
}
UNVERIFIED = ("noise",)
PUBLISHED_MARK = "◆"


@dataclass(frozen=True)
class DimensionResult:
    dimension: str
    pooled: PairedResult
    tasks_run: int
    tasks_total: int  # the dimension's classified tasks over the four base suites
    by_difficulty: dict[int | None, PairedResult]

    @property
    def coverage(self) -> float:
        return self.tasks_run / self.tasks_total

    def to_dict(self) -> dict:
        return {"dimension": self.dimension, "category": DIMENSIONS[self.dimension], **self.pooled.to_dict(),
                "tasks_run": self.tasks_run, "tasks_total": self.tasks_total, "coverage": self.coverage,
                "by_difficulty": {str(k): v.to_dict() for k, v in self.by_difficulty.items()},
                "published_unverified": self.dimension in UNVERIFIED}


def dimension_results(c: Comparison) -> list[DimensionResult]:
    """Per dimension with LIBERO-Plus pairs in ``c``, in leaderboard order; [] for a comparison without any."""
    tables: dict[str, PairedTable] = {}
    levels: dict[str, dict[int | None, PairedTable]] = {}
    tasks: dict[str, set[tuple[str, int]]] = {}
    for pair in c.pairs:
        for t in pair.tasks:
            if not is_plus(t.suite) or not t.result.table.n:
                continue
            task = plus_task(t.suite, t.task_id)
            tables[task.dimension] = tables.get(task.dimension, PairedTable(0, 0, 0, 0)) + t.result.table
            by_level = levels.setdefault(task.dimension, {})
            by_level[task.difficulty] = by_level.get(task.difficulty, PairedTable(0, 0, 0, 0)) + t.result.table
            tasks.setdefault(task.dimension, set()).add((t.suite, t.task_id))
    return [DimensionResult(d, PairedResult.of(tables[d]), len(tasks[d]),
                            sum(len(plus_tasks(f"{b}_plus_{d}")) for b in BASE_SUITES),
                            {k: PairedResult.of(v) for k, v in sorted(levels[d].items(), key=lambda kv: (kv[0] is None, kv[0] or 0))})
            for d in DIMENSIONS if d in tables]


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f}%"


def dimension_table(results: list[DimensionResult], label_a: str, label_b: str) -> tuple[list[str], list[list[str]]]:
    """(headers, rows): a column per dimension; rows A, B, delta with its interval and McNemar p, tasks
    run, the delta per difficulty level, and the published leaderboard rows."""
    headers = [""] + [r.dimension + (" (published unverified)" if r.dimension in UNVERIFIED else "") for r in results]
    rows = [
        [f"A {label_a}"] + [f"{_pct(r.pooled.rate_a)} ({r.pooled.table.n})" for r in results],
        [f"B {label_b}"] + [f"{_pct(r.pooled.rate_b)} ({r.pooled.table.n})" for r in results],
        ["delta (pts)"] + [f"{100 * r.pooled.table.delta:+.1f}" for r in results],
        ["delta 95% CI"] + [f"{100 * r.pooled.delta_ci[0]:+.1f} to {100 * r.pooled.delta_ci[1]:+.1f}" for r in results],
        ["McNemar p (b, c)"] + [f"{r.pooled.p_value:.3g} ({r.pooled.table.a_only}, {r.pooled.table.b_only})"
                                for r in results],
        ["tasks run"] + [f"{r.tasks_run} of {r.tasks_total} ({100 * r.coverage:.1f}%)" for r in results],
    ]
    levels = sorted({k for r in results for k in r.by_difficulty}, key=lambda k: (k is None, k or 0))
    for level in levels:
        rows.append([f"delta, difficulty {level if level is not None else 'none'}"] + [
            (f"{100 * r.by_difficulty[level].table.delta:+.1f} ({r.by_difficulty[level].table.n})"
             if level in r.by_difficulty else "-") for r in results])
    index = {d: i for i, d in enumerate(DIMENSIONS)}
    for model, values in LEADERBOARD.items():
        rows.append([f"{PUBLISHED_MARK} {model} (published, full protocol)"] + [
            f"{values[index[r.dimension]]:.1f}%" + ("" if r.coverage >= 1 else " (not comparable: coverage "
                                                     f"{100 * r.coverage:.1f}%)") for r in results])
    return headers, rows
