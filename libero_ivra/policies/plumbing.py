"""Built-in plumbing policies for tests and benchmarks: no model, no weights, no frames read."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from libero_ivra.policies.base import ACTION_DIM, Frames, Policy
from libero_ivra.presets import Protocol


class ZeroPolicy(Policy):
    """Always returns the protocol's wait action (zero motion, gripper as in the settle phase)."""

    def __init__(self, protocol: Protocol) -> None:
        self.cameras = protocol.cameras
        self.image_size = protocol.image_size
        self._action = np.asarray(protocol.wait_action, dtype=np.float64)

    def reset(self, slot: int, seed: int) -> None:
        pass

    def observes_next(self, slot: int) -> bool:
        return False

    def act(self, slots: Sequence[int], frames: Sequence[Frames], instructions: Sequence[str]) -> np.ndarray:
        return np.tile(self._action, (len(slots), 1))


class RandomPolicy(Policy):
    """Uniform actions in [-1, 1]; each slot's generator is seeded from its episode key."""

    def __init__(self, protocol: Protocol) -> None:
        self.cameras = protocol.cameras
        self.image_size = protocol.image_size
        self._rngs: dict[int, np.random.Generator] = {}

    def reset(self, slot: int, seed: int) -> None:
        self._rngs[slot] = np.random.default_rng(seed)

    def observes_next(self, slot: int) -> bool:
        return False

    def act(self, slots: Sequence[int], frames: Sequence[Frames], instructions: Sequence[str]) -> np.ndarray:
        return np.stack([self._rngs[s].uniform(-1.0, 1.0, ACTION_DIM) for s in slots])
