"""Policies: the contract (base.py), built-in plumbing policies, and the model wrappers.

``locate_checkpoint(preset, suite, checkpoint)`` is the one place that turns a checkpoint value
(the run's, else the preset's for the suite; a local folder or a hub id through the Hugging
Face cache) into a folder, for every model kind and without importing model code: the run
spec calls it before anything that depends on the checkpoint, ``build_policy`` to load it.
``build_policy(spec, options)`` is the one entry point to a policy. It resolves the device
(``auto`` -> CUDA when available) and the checkpoint, then calls the model package's
``build_policy(preset, *, suite, checkpoint, ivra, device)`` with a resolved
``hub.Checkpoint`` and ``torch.device``.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from libero_ivra.errors import UserError
from libero_ivra.options import ExecutionOptions
from libero_ivra.policies import hub
from libero_ivra.policies.base import Policy
from libero_ivra.presets import PLUMBING_KINDS, PolicyPreset, Suite

if TYPE_CHECKING:
    from libero_ivra.spec import RunSpec

#: The model kinds, each with the files its checkpoints need from the hub (no remote code; OpenVLA-OFT's
#: two head files are pickles, read weights-only). Declared here, free of model code, so a checkpoint
#: resolves before torch is imported.
CHECKPOINT_FILES: dict[str, tuple[str, ...]] = {
    "openvla": ("*.json", "*.safetensors", "tokenizer.model"),
    "oft": ("*.json", "*.safetensors", "tokenizer.model", "*action_head*checkpoint*", "*proprio_projector*checkpoint*"),
    "flower": ("model.safetensors", "config.yaml", "config.json", "florence2_config.json", "tokenizer.json"),
    # LeRobot's π0.5 folder (config, weights, processor pipelines and their normaliser statistics); the
    # PaliGemma tokenizer comes from its own gated repo unless a tokenizer.json sits beside the weights.
    "pi05": ("*.json", "*.safetensors", "tokenizer.json"),
}
MODEL_KINDS = tuple(CHECKPOINT_FILES)


def locate_checkpoint(preset: PolicyPreset, suite: Suite, checkpoint: str | None) -> hub.Checkpoint | None:
    """The folder of the checkpoint a policy loads (``checkpoint``, else the preset's for ``suite``); None
    for the plumbing policies, which load nothing. A hub id comes from the cache or is fetched."""
    if preset.kind in PLUMBING_KINDS:
        return None
    if preset.kind not in CHECKPOINT_FILES:
        raise UserError(f"model preset {preset.name!r} has unknown kind {preset.kind!r}")
    source = checkpoint or preset.checkpoint_for(suite)
    if not source:
        raise UserError(f"there is no released {preset.name} checkpoint for {suite.checkpoint_suite}; "
                        "pass --checkpoint")
    return hub.resolve(source, CHECKPOINT_FILES[preset.kind])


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
