"""The policy contract the episode loop talks to.

The loop knows nothing about models. The policy preset's protocol decides which cameras are
rendered, at what size and orientation, and which robot state goes with them; a policy is built
from that protocol (its ``cameras``, ``image_size`` and ``state_keys`` echo it) and receives
exactly those as one mapping per slot: ``{camera_name: HxWx3 uint8, state_name: float64
vector}`` (``libero_ivra.frames``), the state read from the observation the images come from.
Each env slot is reset at the start of an episode with a seed derived from the episode key;
``act`` receives the observations of all slots that need an action this step and returns one
7-D action per slot.

Rendering is most of a simulator step, so frames are rendered only when read: after ``reset``
and after each ``act`` the loop asks ``observes_next(slot)`` whether the next ``act`` will read
that slot's frames; where the answer is no, that slot's frames are passed as ``None``.
"""

from __future__ import annotations

import abc
from collections import deque
from collections.abc import Sequence

import numpy as np

from libero_ivra.frames import Frames

ACTION_DIM = 7


class Policy(abc.ABC):
    """One policy configuration, serving a batch of env slots."""

    #: robosuite camera names the policy consumes, from its protocol, e.g. ("agentview",).
    cameras: tuple[str, ...] = ("agentview",)
    #: square render size in pixels, from its protocol.
    image_size: int = 256
    #: robot-state observations the policy reads with the frames, from its protocol, e.g. ("robot0_eef_pos",).
    state_keys: tuple[str, ...] = ()

    @abc.abstractmethod
    def reset(self, slot: int, seed: int) -> None:
        """Start a new episode in ``slot``; everything stochastic is seeded from ``seed``."""

    @abc.abstractmethod
    def act(self, slots: Sequence[int], frames: Sequence[Frames], instructions: Sequence[str]) -> np.ndarray:
        """Return a float64 array ``[len(slots), 7]``: the next env action for each slot."""

    def observes_next(self, slot: int) -> bool:
        """Whether the next ``act`` reads ``slot``'s frames (if not, they are ``None``). Default: always."""
        return True

    def close(self) -> None:
        """Release resources (GPU memory, threads)."""


class ChunkingPolicy(Policy):
    """A policy that predicts action chunks and executes them open-loop, one per step.

    Per-slot queues: the model is queried only for slots whose queue is empty, in one batch, so
    a slot's frames are read only when its queue is empty (a replanning step).
    """

    def __init__(self) -> None:
        self._queues: dict[int, deque[np.ndarray]] = {}

    @abc.abstractmethod
    def predict_chunks(self, slots: Sequence[int], frames: Sequence[Frames], instructions: Sequence[str]) -> np.ndarray:
        """Return ``[len(slots), T, 7]`` action chunks for the given slots."""

    def reset(self, slot: int, seed: int) -> None:
        self._queues[slot] = deque()
        self.reset_slot(slot, seed)

    def observes_next(self, slot: int) -> bool:
        return not self._queues.get(slot)

    def reset_slot(self, slot: int, seed: int) -> None:
        """Per-slot state besides the queue (e.g. the noise generator)."""

    def seek(self, slot: int, step: int) -> None:
        """Put ``slot``'s episode at env step ``step`` before ``predict_chunks`` is called directly (a
        policy server answering a client's chunk request, ``libero_ivra.serving.server``). A policy whose
        chunks depend on the step sets it here; one whose state advances per chunk needs nothing, as a
        served slot's requests come in order."""

    def act(self, slots: Sequence[int], frames: Sequence[Frames], instructions: Sequence[str]) -> np.ndarray:
        need = [i for i, s in enumerate(slots) if not self._queues.get(s)]
        if need:
            chunks = self.predict_chunks([slots[i] for i in need], [frames[i] for i in need], [instructions[i] for i in need])
            for i, chunk in zip(need, chunks):
                self._queues.setdefault(slots[i], deque()).extend(np.asarray(chunk, dtype=np.float64))
        return np.stack([self._queues[s].popleft() for s in slots])


def answer_chunks(policy: Policy, slots: Sequence[int], steps: Sequence[int], frames: Sequence[Frames],
                  instructions: Sequence[str]) -> np.ndarray:
    """``[len(slots), T, 7]`` float64 chunks straight from ``policy``, its queues bypassed (a policy server,
    a crosscheck): a chunking policy's ``predict_chunks`` with each slot put at its env step, chunks of one
    action from a policy that acts step by step."""
    if isinstance(policy, ChunkingPolicy):
        for slot, step in zip(slots, steps):
            policy.seek(slot, step)
        chunks = policy.predict_chunks(slots, frames, instructions)
    else:
        chunks = np.asarray(policy.act(slots, frames, instructions))[:, None, :]
    return np.ascontiguousarray(chunks, dtype=np.float64)
