"""Nightly verdicts: each configuration's run against its accepted baseline.

A configuration regresses when the one-sided exact McNemar test of "tonight is worse than
the baseline" on the shared episodes has p < alpha *and* the success rate dropped by at
least the minimum effect, or when the whole paired 95% interval of the difference lies below
minus the minimum effect (few episodes: the exact test needs at least ``log2(1/alpha)``
discordant pairs and may never reach alpha); it improves under the mirror conditions;
otherwise it is unchanged and the row shows the interval.

A configuration with too few episodes for the test to see a drop of the minimum effect is
warned about, with the smallest drop it can detect.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from libero_ivra.errors import UserError
from libero_ivra.report.compare import Comparison, PairComparison, PairedResult, RunInfo, departure_note

REGRESSED, IMPROVED, UNCHANGED, NO_BASELINE, NOT_COMPARABLE = (
    "regressed", "improved", "unchanged", "no baseline", "not comparable")


@dataclass(frozen=True)
class Thresholds:
    alpha: float = 0.05  # one-sided significance level
    min_effect: float = 5.0  # minimum change of the success rate, in percentage points

    def __post_init__(self) -> None:
        if not 0.0 < self.alpha < 1.0:
            raise UserError(f"alpha must lie strictly between 0 and 1, got {self.alpha}")
        if not 0 <= self.min_effect <= 100:  # also refuses nan: "at least nan points" judges nothing
            raise UserError(f"the minimum effect must be from 0 to 100 percentage points, got {self.min_effect}")

    def describe(self) -> str:
        return (f"one-sided exact McNemar test at alpha = {self.alpha:g} on the paired episodes, "
                f"and a change of at least {self.min_effect:g} percentage points; or a paired 95% interval "
                f"wholly below -{self.min_effect:g} or above +{self.min_effect:g} points")

    def smallest_detectable_drop(self, n: int) -> float | None:
        """The smallest drop (in points) the exact test can call significant on ``n`` paired episodes, or None.

        The most extreme outcome, ``b`` lost pairs and none gained, has one-sided p = 2^-b, so the
        test needs ``b`` with 2^-b < alpha.
        """
        needed = math.floor(math.log2(1 / self.alpha)) + 1
        return 100 * needed / n if needed <= n else None

    def power_warning(self, label: str, n: int) -> str | None:
        """A warning when ``n`` paired episodes cannot show a drop of the minimum effect at alpha."""
        drop = self.smallest_detectable_drop(n)
        if drop is not None and drop <= self.min_effect:
            return None
        can = (f"the smallest drop it can detect is {drop:.1f} pts" if drop is not None
               else f"no drop can reach it; only a 95% interval wholly below -{self.min_effect:g} pts flags a regression")
        episodes = f"{n} paired episodes are" if n != 1 else "1 paired episode is"
        return (f"{label}: {episodes} too few for the exact test at alpha = {self.alpha:g} to detect a"
                f" {self.min_effect:g}-pt drop: {can}")


@dataclass(frozen=True)
class Verdict:
    status: str
    text: str  # e.g. "unchanged (CI -4.1 to +3.0 pts)"


def _pts(x: float) -> str:
    return f"{100 * x:+.1f}"


def judge(result: PairedResult, thresholds: Thresholds) -> Verdict:
    """The verdict for one configuration: B is tonight's run, A its baseline."""
    delta = 100 * result.table.delta
    low, high = result.delta_ci
    if result.p_worse < thresholds.alpha and -delta >= thresholds.min_effect:
        return Verdict(REGRESSED, f"regressed ({delta:+.1f} pts, one-sided p = {result.p_worse:.4f})")
    if result.p_better < thresholds.alpha and delta >= thresholds.min_effect:
        return Verdict(IMPROVED, f"improved ({delta:+.1f} pts, one-sided p = {result.p_better:.4f})")
    if 100 * high < -thresholds.min_effect:
        return Verdict(REGRESSED, f"regressed ({delta:+.1f} pts, CI {_pts(low)} to {_pts(high)} pts lies below "
                                  f"-{thresholds.min_effect:g})")
    if 100 * low > thresholds.min_effect:
        return Verdict(IMPROVED, f"improved ({delta:+.1f} pts, CI {_pts(low)} to {_pts(high)} pts lies above "
                                 f"+{thresholds.min_effect:g})")
    return Verdict(UNCHANGED, f"unchanged (CI {_pts(low)} to {_pts(high)} pts)")


@dataclass(frozen=True)
class ConfigCheck:
    """One configuration of the night: tonight's run, its baseline and the verdict."""

    label: str  # e.g. "goal openvla+IVRA"
    run: str
    baseline: str | None
    comparison: PairComparison | None
    verdict: Verdict
    tonight: RunInfo | None = None  # tonight's run, known with or without a baseline
    successes: int | None = None  # tonight's successes over its ``tonight.episodes`` (errors count as failures)

    @property
    def tonight_rate(self) -> float | None:
        """Tonight's success rate on all its episodes (with no baseline there are no shared ones to pool)."""
        if self.tonight is None or self.successes is None or not self.tonight.episodes:
            return None
        return self.successes / self.tonight.episodes

    def notes(self) -> list[str]:
        """Tonight's run when it departs from the full protocol (fewer tasks, trials or steps)."""
        if self.tonight is None or not self.tonight.departures:
            return []
        return [departure_note(self.label, self.tonight.departures)]

    def warnings(self) -> list[str]:
        if self.comparison is None:
            return []
        return [f"{self.label}: {w}" for w in self.comparison.warnings("baseline", "tonight")]

    def to_dict(self) -> dict[str, Any]:
        return {
            "label": self.label, "run": self.run, "baseline": self.baseline, "status": self.verdict.status,
            "verdict": self.verdict.text, "comparison": self.comparison.to_dict() if self.comparison else None,
            "tonight_success": self.tonight_rate, "tonight_successes": self.successes,
            "tonight_episodes": self.tonight.episodes if self.tonight else None,
            "departures": list(self.tonight.departures) if self.tonight else [],
        }


@dataclass(frozen=True)
class NightlyReport:
    night: str  # when the night started, e.g. "2025-06-01 02:00"
    store: str  # the nightly store folder
    thresholds: Thresholds
    fail_on_drift: bool
    checks: list[ConfigCheck]
    ivra_effect: list[Comparison]  # tonight's IVRA off vs on, one comparison per model

    def warnings(self) -> list[str]:
        """Drift warnings first (they explain everything below), then too few episodes, then missing baselines."""
        drift = [w for c in self.checks for w in c.warnings()]
        power = [w for c in self.checks if c.comparison is not None
                 for w in [self.thresholds.power_warning(c.label, c.comparison.pooled.table.n)] if w]
        missing = [f"{c.label}: {c.verdict.text}" for c in self.checks if c.verdict.status in (NO_BASELINE, NOT_COMPARABLE)]
        return drift + power + missing

    def notes(self) -> list[str]:
        return [n for c in self.checks for n in c.notes()]

    @property
    def drifted(self) -> bool:
        return any(c.warnings() for c in self.checks)

    @property
    def exit_code(self) -> int:
        """1 when a configuration regressed (or drifted, with fail_on_drift), else 0."""
        if any(c.verdict.status == REGRESSED for c in self.checks):
            return 1
        return 1 if self.fail_on_drift and self.drifted else 0

    def to_dict(self) -> dict[str, Any]:
        return {
            "night": self.night, "store": self.store, "alpha": self.thresholds.alpha,
            "min_effect_pts": self.thresholds.min_effect, "test": self.thresholds.describe(),
            "fail_on_drift": self.fail_on_drift, "exit_code": self.exit_code, "warnings": self.warnings(),
            "notes": self.notes(),
            "checks": [c.to_dict() for c in self.checks], "ivra_effect": [c.to_dict() for c in self.ivra_effect],
        }
