"""Success per configuration across nights: the data the history page draws."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class HistoryPoint:
    night: int  # index into the list of nights
    run: str
    successes: int
    episodes: int
    ci: tuple[float, float]
    baseline: bool  # the configuration's accepted baseline

    @property
    def rate(self) -> float:
        return self.successes / self.episodes


@dataclass(frozen=True)
class Series:
    label: str
    spec_hash: str
    points: list[HistoryPoint]

    def to_dict(self) -> dict[str, Any]:
        return {"label": self.label, "spec_hash": self.spec_hash, "points": [
            {"night": p.night, "run": p.run, "successes": p.successes, "episodes": p.episodes, "rate": p.rate,
             "ci95": list(p.ci), "baseline": p.baseline} for p in self.points]}
