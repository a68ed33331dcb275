"""An IVRA sweep: one baseline (IVRA off) and one run per grid point, paired on the same episode keys.

The grid is the product of its axes: the first IVRA layer, the number of consecutive layers
stacked from it (the paper's "number of layers" ablation), the position and lambda. An axis
left out keeps the preset's value. Every run goes through the normal ``execute``, so an
interrupted sweep resumes where it stopped, under any execution layout.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from libero_ivra.errors import UserError
from libero_ivra.spec import RunSpec, build_spec


#: The most grid points a sweep runs without ``--yes`` (each is a run over every episode key).
MAX_GRID_POINTS = 1000
#: The most episodes (baselines and grid points together) a sweep runs without asking, or ``--yes``.
MAX_EPISODES = 1000


@dataclass(frozen=True)
class SweepGrid:
    """The axes of a sweep; None keeps the preset's value."""

    first_layers: tuple[int, ...] | None = None
    layer_counts: tuple[int, ...] | None = None
    lambdas: tuple[float, ...] | None = None
    positions: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        for name, values in (("--ivra-layer", self.first_layers), ("--ivra-layer-count", self.layer_counts),
                             ("--ivra-lambda", self.lambdas), ("--ivra-position", self.positions)):
            if values is None:
                continue
            if not values:
                raise UserError(f"{name} needs at least one value")
            if len(set(values)) != len(values):
                raise UserError(f"{name} repeats a value: {','.join(str(v) for v in values)}")
        if any(c < 1 for c in self.layer_counts or ()):
            raise UserError(f"--ivra-layer-count values must be at least 1, got {min(self.layer_counts)}")
        if any(f < 0 for f in self.first_layers or ()):
            raise UserError(f"--ivra-layer values must be 0 or more, got {min(self.first_layers)}")

    @property
    def size(self) -> int:
        """How many grid points (runs besides the baseline) the grid has: known before any spec is built."""
        return math.prod(len(v) if v else 1 for v in (self.first_layers, self.layer_counts, self.positions, self.lambdas))

    @property
    def size_text(self) -> str:
        """E.g. ``192192 grid points (32 first layers x 6 positions x 1001 lambdas)``."""
        axes = [f"{len(v)} {name}" for v, name in ((self.first_layers, "first layers"),
                                                   (self.layer_counts, "layer counts"),
                                                   (self.positions, "positions"), (self.lambdas, "lambdas")) if v]
        return f"{self.size} grid point{'s' if self.size != 1 else ''}" + (f" ({' x '.join(axes)})" if axes else "")

    def check_size(self, yes: bool) -> None:
        """Refuse a grid over ``MAX_GRID_POINTS`` unless the user said ``--yes``."""
        if self.size > MAX_GRID_POINTS and not yes:
            raise UserError(f"the sweep has {self.size_text}, over the cap of {MAX_GRID_POINTS}; narrow an axis, "
                            "or pass --yes to run it")

    def points(self, preset_layers: tuple[int, ...]) -> list[dict]:
        """The grid points as ``build_spec`` IVRA keywords (layers as consecutive stacks)."""
        firsts = self.first_layers or (min(preset_layers),)
        counts = self.layer_counts or ((len(preset_layers),) if self.first_layers is None else (1,))
        stacks = [tuple(range(f, f + c)) for f in firsts for c in counts]
        return [dict(ivra_layers=layers, ivra_position=position, ivra_lambda=lam)
                for layers, position, lam in itertools.product(stacks, self.positions or (None,),
                                                                self.lambdas or (None,))]


@dataclass(frozen=True)
class SuiteSweepPlan:
    """The runs of one suite: the baseline and one spec per grid point, on the same episode keys."""

    baseline: RunSpec
    cells: tuple[RunSpec, ...]

    @property
    def episodes(self) -> int:
        return len(self.baseline.episode_keys()) * (1 + len(self.cells))


def sweep_specs(suites: list[str], model: str, grid: SweepGrid, *, tasks: tuple[int, ...] | None,
                trials: int | None, max_steps: int | None, checkpoint: str | None,
                ivra_source: str | None = None, ivra_clip: bool | None = None, server: str | None = None,
                n_action_steps: int | None = None,
                on_suite: Callable[[RunSpec, int], None] | None = None) -> list[SuiteSweepPlan]:
    """One plan per suite; ``ivra_source`` and ``ivra_clip`` apply to every grid point, ``server`` (a policy
    server answering the policy steps, IVRA settings sent per request) to every run.

    ``on_suite`` hears each suite's baseline and the grid size before the grid's specs are built
    (which takes a while for a large grid), so the size is told at once.
    """
    plans = []
    for suite in suites:
        common = dict(suite=suite, model=model, tasks=tasks, trials=trials, max_steps=max_steps, checkpoint=checkpoint,
                      server=server, n_action_steps=n_action_steps)
        baseline = build_spec(**common, ivra=False)
        if on_suite:
            on_suite(baseline, grid.size)
        cells = tuple(build_spec(**common, ivra=True, ivra_source=ivra_source, ivra_clip=ivra_clip, **point)
                      for point in grid.points(baseline.preset.ivra.layers))
        plans.append(SuiteSweepPlan(baseline, cells))
    if not plans:
        raise UserError("name at least one suite to sweep")
    return plans


def check_episodes(plans: list[SuiteSweepPlan], yes: bool, ask: Callable[[str], bool] | None) -> None:
    """Go on with a sweep over ``MAX_EPISODES`` episodes only with ``yes``, or when ``ask`` (a terminal's
    question; None when there is no one to ask) says so; else a UserError naming ``--yes``."""
    total = sum(plan.episodes for plan in plans)
    if total <= MAX_EPISODES or yes:
        return
    question = f"the sweep runs {total} episodes, over {MAX_EPISODES}"
    if ask is None:
        raise UserError(f"{question}; narrow it (--tasks, --trials, an axis), or pass --yes to run it")
    if not ask(f"{question}: run them?"):
        raise UserError(f"{question}; not run (--yes runs it without asking)")


def run_sweep(plans: list[SuiteSweepPlan], out: Path,
              execute: Callable[[RunSpec, Path], str]) -> list[tuple[str, list[str]]]:
    """Run (or resume) each suite's baseline once, then every grid point; returns the run names.

    The grid point with the deepest IVRA layer runs first: building its policy is what refuses a
    layer past the model's depth (only the model knows it), and every other value of the grid was
    checked when the specs were built, so a bad grid stops before the baseline or any other run
    spends an episode. The order changes no result: every run is paired on the same episode keys.
    """
    deepest = max((cell for plan in plans for cell in plan.cells), key=lambda cell: max(cell.ivra.layers))
    names = {id(deepest): execute(deepest, out)}

    def run(spec: RunSpec) -> str:
        return names[id(spec)] if id(spec) in names else execute(spec, out)

    return [(run(plan.baseline), [run(cell) for cell in plan.cells]) for plan in plans]
