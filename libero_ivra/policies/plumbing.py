"""Built-in plumbing policies for tests and benchmarks: no model, no weights, no frames read.

``LIBERO_IVRA_PLUMBING_SLOWDOWN=F`` (a number from 1 to 100, read when the policy is built) makes
a plumbing policy stand for a slower machine: each ``act`` waits ``F - 1`` times the wall time
since the previous one returned, so the episode loop runs ``F`` times slower. The actions are
the same; tests and benchmarks set it on one Ray node to model a slower GPU or host.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence

import numpy as np

from libero_ivra.errors import UserError

from libero_ivra.policies.base import ACTION_DIM, Frames, Policy
from libero_ivra.presets import Protocol


SLOWDOWN_ENV = "LIBERO_IVRA_PLUMBING_SLOWDOWN"


def _slowdown() -> float:
    text = os.environ.get(SLOWDOWN_ENV, "").strip()
    try:
        factor = float(text) if text else 1.0
    except ValueError:
        factor = float("nan")
    if not 1.0 <= factor <= 100.0:
        raise UserError(f"{SLOWDOWN_ENV} must be a number from 1 to 100, got {text!r}")
    return factor


class _Pace:
    """Stretches the loop around ``act`` by the slowdown factor (no wait at factor 1)."""

    def __init__(self) -> None:
        self._extra = _slowdown() - 1.0
        self._last: float | None = None

    def wait(self) -> None:
        if self._extra and self._last is not None:
            time.sleep(self._extra * (time.monotonic() - self._last))

    def returned(self) -> None:
        self._last = time.monotonic()


class ZeroPolicy(Policy):
    """Always returns the protocol's wait action (zero motion, gripper as in the settle phase)."""

    def __init__(self, protocol: Protocol) -> None:
        self.cameras = protocol.cameras
        self.image_size = protocol.image_size
        self._action = np.asarray(protocol.wait_action, dtype=np.float64)
        self._pace = _Pace()

    def reset(self, slot: int, seed: int) -> None:
        pass

    def observes_next(self, slot: int) -> bool:
        return False

    def act(self, slots: Sequence[int], frames: Sequence[Frames], instructions: Sequence[str]) -> np.ndarray:
        self._pace.wait()
        actions = np.tile(self._action, (len(slots), 1))
        self._pace.returned()
        return actions


class RandomPolicy(Policy):
    """Uniform actions in [-1, 1]; each slot's generator is seeded from its episode key."""

    def __init__(self, protocol: Protocol) -> None:
        self.cameras = protocol.cameras
        self.image_size = protocol.image_size
        self._rngs: dict[int, np.random.Generator] = {}
        self._pace = _Pace()

    def reset(self, slot: int, seed: int) -> None:
        self._rngs[slot] = np.random.default_rng(seed)

    def observes_next(self, slot: int) -> bool:
        return False

    def act(self, slots: Sequence[int], frames: Sequence[Frames], instructions: Sequence[str]) -> np.ndarray:
        self._pace.wait()
        actions = np.stack([self._rngs[s].uniform(-1.0, 1.0, ACTION_DIM) for s in slots])
        self._pace.returned()
        return actions
