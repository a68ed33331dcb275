"""Policies: the contract (base.py), built-in plumbing policies, and the model wrappers.

``build_policy(spec, options)`` is the one entry point. It resolves, for every model kind, the
device (``auto`` -> CUDA when available) and the checkpoint (the spec's, else the preset's for
the suite; a local folder or a hub id through the Hugging Face cache), then calls the model
package's ``build_policy(preset, *, suite, checkpoint, ivra, device)`` with a resolved
``hub.Checkpoint`` and ``torch.device``; each package lists the files it needs in
``HUB_PATTERNS``.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from libero_ivra.errors import UserError
from libero_ivra.options import ExecutionOptions
from libero_ivra.policies.base import Policy
from libero_ivra.presets import PLUMBING_KINDS

if TYPE_CHECKING:
    from libero_ivra.spec import RunSpec

MODEL_KINDS = ("openvla", "flower", "oft")


def build_policy(spec: RunSpec, options: ExecutionOptions | None = None) -> Policy:
    """Instantiate the policy a run spec names, on the device the execution options name."""
    preset = spec.preset
    if preset.kind in PLUMBING_KINDS:
        from libero_ivra.policies.plumbing import RandomPolicy, ZeroPolicy

        return (ZeroPolicy if preset.kind == "zero" else RandomPolicy)(preset.protocol)
    if preset.kind not in MODEL_KINDS:
        raise UserError(f"model preset {preset.name!r} has unknown kind {preset.kind!r}")
    source = spec.checkpoint or preset.checkpoint_for(spec.suite)
    if not source:
        raise UserError(f"there is no released {preset.name} checkpoint for {spec.suite.checkpoint_suite}; "
                        "pass --checkpoint")
    from libero_ivra.policies import hub
    from libero_ivra.policies.device import resolve_device

    device = resolve_device((options or ExecutionOptions()).device)
    module = importlib.import_module(f"libero_ivra.policies.{preset.kind}")
    checkpoint = hub.resolve(source, module.HUB_PATTERNS)
    return module.build_policy(preset, suite=spec.suite, checkpoint=checkpoint, ivra=spec.ivra, device=device)
