"""An example policy of one's own: lift the gripper, then close it (docs/policies.md).

Named from a preset as ``kind = "lift_policy:LiftPolicy"`` with this folder on PYTHONPATH.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from libero_ivra.policies.base import ChunkingPolicy


class LiftPolicy(ChunkingPolicy):
    """Plans a chunk of ``steps`` actions from the robot state it reads: up while the gripper is low, then close."""

    def __init__(self, preset, *, suite, checkpoint, ivra, device) -> None:
        super().__init__()
        self.cameras = preset.protocol.cameras          # render what the protocol says
        self.image_size = preset.protocol.image_size
        self.state_keys = preset.protocol.state           # e.g. ("robot0_eef_pos",)
        self.steps = int(preset.model.get("chunk", 4))    # [model] settings arrive as the preset wrote them
        self.rngs: dict[int, np.random.Generator] = {}

    def reset_slot(self, slot: int, seed: int) -> None:
        self.rngs[slot] = np.random.default_rng(seed)     # everything stochastic seeded from the episode key

    def predict_chunks(self, slots: Sequence[int], frames, instructions: Sequence[str]) -> np.ndarray:
        chunks = np.zeros((len(slots), self.steps, 7))
        for i, (slot, f) in enumerate(zip(slots, frames)):
            height = f["robot0_eef_pos"][2]
            jitter = self.rngs[slot].normal(0.0, 0.01, 3)
            chunks[i, :, :3] = jitter + ([0.0, 0.0, 0.5] if height < 1.1 else 0.0)
            chunks[i, :, 6] = -1.0 if height < 1.1 else 1.0  # gripper open, then closed
        return chunks
