"""A paired A/B evaluation: the same episode keys with IVRA off (A) and on (B), per suite."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from libero_ivra.spec import RunSpec, build_spec


def ab_specs(suites: list[str], model: str, *, tasks: tuple[int, ...] | None, trials: int | None,
             max_steps: int | None, checkpoint: str | None, numerics: str | None = None,
             server: str | None = None, instruction_source: str | None = None,
             n_action_steps: int | None = None,
             **ivra_overrides: Any) -> list[tuple[RunSpec, RunSpec]]:
    """One (IVRA off, IVRA on) spec pair per suite; the IVRA overrides (``build_spec``'s ``ivra_*``) apply to B only."""
    pairs = []
    for suite in suites:
        common = dict(suite=suite, model=model, tasks=tasks, trials=trials, max_steps=max_steps, checkpoint=checkpoint,
                      numerics=numerics, server=server, instruction_source=instruction_source,
                      n_action_steps=n_action_steps)
        a = build_spec(**common, ivra=False)
        b = build_spec(**common, ivra=True, **ivra_overrides)
        pairs.append((a, b))
    return pairs


def run_ab(pairs: list[tuple[RunSpec, RunSpec]], out: Path, execute: Callable[[RunSpec, Path], str]) -> list[tuple[str, str]]:
    """Run (or resume) both sides of every pair into ``out``; returns the run-name pairs."""
    return [(execute(a, out), execute(b, out)) for a, b in pairs]
