"""Policies: the contract (base.py), built-in plumbing policies, and the model wrappers.

``locate_checkpoint(preset, suite, checkpoint)`` (``libero_ivra.checkpoints``, re-exported here)
turns a checkpoint value into a folder for every model kind without importing model code; it
lives above the run spec, which calls it, so the spec never imports this package.
``build_policy(spec, options)`` is the one entry point to a policy. It resolves the device
(``auto`` -> CUDA when available) and the checkpoint, then calls the model package's
``build_policy(preset, *, suite, checkpoint, ivra, device)`` with a resolved
``hub.Checkpoint`` and ``torch.device``.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from libero_ivra.checkpoints import CHECKPOINT_FILES, MODEL_KINDS, locate_checkpoint
from libero_ivra.options import ExecutionOptions
from libero_ivra.policies.base import Policy
from libero_ivra.presets import PLUMBING_KINDS

__all__ = ["CHECKPOINT_FILES", "MODEL_KINDS", "Policy", "build_policy", "locate_checkpoint"]

if TYPE_CHECKING:
    from libero_ivra.spec import RunSpec


def build_policy(spec: RunSpec, options: ExecutionOptions | None = None) -> Policy:
    """Instantiate the policy a run spec names, on the device the execution options name."""
    preset = spec.preset
    if preset.kind in PLUMBING_KINDS:
        from libero_ivra.policies.plumbing import RandomPolicy, ZeroPolicy

        return (ZeroPolicy if preset.kind == "zero" else RandomPolicy)(preset.protocol)
    checkpoint = locate_checkpoint(preset, spec.suite, spec.checkpoint)
    from libero_ivra.policies.device import resolve_device

    device = resolve_device((options or ExecutionOptions()).device)
    module = importlib.import_module(f"libero_ivra.policies.{preset.kind}")
    return module.build_policy(preset, suite=spec.suite, checkpoint=checkpoint, ivra=spec.ivra, device=device)
