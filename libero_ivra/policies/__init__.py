"""Policies: the contract (base.py), built-in plumbing policies, and the model wrappers.

Each model package (``libero_ivra.policies.<kind>``) exports
``build_policy(preset, *, suite, checkpoint, ivra, device) -> Policy``.
"""

from __future__ import annotations

import importlib

from libero_ivra.errors import UserError
from libero_ivra.presets import IVRAConfig, PolicyPreset, SuiteProtocol
from libero_ivra.policies.base import Policy

MODEL_KINDS = ("openvla", "flower")


def build_policy(
    preset: PolicyPreset, *, suite: SuiteProtocol, checkpoint: str | None, ivra: IVRAConfig, device: str
) -> Policy:
    """Instantiate the policy a preset names."""
    if preset.kind in ("zero", "random"):
        from libero_ivra.policies.plumbing import RandomPolicy, ZeroPolicy

        cls = ZeroPolicy if preset.kind == "zero" else RandomPolicy
        return cls(preset.protocol)
    if preset.kind not in MODEL_KINDS:
        raise UserError(f"model preset {preset.name!r} has unknown kind {preset.kind!r}")
    module = importlib.import_module(f"libero_ivra.policies.{preset.kind}")
    build = getattr(module, "build_policy", None)
    if build is None:
        raise UserError(f"model {preset.kind!r} is not implemented yet")
    return build(preset, suite=suite, checkpoint=checkpoint, ivra=ivra, device=device)
