"""Crosscheck: episodes driven by one policy while a second answers the same observations.

At every replanning step of the driving policy, the second (local, or a policy server) gets the
same frames, instruction, episode seed and env step, and its chunk is set beside the driver's;
the driver's actions alone reach the simulator, so both answer the observations of one
trajectory. Per task and action dimension it reports the max and mean absolute difference over
the compared actions (the overlap of both chunks), how often the gripper signs agree, and the
first env step where the two part (some difference above ``tolerance``). Nothing is stored: a
crosscheck checks a model before a long comparison is trusted, it measures no success rate.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from libero_ivra.errors import UserError
from libero_ivra.frames import Frames
from libero_ivra.options import ExecutionOptions
from libero_ivra.policies import build_policy
from libero_ivra.policies.base import ChunkingPolicy, Policy, answer_chunks
from libero_ivra.report.crosscheck import Crosscheck, TaskCheck
from libero_ivra.run.pool import SetupFailure
from libero_ivra.run.scheduler import evaluate
from libero_ivra.run.warm import warm_pool
from libero_ivra.run.workers import layout
from libero_ivra.spec import RunSpec
from libero_ivra.store import EpisodeRecord

GRIPPER = 6
#: Default tolerance for "the two part": above float32 rounding of actions in [-1, 1], far below a real change.
TOLERANCE = 1e-5


@dataclass
class _Episode:
    """One episode's compared chunks: env step, then the driver's and the other's actions."""

    steps: list[int] = field(default_factory=list)
    diffs: list[np.ndarray] = field(default_factory=list)  # [T, 7] absolute differences
    grip_agree: list[np.ndarray] = field(default_factory=list)  # [T] bool


class Shadowed(ChunkingPolicy):
    """``driver``'s chunks drive the episodes; ``other`` answers the same inputs at every replanning step."""

    def __init__(self, driver: Policy, other: Policy) -> None:
        super().__init__()
        self.driver, self.other = driver, other
        self.cameras, self.image_size = driver.cameras, driver.image_size
        self.state_keys = tuple(driver.state_keys)
        self._steps: dict[int, int] = {}
        self._seeds: dict[int, int] = {}
        self.episodes: dict[int, _Episode] = {}  # by episode seed

    def reset_slot(self, slot: int, seed: int) -> None:
        self.driver.reset(slot, seed)
        self.other.reset(slot, seed)
        self._steps[slot], self._seeds[slot] = 0, seed
        self.episodes[seed] = _Episode()

    def act(self, slots: Sequence[int], frames: Sequence[Frames], instructions: Sequence[str]) -> np.ndarray:
        actions = super().act(slots, frames, instructions)
        for s in slots:
            self._steps[s] += 1
        return actions

    def predict_chunks(self, slots: Sequence[int], frames: Sequence[Frames], instructions: Sequence[str]) -> np.ndarray:
        steps = [self._steps[s] for s in slots]
        mine = answer_chunks(self.driver, slots, steps, frames, instructions)
        theirs = answer_chunks(self.other, slots, steps, frames, instructions)
        n = min(mine.shape[1], theirs.shape[1])
        for i, s in enumerate(slots):
            ep = self.episodes[self._seeds[s]]
            ep.steps.append(steps[i])
            ep.diffs.append(np.abs(mine[i, :n] - theirs[i, :n]))
            ep.grip_agree.append(np.sign(mine[i, :n, GRIPPER]) == np.sign(theirs[i, :n, GRIPPER]))
        return mine

    def close(self) -> None:
        self.driver.close()
        self.other.close()


def _task(task_id: int, episodes: list[tuple[EpisodeRecord, _Episode]], tolerance: float) -> TaskCheck:
    diffs = [d for _, ep in episodes for d in ep.diffs]
    stacked = np.concatenate(diffs) if diffs else np.zeros((0, 7))
    grips = np.concatenate([g for _, ep in episodes for g in ep.grip_agree]) if diffs else np.zeros(0, bool)
    parting = [step for _, ep in episodes for step, d in zip(ep.steps, ep.diffs) if (d > tolerance).any()]
    return TaskCheck(
        task_id=task_id, episodes=len(episodes), chunks=len(diffs), actions=len(stacked),
        max_abs=tuple(float(x) for x in (stacked.max(axis=0) if len(stacked) else np.zeros(7))),
        mean_abs=tuple(float(x) for x in (stacked.mean(axis=0) if len(stacked) else np.zeros(7))),
        gripper_agreement=float(grips.mean()) if len(grips) else 1.0,
        first_parting=min(parting) if parting else None,
        errors=tuple(rec.error for rec, _ in episodes if rec.error))


def crosscheck(spec: RunSpec, other: RunSpec, options: ExecutionOptions | None = None, *,
               tolerance: float = TOLERANCE, on_episode: Callable[[EpisodeRecord], None] | None = None) -> Crosscheck:
    """Run ``spec``'s episodes with its policy, ``other``'s policy answering alongside (``other.server``: a server)."""
    options = options or ExecutionOptions()
    mine, theirs = spec.preset.protocol, other.preset.protocol
    if theirs.image_size != mine.image_size or not set(theirs.cameras) <= set(mine.cameras) \
            or not set(theirs.state) <= set(mine.state):
        raise UserError(f"{other.preset.name} reads {list(theirs.cameras)} at {theirs.image_size} px with state "
                        f"{list(theirs.state)}, which {spec.preset.name}'s protocol does not render")
    keys = spec.episode_keys()
    processes, slots = layout(options.n_workers, options.batch_size, len(keys))
    done: dict[int, list[tuple[EpisodeRecord, _Episode]]] = defaultdict(list)
    try:
        with warm_pool(spec.preset.protocol, slots, processes, render_every_step=options.render_every_step,
                       hard_reset=options.hard_reset) as pool:
            policy = Shadowed(build_policy(spec, options), build_policy(other, options))
            try:
                def finished(rec: EpisodeRecord) -> None:
                    done[rec.key.task_id].append((rec, policy.episodes.pop(rec.seed)))
                    if on_episode:
                        on_episode(rec)

                evaluate(pool, policy, keys, max_steps=spec.max_steps, base_seed=spec.seed, on_episode=finished)
            finally:
                policy.close()
    except SetupFailure as e:
        raise UserError(str(e)) from None
    named = other.server or f"{other.label} ({other.checkpoint or 'the preset checkpoint'})"
    return Crosscheck(driver=f"{spec.label} ({spec.checkpoint or 'the preset checkpoint'})", other=named,
                      suite=spec.suite.name, tolerance=tolerance,
                      tasks=tuple(_task(t, done[t], tolerance) for t in spec.tasks))

