"""Rectified-flow Euler sampler on toy velocity fields."""

from __future__ import annotations

import pytest
import torch

from libero_ivra.policies.flower.sampling import euler_sample, time_grid


def test_time_grid_is_exact():
    assert time_grid(4) == [1.0, 0.75, 0.5, 0.25]
    assert time_grid(1) == [1.0]
    with pytest.raises(ValueError):
        time_grid(0)


def test_four_euler_steps_with_the_exact_t_values():
    seen = []
    noise = torch.tensor([[[0.5, -2.0]]])

    def velocity(z, t):
        seen.append((z.clone(), t.clone()))
        return z * t[:, None, None]  # v = t z  =>  z <- z (1 - t / 4)

    out = euler_sample(velocity, noise, 4, clamp=False)
    assert [float(t[0]) for _, t in seen] == [1.0, 0.75, 0.5, 0.25]
    assert all(t.dtype == torch.float32 and t.shape == (1,) for _, t in seen)
    factor = (1 - 1 / 4) * (1 - 0.75 / 4) * (1 - 0.5 / 4) * (1 - 0.25 / 4)
    torch.testing.assert_close(out, noise * factor, rtol=0, atol=1e-7)
    # Each step's input is the previous z minus dt times the velocity.
    for (z0, t0), (z1, _) in zip(seen, seen[1:]):
        torch.testing.assert_close(z1, z0 - 0.25 * z0 * t0[:, None, None], rtol=0, atol=0)


def test_straight_flow_recovers_the_target_and_clamps():
    """For z_t = (1 - t) x + t eps the exact velocity eps - x is constant: Euler is exact."""
    x = torch.tensor([[[0.3, -0.7, 1.8]]])
    eps = torch.tensor([[[1.0, 2.0, -3.0]]])
    out = euler_sample(lambda z, t: eps - x, eps, 4, clamp=False)
    torch.testing.assert_close(out, x, rtol=0, atol=1e-6)
    clamped = euler_sample(lambda z, t: eps - x, eps, 4)
    torch.testing.assert_close(clamped, x.clamp(-1, 1), rtol=0, atol=1e-6)
    assert float(clamped.max()) == 1.0


def test_batched_rows_are_independent():
    noise = torch.randn(3, 10, 7, generator=torch.Generator().manual_seed(0))
    field = lambda z, t: torch.sin(z) * t[:, None, None]  # noqa: E731
    batched = euler_sample(field, noise, 4)
    for i in range(3):
        assert torch.equal(euler_sample(field, noise[i : i + 1], 4)[0], batched[i])
