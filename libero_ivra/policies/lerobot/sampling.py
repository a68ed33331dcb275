"""The Euler flow-matching sampler and time embedding of LeRobot's VLAs (SmolVLA, π0.5).

``sample_actions`` (``lerobot@v0.4.4:src/lerobot/policies/smolvla/modeling_smolvla.py:800-869``):
t runs from 1 (noise) to 0 in ``steps`` Euler steps, ``t_k = 1 + k dt`` with ``dt = -1/steps``
computed as Python floats (1.0, 0.9, ..., 0.1 for 10 steps, passed as float32), and
``x <- x + dt v(x, t)``. No clamping.

``sinusoidal_time_embedding`` (modeling_smolvla.py:80-99): periods from ``min_period`` to
``max_period`` on a float64 ``linspace``, ``[sin, cos]`` of ``2 pi t / period`` in float64, then
the caller casts it to its dtype.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

VelocityField = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def time_grid(steps: int) -> list[float]:
    """The t of each Euler step as LeRobot computes it (Python floats)."""
    if steps < 1:
        raise ValueError(f"sampling needs at least one step, got {steps}")
    dt = -1.0 / steps
    return [1.0 + k * dt for k in range(steps)]


def euler_sample(velocity: VelocityField, noise: torch.Tensor, steps: int) -> torch.Tensor:
    """Integrate ``velocity(x, t[B])`` from t = 1 (``noise``) to t = 0."""
    dt = -1.0 / steps
    x = noise
    for t in time_grid(steps):
        x = x + dt * velocity(x, torch.tensor(t, dtype=torch.float32, device=x.device).expand(x.shape[0]))
    return x


def sinusoidal_time_embedding(time: torch.Tensor, dim: int, min_period: float, max_period: float) -> torch.Tensor:
    """``[B]`` times -> ``[B, dim]`` float64 ``[sin, cos]`` embedding."""
    if dim % 2:
        raise ValueError(f"the time embedding needs an even dimension, got {dim}")
    if time.dim() != 1:
        raise ValueError(f"times must be [B], got shape {tuple(time.shape)}")
    fraction = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float64, device=time.device)
    period = min_period * (max_period / min_period) ** fraction
    scaling = 1.0 / period * 2 * math.pi
    angle = scaling[None, :] * time[:, None]
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=1)
