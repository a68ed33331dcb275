"""Continuous scheduling of episodes over env slots, with one batched policy call per step.

A slot whose episode ends takes the next episode key from the queue, so no slot waits for
the slowest episode. The policy is asked only for the slots that are active this step.
Everything stochastic is seeded from the episode key, so results do not depend on the
number of slots or on which episodes share a batch.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from libero_ivra.policies.base import Policy
from libero_ivra.run.pool import describe
from libero_ivra.sim.libero_env import Frames
from libero_ivra.spec import EpisodeKey
from libero_ivra.store import EpisodeRecord


@dataclass
class _Episode:
    key: EpisodeKey
    seed: int
    started: float
    frames: Frames | None = None
    instruction: str = ""
    first_frame_hash: str | None = None
    actions: list[np.ndarray] = field(default_factory=list)

    def record(self, success: bool, error: str | None = None) -> EpisodeRecord:
        actions = np.asarray(self.actions, dtype=np.float64).reshape(-1, 7)
        return EpisodeRecord(
            key=self.key, success=success, steps=len(actions), wall_s=time.monotonic() - self.started,
            error=error, seed=self.seed, actions=actions, first_frame_hash=self.first_frame_hash,
        )


def evaluate(
    pool,
    policy: Policy,
    keys: Iterable[EpisodeKey],
    *,
    max_steps: int,
    base_seed: int,
    on_episode: Callable[[EpisodeRecord], None],
) -> None:
    """Run every key to completion and hand each finished episode to ``on_episode``.

    An episode succeeds on the first ``done``; running out of ``max_steps`` policy steps is a
    failure; an exception in the env or the policy is recorded as an error with its message.
    """
    queue = deque(keys)
    free = list(range(pool.n_slots))
    active: dict[int, _Episode] = {}

    def finish(slot: int, success: bool, error: str | None = None) -> None:
        on_episode(active.pop(slot).record(success, error))
        free.append(slot)

    while queue or active:
        assignments = {}
        while free and queue:
            assignments[free.pop(0)] = queue.popleft()
        if assignments:
            started = time.monotonic()
            episodes = {s: _Episode(k, k.seed(base_seed), started) for s, k in assignments.items()}
            for slot, res in pool.start(assignments).items():
                ep = active[slot] = episodes[slot]
                ep.first_frame_hash = res.first_frame_hash
                if res.error is not None:
                    finish(slot, False, res.error)
                    continue
                ep.frames, ep.instruction = res.frames, res.instruction
                policy.reset(slot, ep.seed)
        if not active:
            continue

        slots = sorted(active)
        try:
            actions = np.asarray(
                policy.act(slots, [active[s].frames for s in slots], [active[s].instruction for s in slots]),
                dtype=np.float64,
            )
            if actions.shape != (len(slots), 7):
                raise ValueError(f"policy returned actions of shape {actions.shape}, expected {(len(slots), 7)}")
        except Exception as e:  # noqa: BLE001 - stored with every episode of the batch
            message = f"policy: {describe(e)}"
            for slot in slots:
                finish(slot, False, message)
            continue

        for slot, res in pool.step({s: a for s, a in zip(slots, actions)}).items():
            ep = active[slot]
            ep.actions.append(actions[slots.index(slot)])
            if res.error is not None:
                finish(slot, False, res.error)
            elif res.done:
                finish(slot, True)
            elif len(ep.actions) >= max_steps:
                finish(slot, False)
            else:
                ep.frames = res.frames
