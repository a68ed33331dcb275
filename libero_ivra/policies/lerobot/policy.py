"""What every LeRobot VLA policy shares on top of ``ChunkingPolicy``: per-slot episode seeds and
step counts, so that each chunk's flow noise comes from ``noise.chunk_noise(seed, step)``.

``lerobot-eval``'s rollout (``lerobot@v0.4.4:src/lerobot/scripts/lerobot_eval.py:164-189``) asks
the policy every step; ``select_action`` predicts a chunk only when its queue of
``n_action_steps`` actions is empty and pops one action per step (modeling_smolvla.py:341-348),
so frames are read only on replanning steps (``observes_next``). The queue is per slot here.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence

import numpy as np
import torch

from libero_ivra.frames import Frames
from libero_ivra.policies.base import ChunkingPolicy
from libero_ivra.policies.lerobot.noise import chunk_noise


class LeRobotChunkingPolicy(ChunkingPolicy):
    """A chunking policy whose chunk noise depends on the episode seed and the env step alone."""

    #: ``(chunk_size, max_action_dim)`` of one chunk's noise; set by the subclass.
    noise_shape: tuple[int, int]

    def __init__(self) -> None:
        super().__init__()
        self._seeds: dict[int, int] = {}
        self._steps: dict[int, int] = {}

    def reset_slot(self, slot: int, seed: int) -> None:
        self._seeds[slot] = int(seed)
        self._steps[slot] = 0

    def noise(self, slots: Sequence[int]) -> torch.Tensor:
        """``[len(slots), *noise_shape]``: each slot's noise for a chunk predicted at its current step."""
        missing = [s for s in slots if s not in self._seeds]
        if missing:
            raise RuntimeError(f"slots {missing} were never reset")
        return torch.stack([chunk_noise(self._seeds[s], self._steps[s], self.noise_shape) for s in slots])

    def act(self, slots: Sequence[int], frames: Sequence[Frames], instructions: Sequence[str]) -> np.ndarray:
        actions = super().act(slots, frames, instructions)
        for s in slots:
            self._steps[s] += 1
        return actions

    @abc.abstractmethod
    def predict_chunks(self, slots: Sequence[int], frames: Sequence[Frames], instructions: Sequence[str]) -> np.ndarray:
        """``[len(slots), n_action_steps, 7]`` env actions; the noise is ``self.noise(slots)``."""
