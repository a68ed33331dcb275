"""Paired comparison of two runs on their shared episode keys.

Two runs form a valid pair when they share episode keys and agree on everything but the
policy configuration (same ``protocol_hash``: suite, protocol, step limit, base seed), so a
shared key means the same initial state and the same seed. They must also agree on the
numerics mode (a policy setting, but one that changes how every policy computes, not which
policy is compared). Every figure here is computed from the stored episodes of the pair.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

from libero_ivra.errors import UserError
from libero_ivra.fingerprint import FieldChange, fingerprint_changes
from libero_ivra.report.drift import drift_warnings, frame_mismatches
from libero_ivra.report.published import published_rate
from libero_ivra.presets import IVRAConfig
from libero_ivra.sim.benchmarks import task_instruction
from libero_ivra.spec import ActionSteps, EpisodeKey, policy_text
from libero_ivra.stats import (
    PairedTable,
    mcnemar_exact,
    mcnemar_exact_greater,
    min_detectable_difference,
    paired_difference_interval,
    wilson_interval,
)
from libero_ivra.store import EpisodeRow, RunRow, Store

PAIRED_TEST = (
    "exact McNemar test (two-sided binomial test of the discordant pairs b and c against 1/2); "
    "pooled rows use the discordant pairs summed over all their episodes"
)
DELTA_INTERVAL = "Newcombe hybrid score interval for the difference of paired proportions (method 10, 1998)"
RATE_INTERVAL = "Wilson score interval"
ALPHA = 0.05  # the comparison reports' significance level
PLANNING_POWER = 0.8
DETECTABLE = (
    "Detectable (pts): the smallest paired difference this many episodes detect with 80% power, by the "
    "two-sided exact McNemar test at alpha {alpha:g}, at the measured rate of discordant pairs ('-': none "
    "reaches that power)"
)


def detectable_difference(episodes: int, discordance: float, alpha: float = ALPHA) -> float | None:
    """The smallest paired difference (a fraction) ``episodes`` detect at ``alpha`` with 80% power."""
    return min_detectable_difference(episodes, discordance, alpha, PLANNING_POWER)


def table_detectable(table: PairedTable, alpha: float = ALPHA) -> float | None:
    """``detectable_difference`` at the table's own size and discordance (None without discordant pairs)."""
    return detectable_difference(table.n, (table.a_only + table.b_only) / table.n, alpha) if table.n else None


@dataclass(frozen=True)
class PairedResult:
    """Paired statistics of B against A on one set of shared episodes."""

    table: PairedTable
    ci_a: tuple[float, float]
    ci_b: tuple[float, float]
    delta_ci: tuple[float, float]
    p_value: float  # two-sided exact McNemar
    p_worse: float  # one-sided: B worse than A
    p_better: float  # one-sided: B better than A

    @classmethod
    def of(cls, table: PairedTable) -> "PairedResult":
        return cls(
            table=table,
            ci_a=wilson_interval(table.successes_a, table.n),
            ci_b=wilson_interval(table.successes_b, table.n),
            delta_ci=paired_difference_interval(table),
            p_value=mcnemar_exact(table.a_only, table.b_only),
            p_worse=mcnemar_exact_greater(table.a_only, table.b_only),
            p_better=mcnemar_exact_greater(table.b_only, table.a_only),
        )

    @property
    def rate_a(self) -> float | None:
        return self.table.successes_a / self.table.n if self.table.n else None

    @property
    def rate_b(self) -> float | None:
        return self.table.successes_b / self.table.n if self.table.n else None

    def to_dict(self) -> dict[str, Any]:
        t = self.table
        return {
            "episodes": t.n, "successes_a": t.successes_a, "successes_b": t.successes_b,
            "rate_a": self.rate_a, "rate_b": self.rate_b, "ci95_a": list(self.ci_a), "ci95_b": list(self.ci_b),
            "delta": t.delta, "delta_ci95": list(self.delta_ci),
            "both": t.both, "b": t.a_only, "c": t.b_only, "neither": t.neither,
            "p_mcnemar": self.p_value, "p_worse": self.p_worse, "p_better": self.p_better,
        }


def protocol_departures(spec_dict: dict[str, Any], spec: Any) -> list[str]:
    """How a stored run departs from the full protocol its published rates were measured on: fewer tasks or
    trials than its suite has, a lower step limit than the protocol's; empty for a full-protocol run."""
    suite = spec_dict.get("suite_file", {})
    out = []
    n_tasks, trials = suite.get("n_tasks"), suite.get("trials")
    if n_tasks and len(spec.tasks) < n_tasks:
        out.append(f"{len(spec.tasks)} of {n_tasks} tasks")
    if trials and spec.trials < trials:
        out.append(f"{spec.trials} of {trials} trials")
    full_steps = _full_steps(spec.suite_name, spec.protocol)
    if full_steps and spec.max_steps < full_steps:
        out.append(f"{spec.max_steps} of {full_steps} steps")
    return out


def departure_note(label: str, departures: tuple[str, ...] | list[str]) -> str:
    """The note beside a run that departs from the full protocol, e.g. ``goal: not the full protocol (...)``."""
    return (f"{label}: not the full protocol ({', '.join(departures)}); published rates, measured on the full "
            "protocol, are not comparable")


def _full_steps(name: str, protocol: Any) -> int | None:
    """The protocol's own step limit for the suite: its ``max_steps``, else its per-suite table (LeRobot's
    protocols), else the suite's."""
    from libero_ivra.presets import load_suite

    try:
        return protocol.max_steps_for(load_suite(name))
    except UserError:  # a suite file that is not there any more: its step limit is unknown
        return protocol.max_steps or None



@dataclass(frozen=True)
class RunInfo:
    """What a report shows about one run: its configuration, hashes and fingerprint."""

    run: str
    suite_name: str
    benchmark: str
    model: str
    kind: str
    checkpoint: str | None
    ivra: IVRAConfig
    numerics: str | None  # None: a plumbing policy, or a run stored before the setting existed
    max_steps: int
    spec_hash: str
    policy_hash: str
    protocol_hash: str
    fingerprint: dict[str, Any]
    started_at: float
    ended_at: float | None
    episodes: int
    errors: int
    settings: str  # layouts and simulator, e.g. "layouts reference (openvla loop), simulator robosuite-1.4.1"
    asked: int = 0  # episodes the run's spec asks for (tasks x trials)
    departures: tuple[str, ...] = ()  # how the run departs from the full protocol (see ``protocol_departures``)
    action_steps: ActionSteps | None = None  # n_action_steps in effect and its source (chunking LeRobot kinds)

    @classmethod
    def of(cls, row: RunRow, episodes: list[EpisodeRow]) -> "RunInfo":
        spec = row.stored_spec
        return cls(
            asked=len(spec.tasks) * spec.trials, departures=tuple(protocol_departures(row.spec, spec)),
            run=row.run, suite_name=spec.suite_name, benchmark=spec.benchmark, model=spec.model, kind=spec.kind,
            checkpoint=spec.checkpoint, ivra=spec.ivra, numerics=spec.numerics, max_steps=spec.max_steps,
            spec_hash=row.spec_hash,
            policy_hash=row.policy_hash, protocol_hash=row.protocol_hash, fingerprint=row.fingerprint,
            started_at=row.started_at, ended_at=row.ended_at, episodes=len(episodes),
            errors=sum(e.error is not None for e in episodes), settings=spec.protocol.settings_text,
            action_steps=spec.action_steps,
        )

    @property
    def ivra_enabled(self) -> bool:
        return self.ivra.enabled

    @property
    def finished(self) -> bool:
        """Whether the run stored its last episode (an interrupted run has no end time)."""
        return self.ended_at is not None

    @property
    def status(self) -> str:
        """``finished``, or e.g. ``unfinished: 45 of 500 episodes``."""
        return "finished" if self.finished else f"unfinished: {self.episodes} of {self.asked} episodes"

    @property
    def policy_text(self) -> str:
        return policy_text(self.model, self.ivra)

    @property
    def published(self) -> float | None:
        return published_rate(self.model, self.kind, self.ivra_enabled, self.benchmark)

    def to_dict(self) -> dict[str, Any]:
        return {
            "run": self.run, "suite_name": self.suite_name, "suite": self.benchmark, "model": self.model,
            "kind": self.kind, "checkpoint": self.checkpoint, "numerics": self.numerics,
            "ivra": self.ivra.to_dict() if self.ivra.enabled else {"enabled": False}, "policy": self.policy_text,
            "max_steps": self.max_steps, "spec_hash": self.spec_hash, "policy_hash": self.policy_hash,
            "protocol_hash": self.protocol_hash, "fingerprint": self.fingerprint, "started_at": self.started_at,
            "ended_at": self.ended_at, "episodes": self.episodes, "errors": self.errors,
            "published_success": self.published, "settings": self.settings,
            "finished": self.finished, "episodes_asked": self.asked, "full_protocol": not self.departures,
            "departures": list(self.departures),
            "n_action_steps": self.action_steps.to_dict() if self.action_steps else None,
        }


@dataclass(frozen=True)
class TaskResult:
    suite: str  # benchmark name
    task_id: int
    result: PairedResult
    videos: list[tuple[int, str | None, str | None]] = field(default_factory=list)  # (trial, video A, video B)
    instruction: str = ""  # the task's language instruction, whole ("" when the benchmark is unknown)


@dataclass(frozen=True)
class PairComparison:
    """One pair of runs (one suite): per-task and pooled paired statistics, and drift."""

    a: RunInfo
    b: RunInfo
    tasks: list[TaskResult]
    pooled: PairedResult
    only_a: int  # episodes stored for A but not for B (left out)
    only_b: int
    fingerprint_changes: list[FieldChange]
    frame_mismatches: list[EpisodeKey]
    alpha: float = ALPHA
    errors_left_out: int = 0  # shared keys left out because A or B ended the episode with an error

    @property
    def suite_name(self) -> str:
        return self.a.suite_name

    @cached_property
    def detectable(self) -> float | None:
        """The smallest paired difference the pooled sample detects (see ``DETECTABLE``)."""
        return table_detectable(self.pooled.table, self.alpha)

    def notes(self) -> list[str]:
        """Unfinished runs and departures from the full protocol (what published rates were measured on)."""
        lines = [f"run {r.run} is {r.status}" for r in (self.a, self.b) if not r.finished]
        departed = self.a.departures or self.b.departures
        if departed:
            lines.append(departure_note(self.suite_name, departed))
        return lines

    def warnings(self, label_a: str, label_b: str) -> list[str]:
        left_out = ([f"{self.suite_name}: {self.errors_left_out} paired episode{'s' if self.errors_left_out != 1 else ''}"
                     f" left out: they ended with an error in {self.a.run} or {self.b.run} (an error is no "
                     "outcome; rerun the runs to replace them)"] if self.errors_left_out else [])
        return left_out + drift_warnings(f"{label_b} ({self.b.run})", f"{label_a} ({self.a.run})",
                                         self.fingerprint_changes, self.frame_mismatches, self.pooled.table.n)

    def to_dict(self) -> dict[str, Any]:
        return {
            "suite_name": self.suite_name, "run_a": self.a.run, "run_b": self.b.run,
            "pooled": self.pooled.to_dict(), "detectable_difference": self.detectable,
            "episodes_only_in_a": self.only_a, "episodes_only_in_b": self.only_b,
            "errors_left_out": self.errors_left_out,
            "published_a": self.a.published, "published_b": self.b.published,
            "fingerprint_changes": [{"field": c.field, "a": c.before, "b": c.after} for c in self.fingerprint_changes],
            "first_frame_mismatches": [[k.suite, k.task_id, k.trial] for k in self.frame_mismatches],
            "tasks": [{"suite": t.suite, "task_id": t.task_id, "instruction": t.instruction, **t.result.to_dict(),
                       "videos": [{"trial": i, "a": va, "b": vb} for i, va, vb in t.videos]} for t in self.tasks],
        }


@dataclass(frozen=True)
class Comparison:
    """Pairs of runs (typically one per suite) of policy A against policy B, and their pooled result."""

    label_a: str
    label_b: str
    pairs: list[PairComparison]
    overall: PairedResult
    alpha: float = ALPHA

    @cached_property
    def overall_detectable(self) -> float | None:
        return table_detectable(self.overall.table, self.alpha)

    def warnings(self) -> list[str]:
        return [w for p in self.pairs for w in p.warnings(self.label_a, self.label_b)]

    def notes(self) -> list[str]:
        return [n for p in self.pairs for n in p.notes()]

    def to_dict(self) -> dict[str, Any]:
        return {
            "label_a": self.label_a, "label_b": self.label_b,
            "tests": {"rate_interval": RATE_INTERVAL, "delta_interval": DELTA_INTERVAL, "paired_test": PAIRED_TEST,
                      "detectable": DETECTABLE.format(alpha=self.alpha)},
            "alpha": self.alpha, "overall": self.overall.to_dict(),
            "overall_detectable_difference": self.overall_detectable, "suites": [p.to_dict() for p in self.pairs],
            "runs": {r.run: r.to_dict() for p in self.pairs for r in (p.a, p.b)},
            "notes": self.notes(),
        }


def _protocol_differences(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    out = []
    for name in ("suite", "max_steps", "seed"):
        if a.get(name) != b.get(name):
            out.append(f"{name} {a.get(name)} vs {b.get(name)}")
    pa, pb = a.get("protocol") or {}, b.get("protocol") or {}
    out += [f"protocol {k} {pa.get(k)} vs {pb.get(k)}" for k in sorted(set(pa) | set(pb)) if pa.get(k) != pb.get(k)]
    return out


def check_pair(a: RunRow, b: RunRow) -> None:
    """Refuse (UserError) a pair that is not a valid paired comparison."""
    if a.run == b.run:
        raise UserError(f"cannot compare run {a.run!r} with itself")
    diffs = []
    if a.protocol_hash != b.protocol_hash:
        diffs = _protocol_differences(a.spec, b.spec) or ["the protocol hash"]
    numerics_a, numerics_b = a.stored_spec.numerics, b.stored_spec.numerics
    if numerics_a != numerics_b:
        diffs.append(f"numerics {numerics_a or 'unrecorded'} vs {numerics_b or 'unrecorded'}")
    if diffs:
        raise UserError(f"runs {a.run!r} and {b.run!r} differ in more than the policy configuration: "
                        f"{'; '.join(diffs)}")


def compare_runs(store: Store, run_a: str, run_b: str, exclude_errors: bool = True) -> PairComparison:
    """Pair two stored runs on their shared episode keys (refusing invalid pairs).

    A key whose episode ended with an error in either run is left out of the pairs and counted
    (``errors_left_out``, with a warning): an error is no outcome. ``exclude_errors=False`` counts
    them as failures instead (the nightly's verdicts do, and say so).
    """
    row_a, row_b = store.get_run(run_a), store.get_run(run_b)
    check_pair(row_a, row_b)
    eps_a, eps_b = store.episodes(run_a), store.episodes(run_b)
    by_a = {e.key: e for e in eps_a}
    by_b = {e.key: e for e in eps_b}
    shared = sorted(by_a.keys() & by_b.keys())
    if not shared:
        raise UserError(f"runs {run_a!r} ({len(by_a)} episodes) and {run_b!r} ({len(by_b)} episodes) "
                        "share no episode keys")
    errored = [k for k in shared if by_a[k].error is not None or by_b[k].error is not None] if exclude_errors else []
    if errored:
        shared = [k for k in shared if k not in set(errored)]
        if not shared:
            raise UserError(f"every episode runs {run_a!r} and {run_b!r} share ended with an error in one of them; "
                            "rerun them to replace the errors")
    per_task: dict[tuple[str, int], list[EpisodeKey]] = defaultdict(list)
    for key in shared:
        per_task[(key.suite, key.task_id)].append(key)
    tasks = []
    for (suite, task_id), keys in sorted(per_task.items()):
        table = PairedTable.from_outcomes((by_a[k].success, by_b[k].success) for k in keys)
        videos = [(k.trial, by_a[k].video_path, by_b[k].video_path) for k in keys
                  if by_a[k].video_path or by_b[k].video_path]
        tasks.append(TaskResult(suite, task_id, PairedResult.of(table), videos, task_instruction(suite, task_id)))
    pooled = sum((t.result.table for t in tasks), PairedTable(0, 0, 0, 0))
    return PairComparison(
        a=RunInfo.of(row_a, eps_a), b=RunInfo.of(row_b, eps_b), tasks=tasks, pooled=PairedResult.of(pooled),
        only_a=len(by_a) - len(shared) - len(errored), only_b=len(by_b) - len(shared) - len(errored),
        fingerprint_changes=fingerprint_changes(row_a.fingerprint, row_b.fingerprint),
        frame_mismatches=frame_mismatches([by_a[k] for k in shared], [by_b[k] for k in shared]),
        errors_left_out=len(errored),
    )


def side_labels(pairs: list[PairComparison]) -> tuple[str, str]:
    """Names for the two sides: the policy descriptions when they tell the sides apart, else A and B."""
    a = {p.a.policy_text for p in pairs}
    b = {p.b.policy_text for p in pairs}
    if len(a) == 1 and len(b) == 1 and a != b:
        return a.pop(), b.pop()
    return "A", "B"


def compare(store: Store, pairs: list[tuple[str, str]], labels: tuple[str, str] | None = None,
            exclude_errors: bool = True) -> Comparison:
    """Compare several run pairs (e.g. one per suite) and pool them (see ``compare_runs`` for errors)."""
    if not pairs:
        raise UserError("nothing to compare")
    results = [compare_runs(store, a, b, exclude_errors) for a, b in pairs]
    overall = sum((p.pooled.table for p in results), PairedTable(0, 0, 0, 0))
    label_a, label_b = labels or side_labels(results)
    return Comparison(label_a, label_b, results, PairedResult.of(overall))
