"""Which files each model kind's checkpoints need, and where a checkpoint is.

``locate_checkpoint(preset, suite, checkpoint)`` is the one place that turns a checkpoint value
(the run's, else the preset's for the suite; a local folder or a hub id through the Hugging
Face cache) into a folder, for every model kind and without importing model code: the run
spec calls it before anything that depends on the checkpoint, ``policies.build_policy`` to load
it. Resource resolution, above the spec: it imports neither the spec nor the policies.
"""

from __future__ import annotations

from libero_ivra import hub
from libero_ivra.errors import UserError
from libero_ivra.presets import PLUMBING_KINDS, PolicyPreset, Suite

#: The model kinds, each with the files its checkpoints need from the hub (no remote code; OpenVLA-OFT's
#: two head files are pickles, read weights-only). Declared here, free of model code, so a checkpoint
#: resolves before torch is imported.
CHECKPOINT_FILES: dict[str, tuple[str, ...]] = {
    "openvla": ("*.json", "*.safetensors", "tokenizer.model"),
    "oft": ("*.json", "*.safetensors", "tokenizer.model", "*action_head*checkpoint*", "*proprio_projector*checkpoint*"),
    "flower": ("model.safetensors", "config.yaml", "config.json", "florence2_config.json", "tokenizer.json"),
    # LeRobot's save: the policy config, weights and both processor pipelines with their normaliser
    # files; the base VLM (config, tokenizer) is resolved from the vlm_model_name it names.
    "smolvla": ("config.json", "model.safetensors", "policy_*processor*.json", "policy_*processor*.safetensors"),
    # LeRobot's π0.5 save, the same files; the gated PaliGemma tokenizer comes from its own repo unless
    # a tokenizer.json sits beside the weights (tiny checkpoints, which also state their shape).
    "pi05": ("config.json", "model.safetensors", "policy_*processor*.json", "policy_*processor*.safetensors",
             "tokenizer.json", "libero_ivra_shape.json"),
}
MODEL_KINDS = tuple(CHECKPOINT_FILES)
#: A preset may also name its own policy class by import path, ``module.path:ClassName`` (docs/policies.md).
IMPORT_PATH_FORM = "module.path:ClassName"


def kind_names() -> tuple[str, ...]:
    """Every built-in kind a preset may name: the models, then the plumbing policies."""
    return MODEL_KINDS + PLUMBING_KINDS


def is_import_path(kind: str) -> bool:
    """Whether ``kind`` names a policy class by import path (``module.path:ClassName``)."""
    module, sep, name = kind.partition(":")
    return bool(sep) and all(p.isidentifier() for p in module.split(".")) and name.isidentifier()


def check_kind(kind: str, what: str) -> str:
    """``kind`` if it is a built-in kind or an import path, else a UserError listing the valid ones."""
    if kind in kind_names() or is_import_path(kind):
        return kind
    raise UserError(f"{what}: unknown kind {kind!r}; valid: {', '.join(kind_names())}, or {IMPORT_PATH_FORM}")


def takes_ivra(kind: str) -> bool | None:
    """Whether a kind can apply IVRA: True for the models, False for the plumbing policies, None for a
    class named by import path (its ``applies_ivra`` attribute says, once it is imported)."""
    if kind in PLUMBING_KINDS:
        return False
    return None if is_import_path(kind) else True


def locate_checkpoint(preset: PolicyPreset, suite: Suite, checkpoint: str | None) -> hub.Checkpoint | None:
    """The folder of the checkpoint a policy loads (``checkpoint``, else the preset's for ``suite``); None
    for the plumbing policies, which load nothing. A hub id comes from the cache or is fetched."""
    if preset.kind in PLUMBING_KINDS:
        return None
    source = checkpoint or preset.checkpoint_for(suite)
    if is_import_path(preset.kind):  # a policy of one's own loads a checkpoint only when one is named
        return hub.resolve(source, ("*",)) if source else None
    check_kind(preset.kind, f"model preset {preset.name!r}")
    ways_out = (f"pass --checkpoint DIR, or try it without weights: libero-ivra make-tiny {preset.kind} "
                f"tiny/{preset.kind}, then --checkpoint tiny/{preset.kind}")
    if not source:
        raise UserError(f"there is no released {preset.name} checkpoint for {suite.checkpoint_suite}; {ways_out}")
    try:
        return hub.resolve(source, CHECKPOINT_FILES[preset.kind])
    except UserError as e:
        if checkpoint:  # the user named it: the hub's line says what is wrong with it
            raise
        raise UserError(f"{e} (--checkpoint DIR); without weights: libero-ivra make-tiny {preset.kind} "
                        f"tiny/{preset.kind}, then --checkpoint tiny/{preset.kind}") from None
