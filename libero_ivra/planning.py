"""Sample-size planning for paired A/B runs: how many episodes an exact McNemar test needs.

The plan takes the effect to detect and the rate of discordant pairs (given, or measured on two
stored runs), both in percentage points of the paired episodes, and the test's alpha and power,
and says what the episode count means in LIBERO terms: each task has 50 fixed initial states, so
a suite holds at most tasks x 50 paired episodes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from libero_ivra.errors import UserError
from libero_ivra.presets import load_suite
from libero_ivra.presets.plus import BASE_SUITES, DIMENSIONS, plus_tasks
from libero_ivra.stats import mcnemar_power, mcnemar_sample_size


@dataclass(frozen=True)
class SuitePlan:
    """The plan on one suite: tasks x trials per task, and whether the suite's initial states suffice."""

    suite: str
    tasks: int
    trials_per_task: int  # ceil(episodes / tasks)
    initial_states: int  # fixed initial states per task (50)

    @property
    def fits(self) -> bool:
        return self.trials_per_task <= self.initial_states

    @property
    def capacity(self) -> int:
        return self.tasks * self.initial_states

    def text(self) -> str:
        if self.fits:
            return f"{self.suite}: {self.tasks} tasks x {self.trials_per_task} trials"
        return (f"{self.suite}: {self.tasks} tasks x {self.trials_per_task} trials, more than the "
                f"{self.initial_states} fixed initial states per task (the suite holds {self.capacity} paired "
                "episodes): pool suites or plan for a larger effect")

    def to_dict(self) -> dict[str, Any]:
        return {"suite": self.suite, "tasks": self.tasks, "trials_per_task": self.trials_per_task,
                "initial_states_per_task": self.initial_states, "fits": self.fits}


@dataclass(frozen=True)
class Plan:
    effect: float  # fraction (the user gives points)
    discordance: float  # fraction (the user gives points)
    discordance_source: str
    alpha: float
    power: float
    episodes: int
    achieved_power: float
    suites: list[SuitePlan]

    @property
    def discordant_pairs(self) -> float:
        """The expected number of discordant pairs among ``episodes``."""
        return self.episodes * self.discordance

    def to_dict(self) -> dict[str, Any]:
        return {"episodes": self.episodes, "discordant_pairs": round(self.discordant_pairs, 1),
                "effect_points": 100 * self.effect, "discordance_points": 100 * self.discordance,
                "discordance_source": self.discordance_source, "alpha": self.alpha, "power": self.power,
                "achieved_power": self.achieved_power, "test": "two-sided exact McNemar",
                "suites": [s.to_dict() for s in self.suites]}


#: Below these, a given value reads as a fraction typed where points are asked for (0.08 for 8 points), and is
#: refused rather than guessed at: under 0.1 points of effect would need millions of episodes, under 1 point of
#: discordance fewer than 1 pair in 100 disagreeing.
MIN_GIVEN_EFFECT_POINTS = 0.1
MIN_GIVEN_DISCORDANCE_POINTS = 1.0


def check_given_points(effect_points: float, discordance_points: float | None) -> None:
    """Refuse a given effect or discordance that is plainly a fraction, not points (one line, with the fix)."""
    if 0 < abs(effect_points) < MIN_GIVEN_EFFECT_POINTS:
        raise UserError(f"--effect is in points, and {effect_points:g} reads as a fraction: give --effect "
                        f"{100 * effect_points:g} for that (an effect under {MIN_GIVEN_EFFECT_POINTS:g} points is "
                        "refused)")
    if discordance_points is not None and 0 < discordance_points < MIN_GIVEN_DISCORDANCE_POINTS:
        raise UserError(f"--discordance is in points (percent of paired episodes where A and B disagree), and "
                        f"{discordance_points:g} reads as a fraction: give --discordance {100 * discordance_points:g} "
                        f"for {100 * discordance_points:g}% (a discordance under "
                        f"{MIN_GIVEN_DISCORDANCE_POINTS:g} point "
                        "is refused)")


def plus_plans(episodes: int) -> list[SuitePlan]:
    """The plan per LIBERO-Plus dimension that builds here: its buildable tasks over the four base suites,
    each of which the official protocol runs once (one initial state)."""
    plans = []
    for dimension in DIMENSIONS:
        tasks = sum(t.buildable for b in BASE_SUITES for t in plus_tasks(f"{b}_plus_{dimension}"))
        if tasks:
            plans.append(SuitePlan(f"LIBERO-Plus {dimension}", tasks, math.ceil(episodes / tasks), 1))
    return plans


def make_plan(effect_points: float, discordance_points: float, alpha: float, power: float, suites: list[str],
              discordance_source: str = "given", plus: bool = False) -> Plan:
    """The smallest paired sample whose two-sided exact McNemar test detects ``effect_points`` with ``power``,
    at ``discordance_points`` percent of discordant pairs; in terms of ``suites``, or (``plus``) of the
    LIBERO-Plus dimensions."""
    if not (math.isfinite(discordance_points) and 0 < discordance_points <= 100):
        raise UserError(f"the discordance must lie in (0, 100] points, got {discordance_points:g}")
    if math.isfinite(effect_points) and abs(effect_points) > discordance_points:
        raise UserError(f"an effect of {abs(effect_points):g} points needs a discordance of at least "
                        f"{abs(effect_points):g} points (every discordant pair favouring one side), got "
                        f"{discordance_points:g}")
    effect, discordance = effect_points / 100, discordance_points / 100
    episodes = mcnemar_sample_size(effect, discordance, alpha, power)
    per_suite = plus_plans(episodes) if plus else []
    for name in [] if plus else suites:
        s = load_suite(name)
        per_suite.append(SuitePlan(s.name, s.n_tasks, math.ceil(episodes / s.n_tasks), s.trials))
    return Plan(effect, discordance, discordance_source, alpha, power, episodes,
                mcnemar_power(episodes, discordance, effect, alpha), per_suite)
