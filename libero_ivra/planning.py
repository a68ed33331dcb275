"""Sample-size planning for paired A/B runs: how many episodes an exact McNemar test needs.

The plan takes the effect to detect (points), the rate of discordant pairs (given, or measured
on two stored runs) and the test's alpha and power, and says what the episode count means in
LIBERO terms: each task has 50 fixed initial states, so a suite holds at most tasks x 50 paired
episodes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from libero_ivra.presets import load_suite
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
    effect: float  # fraction
    discordance: float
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
                "effect_points": 100 * self.effect, "discordance": self.discordance,
                "discordance_source": self.discordance_source, "alpha": self.alpha, "power": self.power,
                "achieved_power": self.achieved_power, "test": "two-sided exact McNemar",
                "suites": [s.to_dict() for s in self.suites]}


def make_plan(effect_points: float, discordance: float, alpha: float, power: float, suites: list[str],
              discordance_source: str = "given") -> Plan:
    """The smallest paired sample whose two-sided exact McNemar test detects ``effect_points`` with ``power``."""
    effect = effect_points / 100
    episodes = mcnemar_sample_size(effect, discordance, alpha, power)
    per_suite = []
    for name in suites:
        s = load_suite(name)
        per_suite.append(SuitePlan(s.name, s.n_tasks, math.ceil(episodes / s.n_tasks), s.trials))
    return Plan(effect, discordance, discordance_source, alpha, power, episodes,
                mcnemar_power(episodes, discordance, effect, alpha), per_suite)
