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

from libero_ivra.errors import UserError
from libero_ivra.frames import Frames
from libero_ivra.policies.base import ChunkingPolicy
from libero_ivra.policies.lerobot.noise import chunk_noise


class LeRobotChunkingPolicy(ChunkingPolicy):
    """A chunking policy whose chunk noise depends on the episode seed and the env step alone."""

    #: ``(chunk_size, max_action_dim)`` of one chunk's noise; set by the subclass.
    noise_shape: tuple[int, int]
    #: ``strict``: one forward per slot (a slot's actions never depend on the batch); ``fast``: one batch.
    numerics: str = "strict"

    def __init__(self) -> None:
        super().__init__()
        self._seeds: dict[int, int] = {}
        self._steps: dict[int, int] = {}

    def serve(self, protocol, *, numerics: str, n_action_steps: int, chunk_size: int, noise_shape: tuple[int, int]) -> None:
        """Take the protocol's cameras, render size and state, the numerics mode, the actions executed per
        chunk (``1..chunk_size``, else one line) and one chunk's noise shape."""
        if not 1 <= n_action_steps <= chunk_size:
            raise UserError(f"n_action_steps must lie in 1..{chunk_size}, got {n_action_steps}")
        self.cameras = tuple(protocol.cameras)
        self.image_size = protocol.image_size
        self.state_keys = tuple(protocol.state)
        self.numerics = numerics
        self.n_action_steps = n_action_steps
        self.noise_shape = noise_shape

    def close(self) -> None:
        self._seeds.clear()

    def reset_slot(self, slot: int, seed: int) -> None:
        self._seeds[slot] = int(seed)
        self._steps[slot] = 0

    def seek(self, slot: int, step: int) -> None:
        self._steps[slot] = int(step)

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

    @torch.inference_mode()
    def predict_chunks(self, slots: Sequence[int], frames: Sequence[Frames], instructions: Sequence[str]) -> np.ndarray:
        """``[len(slots), n_action_steps, 7]`` env actions with ``self.noise(slots)``: ``sample`` per slot
        (``strict``) or once for the batch (``fast``)."""
        noise = self.noise(slots)
        if self.numerics == "strict":
            return np.concatenate([self.sample(frames[b:b + 1], instructions[b:b + 1], noise[b:b + 1])
                                   for b in range(len(slots))])
        return self.sample(frames, instructions, noise)

    @abc.abstractmethod
    def sample(self, frames: Sequence[Frames], instructions: Sequence[str], noise: torch.Tensor) -> np.ndarray:
        """One model call: ``[B, n_action_steps, 7]`` float64 env actions for ``noise [B, ...]``."""


def check_model_settings(preset, known: Sequence[str], kind: str) -> dict:
    """The preset's ``[model]`` table when every key is one the kind reads (else one line), before loading."""
    unknown = sorted(set(preset.model) - set(known))
    if unknown:
        raise UserError(f"model preset {preset.name!r}: unknown {kind} settings {', '.join(unknown)}")
    return dict(preset.model)
