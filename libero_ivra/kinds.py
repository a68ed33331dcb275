"""The kind registry: the model kinds with the files their checkpoints need, the plumbing policies,
and policy classes named by import path. The floor below the presets, the checkpoints and the
policies, which all validate a kind here; it imports nothing of the project but its errors.
"""

from __future__ import annotations

from libero_ivra.errors import UserError

#: Built-in policies that load no model (tests, benchmarks); model settings do not apply to them.
PLUMBING_KINDS = ("zero", "random")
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
    # LeRobot's X-VLA save, the same files (Florence-2's sizes are in config.json); the BART tokenizer
    # comes from the tokenizer_name it names (facebook/bart-large, or a folder beside the weights).
    "xvla": ("config.json", "model.safetensors", "policy_*processor*.json", "policy_*processor*.safetensors"),
}
MODEL_KINDS = tuple(CHECKPOINT_FILES)
#: A policy answered by a foreign server (openpi's ``serve_policy.py``): the preset states the client
#: side of its protocol, the server holds the model; nothing is loaded here and IVRA cannot apply.
REMOTE_KIND = "remote"
#: A policy class of one's own may read anything in the checkpoint it is given.
OWN_POLICY_FILES = ("*",)
#: The kinds that execute ``n_action_steps`` actions of each predicted chunk (LeRobot's chunking policies:
#: ``--policy.n_action_steps``), read from the checkpoint's ``config.json`` unless a preset or
#: ``--n-action-steps`` sets it; LeRobot's own default when the file names none (configuration_smolvla.py,
#: configuration_pi05.py: ``n_action_steps: int = 50``).
ACTION_STEPS_KINDS = ("smolvla", "pi05")
CHECKPOINT_ACTION_STEPS_DEFAULT = 50
#: A preset may also name its own policy class by import path, ``module.path:ClassName`` (docs/policies.md).
IMPORT_PATH_FORM = "module.path:ClassName"


def checkpoint_files(kind: str) -> tuple[str, ...]:
    """The files a checkpoint of ``kind`` (a model kind or an import path) is read from."""
    return OWN_POLICY_FILES if is_import_path(kind) else CHECKPOINT_FILES[kind]


def kind_names() -> tuple[str, ...]:
    """Every built-in kind a preset may name: the models, a foreign server's, then the plumbing policies."""
    return MODEL_KINDS + (REMOTE_KIND,) + PLUMBING_KINDS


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
    """Whether a kind can apply IVRA: True for the models, False for the plumbing policies and a foreign
    server, None for a class named by import path (its ``applies_ivra`` attribute says, once imported)."""
    if kind in PLUMBING_KINDS or kind == REMOTE_KIND:
        return False
    return None if is_import_path(kind) else True
