"""Flow noise that depends on the episode and the chunk's step alone.

LeRobot's eval draws each chunk's noise from the global torch generator (``sample_noise``,
``lerobot@v0.4.4:src/lerobot/policies/smolvla/modeling_smolvla.py:609-617``), so a chunk's noise
depends on everything drawn before it in the process (other episodes, batch layout). Here the
noise of the chunk predicted at env step ``step`` of an episode comes from a CPU
``torch.Generator`` seeded with ``chunk_seed(episode_seed, step)``: identical for any worker
count, batch composition, order or resume. Its distribution is LeRobot's (standard normal,
float32, ``[chunk, max_action_dim]``), not its stream.
"""

from __future__ import annotations

import hashlib

import torch


def chunk_seed(episode_seed: int, step: int) -> int:
    """A 63-bit seed from the episode's seed and the env step at which the chunk is predicted."""
    digest = hashlib.sha256(f"lerobot-flow-noise/{int(episode_seed)}/{int(step)}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & 0x7FFFFFFFFFFFFFFF


def chunk_noise(episode_seed: int, step: int, shape: tuple[int, ...]) -> torch.Tensor:
    """Standard normal float32 noise of ``shape`` for one chunk, on the CPU."""
    generator = torch.Generator(device="cpu").manual_seed(chunk_seed(episode_seed, step))
    return torch.randn(shape, generator=generator, dtype=torch.float32)
