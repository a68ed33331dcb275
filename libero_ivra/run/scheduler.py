"""Continuous scheduling of episodes over env slots, with one batched policy call per step.

A slot whose episode ends takes the next episode key from the queue, so no slot waits for
the slowest episode. The keys come from a list, or from a ``KeyFeed`` that hands them out as
slots free up (a Ray actor's share of the driver's queue, ``libero_ivra.run.ray_backend``). The policy is asked only for the slots that are active this step.
Everything stochastic is seeded from the episode key, so results do not depend on the
number of slots or on which episodes share a batch.

Frames are rendered only where someone reads them: the policy (``observes_next``), the video
recorder (a filmed episode keeps every frame) and the first-frame hash (rendered at every
start). A step after which an episode ends for want of steps is never read by the policy.

An action that is not finite (NaN or infinite: a broken checkpoint), or not a number at all
(strings, objects, booleans, complex numbers), never reaches the simulator: its episode is stored as
an error naming the step and the first bad value, or the dtype. ``SystemExit`` raised inside ``act``
is such an error too, never a clean exit. A ``reset`` that raises before any episode has ended stops
the run with one line (every episode would meet it), later it is that episode's error; a policy call
past its deadline stops the run with one line (``run.policy_deadline``).

An episode whose simulator process died is put back at the head of the queue and run again
from its start (same seed, same initial state, so the retry reproduces what the lost attempt
would have done), up to ``MAX_RETRIES`` times; after that it is stored as an error naming
the cause. A slot that cannot be set up at all (its task's env does not build) stops the loop
with a ``SetupFailure``: that is no episode's result, and every episode would meet it.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from libero_ivra.policies.base import Policy
from libero_ivra.errors import UserError, describe
from libero_ivra.run.policy_deadline import PolicyTimeout, deadline, policy_deadline_s
from libero_ivra.run.pool import SetupFailure
from libero_ivra.sim.libero_env import Frames
from libero_ivra.spec import EpisodeKey
from libero_ivra.store import EpisodeRecord
from libero_ivra.video import Clip, VideoRecorder

MAX_RETRIES = 2


@runtime_checkable
class KeyFeed(Protocol):
    """Where a loop's episode keys come from when they are not all known at its start."""

    def take(self, n: int, wait: bool) -> list[EpisodeKey] | None:
        """Up to ``n`` keys (``n`` >= 1); with ``wait``, block until at least one comes.

        ``None``: no key will ever come again. Without ``wait`` an empty list means none for now.
        """


class _ListFeed:
    def __init__(self, keys: Iterable[EpisodeKey]) -> None:
        self._keys = deque(keys)

    def take(self, n: int, wait: bool) -> list[EpisodeKey] | None:
        if not self._keys:
            return None
        return [self._keys.popleft() for _ in range(min(n, len(self._keys)))]


@dataclass
class LoopStats:
    """Where the loop's wall time went: the batched policy call versus waiting for the simulator."""

    wall_s: float = 0.0
    policy_s: float = 0.0
    sim_s: float = 0.0  # pool.start (reset, initial state, settle phase) and pool.step
    policy_steps: int = 0  # env steps taken on policy actions, over all slots
    retries: int = 0  # episodes started again after their simulator process died


@dataclass
class _Episode:
    key: EpisodeKey
    seed: int
    started: float
    frames: Frames | None = None
    instruction: str = ""
    first_frame_hash: str | None = None
    clip: Clip | None = None
    filmed: bool = False
    actions: list[np.ndarray] = field(default_factory=list)

    def record(self, success: bool, error: str | None = None) -> EpisodeRecord:
        actions = np.asarray(self.actions, dtype=np.float64).reshape(-1, 7)
        video = self.clip.save(success, error) if self.clip is not None else None
        return EpisodeRecord(
            key=self.key, success=success, steps=len(actions), wall_s=time.monotonic() - self.started,
            error=error, seed=self.seed, actions=actions, first_frame_hash=self.first_frame_hash,
            video_path=video,
        )


#: numpy dtype kinds an action may have: floats, signed and unsigned integers.
NUMERIC_KINDS = "fiu"


def batch_text(keys: Iterable[EpisodeKey]) -> str:
    return ", ".join(f"{k.suite} task {k.task_id} trial {k.trial}" for k in keys)


def as_actions(returned: object, n: int) -> np.ndarray:
    """What ``act`` returned as ``[n, 7]`` float64; anything that is not numbers of that shape is a ValueError."""
    raw = np.asarray(returned)
    if raw.dtype.kind not in NUMERIC_KINDS:
        raise ValueError(f"policy returned actions of dtype {raw.dtype} ({raw.dtype.kind!r}), expected real numbers")
    actions = raw.astype(np.float64)
    if actions.shape != (n, 7):
        raise ValueError(f"policy returned actions of shape {actions.shape}, expected {(n, 7)}")
    return actions


def nonfinite_text(action: np.ndarray, step: int) -> str:
    """What a non-finite action is stored as: its step and its first bad value, e.g.
    ``non-finite action at step 0: dimension 0 is nan ([nan, 0, 0, 0, 0, 0, -1])``."""
    first = int(np.flatnonzero(~np.isfinite(action))[0])
    values = ", ".join(f"{v:g}" for v in action)
    return f"non-finite action at step {step}: dimension {first} is {action[first]:g} ([{values}])"


def evaluate(
    pool,
    policy: Policy,
    keys: Iterable[EpisodeKey] | KeyFeed,
    *,
    max_steps: int,
    base_seed: int,
    on_episode: Callable[[EpisodeRecord], None],
    recorder: VideoRecorder | None = None,
    on_step: Callable[[int, int], None] | None = None,
) -> LoopStats:
    """Run every key to completion and hand each finished episode to ``on_episode``.

    An episode succeeds on the first ``done``; running out of ``max_steps`` policy steps is a
    failure; an exception in the env or the policy is recorded as an error with its message. A
    set-up failure raises ``SetupFailure`` (the episodes in flight are not recorded).

    ``keys`` from a ``KeyFeed`` are asked for as slots free up, never more than the free slots;
    the loop ends when the feed says no key will come again and every episode has ended.
    ``on_step`` hears, after every policy step, the steps of the furthest episode in flight and the limit.
    """
    stats = LoopStats()
    seconds = policy_deadline_s()
    loop_started = time.monotonic()
    feed = keys if isinstance(keys, KeyFeed) else _ListFeed(keys)
    fed = True  # the feed may still give keys
    queue: deque[EpisodeKey] = deque()  # keys taken from the feed, and episodes to run again, first
    free = list(range(pool.n_slots))
    active: dict[int, _Episode] = {}
    attempts: dict[EpisodeKey, int] = {}
    ended = 0  # episodes handed to on_episode

    def finish(slot: int, success: bool, error: str | None = None) -> None:
        nonlocal ended
        on_episode(active.pop(slot).record(success, error))
        ended += 1
        free.append(slot)

    def lose(slot: int, cause: str) -> None:
        ep = active.pop(slot)
        free.append(slot)
        tries = attempts[ep.key] = attempts.get(ep.key, 0) + 1
        if tries > MAX_RETRIES:
            ep.clip = None
            on_episode(ep.record(False, f"{cause} (gave up after {tries} attempts)"))
        else:
            stats.retries += 1
            queue.appendleft(ep.key)

    while True:
        if fed and len(free) > len(queue):
            got = feed.take(len(free) - len(queue), wait=not (queue or active))
            if got is None:
                fed = False
            else:
                queue.extend(got)
        if not (queue or active):
            if fed:
                continue
            break
        assignments = {}
        while free and queue:
            assignments[free.pop(0)] = queue.popleft()
        if assignments:
            started = time.monotonic()
            episodes = {s: _Episode(k, k.seed(base_seed), started, filmed=recorder is not None and recorder.wants(k))
                        for s, k in assignments.items()}
            for slot, ep in list(episodes.items()):
                try:
                    with deadline(seconds, f"reset for {batch_text([ep.key])}"):
                        policy.reset(slot, ep.seed)
                except PolicyTimeout:
                    raise
                except (Exception, SystemExit) as e:  # noqa: BLE001 - one's own policy: one line
                    message = f"the policy's reset for {batch_text([ep.key])} raised {describe(e)}"
                    if not ended:  # before any episode: the run stops, nothing is stored
                        raise UserError(message) from None
                    del episodes[slot], assignments[slot]  # during a run: this episode's error
                    active[slot] = ep
                    finish(slot, False, f"policy: {message}")
            if not assignments:
                continue
            results = pool.start(assignments, {s for s, ep in episodes.items() if ep.filmed or policy.observes_next(s)})
            stats.sim_s += time.monotonic() - started
            for slot, res in results.items():
                if res.setup:
                    key = assignments[slot]
                    raise SetupFailure(f"cannot set up {key.suite} task {key.task_id}: {res.error}")
                ep = active[slot] = episodes[slot]
                ep.first_frame_hash = res.first_frame_hash
                if res.lost:
                    lose(slot, res.error)
                    continue
                if res.error is not None:
                    finish(slot, False, res.error)
                    continue
                ep.frames, ep.instruction = res.frames, res.instruction
                if ep.filmed:
                    ep.clip = recorder.open(ep.key, ep.instruction)
                    ep.clip.add(ep.frames)
        if not active:
            continue

        slots = sorted(active)
        t0 = time.monotonic()
        step = min(len(active[s].actions) for s in slots)
        try:
            with deadline(seconds, f"act at step {step} for the batch {batch_text(active[s].key for s in slots)}"):
                returned = policy.act(slots, [active[s].frames for s in slots], [active[s].instruction for s in slots])
            actions = as_actions(returned, len(slots))
        except PolicyTimeout:
            raise
        except (Exception, SystemExit) as e:  # noqa: BLE001 - stored with every episode of the batch
            message = f"policy: {describe(e)}"
            for slot in slots:
                finish(slot, False, message)
            continue
        finally:
            stats.policy_s += time.monotonic() - t0
        finite = np.isfinite(actions).all(axis=1)
        if not finite.all():  # never sent to the simulator: the episode is the policy's error
            for i in np.flatnonzero(~finite):
                finish(slots[i], False, f"policy: {nonfinite_text(actions[i], len(active[slots[i]].actions))}")
            slots, actions = [s for s, ok in zip(slots, finite) if ok], actions[finite]
            if not slots:
                continue

        observe = {s for s in slots if active[s].filmed
                   or (len(active[s].actions) + 1 < max_steps and policy.observes_next(s))}
        t0 = time.monotonic()
        results = pool.step({s: a for s, a in zip(slots, actions)}, observe)
        stats.sim_s += time.monotonic() - t0
        stats.policy_steps += len(slots)
        for slot, res in results.items():
            ep = active[slot]
            if res.lost:
                lose(slot, res.error)
                continue
            ep.actions.append(actions[slots.index(slot)])
            if res.frames is not None and ep.clip is not None:
                ep.clip.add(res.frames)
            if res.error is not None:
                finish(slot, False, res.error)
            elif res.done:
                finish(slot, True)
            elif len(ep.actions) >= max_steps:
                finish(slot, False)
            else:
                ep.frames = res.frames
        if on_step is not None and active:
            on_step(max(len(ep.actions) for ep in active.values()), max_steps)
    stats.wall_s = time.monotonic() - loop_started
    return stats
