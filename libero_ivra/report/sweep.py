"""Sweep results: every grid point paired with the suite's baseline, with Holm-adjusted p-values.

Each cell is a paired comparison of one IVRA setting (B) against the baseline with IVRA off
(A) on their shared episode keys. The cells of a suite form one family of tests: their exact
McNemar p-values are Holm-adjusted across the family, and the best cell (largest delta) is
only marked when its paired 95% interval excludes 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from libero_ivra.errors import UserError
from libero_ivra.report.compare import ALPHA, PairComparison, RunInfo, compare_runs, detectable_difference
from libero_ivra.stats import holm_adjust
from libero_ivra.store import Store

MULTIPLE_COMPARISONS = (
    "Each cell is its own test; across many cells some will look significant by chance, and the largest "
    "delta overstates its setting's true effect. The Holm-adjusted p-values control the chance of any false "
    "positive across the suite's cells; confirm a chosen setting with a new paired run before relying on it."
)


def stack_text(layers: tuple[int, ...]) -> str:
    """``20`` or ``20-22`` for a stack of consecutive layers."""
    return str(layers[0]) if len(layers) == 1 else f"{layers[0]}-{layers[-1]}"


@dataclass(frozen=True)
class SweepCell:
    """One grid point of one suite against the suite's baseline."""

    pair: PairComparison
    p_holm: float

    @property
    def layers(self) -> str:
        return stack_text(self.pair.b.ivra.layers)

    @property
    def setting(self) -> str:
        """Position and lambda, e.g. ``P0, lambda 0.3``."""
        return f"{self.pair.b.ivra.position}, lambda {self.pair.b.ivra.lam:g}"

    def to_dict(self) -> dict[str, Any]:
        return {"run": self.pair.b.run, "ivra": self.pair.b.ivra.to_dict(), "layers": self.layers,
                "setting": self.setting, **self.pair.pooled.to_dict(), "p_holm": self.p_holm,
                "episodes_only_in_baseline": self.pair.only_a, "episodes_only_in_cell": self.pair.only_b}


@dataclass(frozen=True)
class SuiteSweep:
    """The heatmap of one suite: rows are layer stacks, columns position and lambda."""

    baseline: RunInfo
    cells: list[SweepCell]
    detectable: float | None  # smallest paired difference the cells' sample detects (two-sided, 80 % power)

    @property
    def suite_name(self) -> str:
        return self.baseline.suite_name

    @property
    def rows(self) -> list[str]:
        return list(dict.fromkeys(c.layers for c in self.cells))

    @property
    def columns(self) -> list[str]:
        return list(dict.fromkeys(c.setting for c in self.cells))

    def cell(self, row: str, column: str) -> SweepCell | None:
        return next((c for c in self.cells if c.layers == row and c.setting == column), None)

    @property
    def best(self) -> SweepCell | None:
        """The cell with the largest delta, when its paired 95% interval lies above 0."""
        top = max(self.cells, key=lambda c: c.pair.pooled.table.delta)
        return top if top.pair.pooled.delta_ci[0] > 0 else None

    def warnings(self) -> list[str]:
        return list(dict.fromkeys(w for c in self.cells for w in c.pair.warnings("baseline", c.setting)))

    def to_dict(self) -> dict[str, Any]:
        best = self.best
        return {"suite_name": self.suite_name, "baseline": self.baseline.run, "rows": self.rows,
                "columns": self.columns, "detectable_difference": self.detectable,
                "best": best.pair.b.run if best else None, "cells": [c.to_dict() for c in self.cells]}


@dataclass(frozen=True)
class Sweep:
    """A sweep over IVRA settings, one heatmap per suite."""

    suites: list[SuiteSweep]
    alpha: float

    @property
    def model(self) -> str:
        return self.suites[0].baseline.model

    def warnings(self) -> list[str]:
        return [w for s in self.suites for w in s.warnings()]

    def to_dict(self) -> dict[str, Any]:
        runs = {c.pair.b.run: c.pair.b.to_dict() for s in self.suites for c in s.cells}
        runs.update({s.baseline.run: s.baseline.to_dict() for s in self.suites})
        return {"model": self.model, "alpha": self.alpha, "multiple_comparisons": MULTIPLE_COMPARISONS,
                "suites": [s.to_dict() for s in self.suites], "runs": runs}


def sweep(store: Store, suites: list[tuple[str, list[str]]], alpha: float = ALPHA) -> Sweep:
    """Pair every cell run with its suite's baseline run (``(baseline, [cells])`` per suite)."""
    if not 0.0 < alpha < 1.0:  # also refuses nan
        raise UserError(f"the significance level alpha must lie strictly between 0 and 1, got {alpha}")
    if not suites or not all(cells for _, cells in suites):
        raise UserError("a sweep needs a baseline and at least one grid point per suite")
    out = []
    for baseline, cells in suites:
        pairs = [compare_runs(store, baseline, cell) for cell in cells]
        if pairs[0].a.ivra_enabled or not all(p.b.ivra_enabled for p in pairs):
            raise UserError(f"a sweep pairs IVRA settings with a baseline without IVRA ({baseline})")
        adjusted = holm_adjust([p.pooled.p_value for p in pairs])
        episodes = min(p.pooled.table.n for p in pairs)
        discordance = sum(p.pooled.table.a_only + p.pooled.table.b_only for p in pairs) / sum(
            p.pooled.table.n for p in pairs)
        out.append(SuiteSweep(pairs[0].a, [SweepCell(p, q) for p, q in zip(pairs, adjusted)],
                              detectable_difference(episodes, discordance, alpha)))
    return Sweep(out, alpha)
