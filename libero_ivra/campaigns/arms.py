"""The arms of a campaign (compare, sweep, nightly), checked and planned before its first episode.

``check_arms`` runs every check a policy build makes short of loading weights (``policies.check_policy``:
the device, the checkpoint, the model's config files, IVRA against the model's layer count) on every
arm, so a bad arm B stops the command before arm A spends an episode. ``plan_arms`` says what a
command would run (``--dry-run``): each arm's episodes still to do and an estimate of the time they take.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from libero_ivra.options import ExecutionOptions
from libero_ivra.policies import check_policy
from libero_ivra.run.runner import plan
from libero_ivra.spec import RunSpec
from libero_ivra.store import STORE_NAME, Store


def distinct(specs: Iterable[RunSpec]) -> list[RunSpec]:
    """Each spec once (a sweep's baseline is shared by its grid), in their order."""
    return list({s.spec_hash: s for s in specs}.values())


def check_arms(specs: Iterable[RunSpec], options: ExecutionOptions) -> None:
    """Refuse the command (UserError) when any arm would be refused at its policy's build."""
    for spec in distinct(specs):
        check_policy(spec, options)


@dataclass(frozen=True)
class ArmPlan:
    """One arm of a command: its spec, its episodes still to do, and the time they are estimated to take."""

    spec: RunSpec
    todo: int
    total: int
    resumes: str | None  # the stored run it continues
    episode_s: float | None  # the mean wall time of an episode of this configuration's latest stored run
    measured_on: str | None  # that run

    @property
    def estimate_s(self) -> float | None:
        """``todo`` episodes at the measured time each, one at a time (parallel workers take less)."""
        return None if self.episode_s is None else self.todo * self.episode_s


def plan_arms(specs: Iterable[RunSpec], out: Path, fresh: bool) -> list[ArmPlan]:
    """What a command would run into ``out``: reads the store, never writes it."""
    plans = []
    path = out / STORE_NAME
    for spec in distinct(specs):
        todo = plan(spec, out, fresh)
        rate, measured = _measured(path, spec) if path.exists() else (None, None)
        plans.append(ArmPlan(spec, len(todo.todo), todo.total, todo.run, rate, measured))
    return plans


def _measured(path: Path, spec: RunSpec) -> tuple[float | None, str | None]:
    """The mean episode wall time of the latest stored run of the same configuration (label and step limit)."""
    with Store.open(path) as store:
        for row in reversed(store.runs()):
            stored = row.stored_spec
            if stored.label != spec.label or stored.max_steps != spec.max_steps:
                continue
            walls = [e.wall_s for e in store.episodes(row.run) if e.error is None]
            if walls:
                return sum(walls) / len(walls), row.run
    return None, None
