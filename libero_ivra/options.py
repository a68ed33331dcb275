"""Execution options: how a run executes, never what it computes.

Device, simulator workers, batch size, backend, Ray placement, video, rendering every step and
hard resets decide speed and side outputs only; episodes are identical under any of them (everything stochastic is seeded from
the episode key). They are therefore not part of the run spec or its hashes. One object carries
them from the command line through campaigns, ``execute`` and the Ray actors.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

from libero_ivra.errors import UserError

BACKENDS = ("local", "ray")


def seconds_from_env(name: str, default: float, low: float, high: float) -> float:
    """``$name`` as seconds in ``[low, high]`` (ASCII digits only), ``default`` when unset; else a UserError."""
    text = os.environ.get(name, "").strip()
    if not text:
        return default
    try:
        value = float(text) if text.isascii() else math.nan  # float() reads other scripts' digits ('٣' as 3)
    except ValueError:
        value = math.nan
    if not low <= value <= high:  # also refuses nan and inf
        raise UserError(f"{name} must be a number of seconds from {low:g} to {high:g}, got {text!r}")
    return value


def parse_workers(value: str | int) -> int | None:
    """``N`` (at least 1) or ``auto`` (returned as None); anything else is a UserError."""
    text = str(value).strip().lower()
    if text == "auto":
        return None
    try:
        if not text.isascii():  # int() reads other scripts' digits ('٣' as 3); the command line takes ASCII
            raise ValueError(text)
        n = int(text)
    except ValueError:
        raise UserError(f"workers must be a positive integer or 'auto', got {value!r}") from None
    if n < 1:
        raise UserError(f"workers must be at least 1, got {n}")
    return n


def check_layout(workers: int | None, batch_size: int | None) -> None:
    """Refuse a batch below 1, or more workers than slots (a worker would have nothing to do)."""
    if batch_size is not None and batch_size < 1:
        raise UserError(f"batch size must be at least 1, got {batch_size}")
    if workers is not None and batch_size is not None and workers > batch_size:
        raise UserError(f"workers ({workers}) must not exceed the batch size ({batch_size}): a worker would have no slot")


@dataclass(frozen=True)
class ExecutionOptions:
    """device: auto, cpu, cuda or cuda:N (resolved once, in ``policies.build_policy``).
    workers: simulator processes (per Ray actor with the Ray backend), N or "auto".
    batch_size: env slots per batched policy call (default: one per worker).
    backend: "local", or "ray" (actors, one GPU each, pull episodes from one queue).
    ray_address / ray_actors: an existing cluster and the number of actors (Ray only).
    video: film the first that many trials of each task.
    render_every_step: render the cameras on every simulator step, read or not (the slower
        path; frames nobody reads are otherwise skipped, with the same episodes either way).
    hard_reset: start every trial with LIBERO's own hard reset, the scene rebuilt from its XML
        (the slower path; the fast reset restores the same state in the compiled scene, with
        the same episodes either way: ``libero_ivra/sim/resets.py``).
    """

    device: str = "auto"
    workers: int | str = 1
    batch_size: int | None = None
    backend: str = "local"
    ray_address: str | None = None
    ray_actors: int | None = None
    video: int = 0
    render_every_step: bool = False
    hard_reset: bool = False

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise UserError(f"backend must be one of {', '.join(BACKENDS)}, got {self.backend!r}")
        if self.backend != "ray" and (self.ray_address is not None or self.ray_actors is not None):
            raise UserError("--ray-address and --ray-actors need --backend ray")
        if self.ray_actors is not None and self.ray_actors < 1:
            raise UserError(f"Ray actors must be at least 1, got {self.ray_actors}")
        if self.video < 0:
            raise UserError(f"--video must be 0 or more episodes per task, got {self.video}")
        check_layout(parse_workers(self.workers), self.batch_size)

    @property
    def n_workers(self) -> int | None:
        """The worker count, or None for "auto"."""
        return parse_workers(self.workers)
