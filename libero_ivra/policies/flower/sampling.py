"""Rectified-flow Euler sampling (FVC ``FLOWERVLA.sample_actions``).

Convention ``z_t = (1 - t) x + t eps``: t = 1 is noise, the model predicts ``v = eps - x``.
With n steps the sampler evaluates at ``t = n/n, (n-1)/n, ..., 1/n`` and updates
``z <- z - v / n``; the result is clamped to [-1, 1].
"""

from __future__ import annotations

from collections.abc import Callable

import torch

VelocityField = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def time_grid(steps: int) -> list[float]:
    """The t values of the Euler steps, from 1 down to ``1/steps`` (4 steps: 1, .75, .5, .25)."""
    if steps < 1:
        raise ValueError(f"sampling needs at least one step, got {steps}")
    return [i / steps for i in range(steps, 0, -1)]


def euler_sample(velocity: VelocityField, noise: torch.Tensor, steps: int, *, clamp: bool = True) -> torch.Tensor:
    """Integrate ``velocity(z, t[B])`` from t = 1 (``noise``) to t = 0; clamp to [-1, 1]."""
    z = noise
    dt = 1.0 / steps
    for t in time_grid(steps):
        z = z - dt * velocity(z, torch.full((z.shape[0],), t, device=z.device, dtype=torch.float32))
    return z.clamp(-1.0, 1.0) if clamp else z
