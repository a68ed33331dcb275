"""π0.5 (LeRobot's ``pi05``, Physical Intelligence): PaliGemma (SigLIP so400m + Gemma 2B) with a Gemma
300M flow-matching action expert, from LeRobot's released checkpoints.

``config`` (no torch) reads LeRobot's ``config.json``; ``modeling`` is the network on transformers'
native modules; ``loading`` builds it on the meta device and loads strictly; ``prompt`` and
``tokenizer`` build the state-in-prompt text and its ids; ``processing`` runs the LeRobot LIBERO
path on the shared core (``policies.lerobot``); ``policy`` is the LIBERO policy; ``tiny`` writes
tiny random checkpoints; ``affinity`` feeds the affinity figure.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from libero_ivra.errors import UserError

if TYPE_CHECKING:
    import torch

    from libero_ivra.hub import Checkpoint
    from libero_ivra.policies.pi05.policy import Pi05Policy
    from libero_ivra.presets import IVRAConfig, PolicyPreset, Suite

#: Model settings of the preset (``[model]``) this package reads.
MODEL_SETTINGS = ("n_action_steps", "numerics")


def build_policy(preset: PolicyPreset, *, suite: Suite, checkpoint: Checkpoint, ivra: IVRAConfig,
                 device: torch.device) -> Pi05Policy:
    """π0.5 for a suite from a resolved checkpoint folder: bfloat16 on CUDA (LeRobot's float32
    exceptions kept), float32 elsewhere."""
    import torch

    from libero_ivra.policies.lerobot.processors import read_processors
    from libero_ivra.policies.pi05.config import read_config
    from libero_ivra.policies.pi05.loading import load_model
    from libero_ivra.policies.pi05.policy import Pi05Policy
    from libero_ivra.policies.pi05.processing import Pi05Processor
    from libero_ivra.policies.pi05.tokenizer import load_tokenizer

    _check_settings(preset)
    folder = checkpoint.folder
    config = read_config(folder)
    chosen = _with_settings(preset, config)
    processors = read_processors(folder)
    settings = processors.tokenizer
    if settings is not None and (settings.padding, settings.padding_side) != ("max_length", "right"):
        raise UserError(f"π0.5 checkpoint {folder}: its tokenizer step pads {settings.padding}/{settings.padding_side}; "
                        "LeRobot's π0.5 pads right to max_length")
    tokenizer = load_tokenizer(folder, settings.max_length if settings else config.tokenizer_max_length)
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    model = load_model(folder, device=device, dtype=dtype, config=config)
    return Pi05Policy(model, Pi05Processor(config, processors, tokenizer), preset.protocol,
                      n_action_steps=chosen.n_action_steps,
                      numerics=preset.numerics, ivra=ivra)


def loaded_sources(folder) -> dict[str, tuple[Checkpoint, tuple[str, ...]]]:
    """The folders π0.5 reads besides its checkpoint, with the files read from each: the PaliGemma
    tokenizer's repo, unless its ``tokenizer.json`` lies beside the weights (one of the checkpoint's files)."""
    from libero_ivra.policies.pi05.tokenizer import TOKENIZER_FILE, tokenizer_source

    source = tokenizer_source(folder)
    return {} if source is None else {"tokenizer": (source, (TOKENIZER_FILE,))}


def _check_settings(preset: PolicyPreset) -> None:
    unknown = sorted(set(preset.model) - set(MODEL_SETTINGS))
    if unknown:
        raise UserError(f"model preset {preset.name!r}: unknown π0.5 settings {', '.join(unknown)}")


def _with_settings(preset: PolicyPreset, config):
    """The checkpoint's config with the preset's ``n_action_steps``, checked as the file's own field."""
    return config.with_settings({k: v for k, v in preset.model.items() if k == "n_action_steps"},
                                f"model preset {preset.name!r}")


def check_policy(preset: PolicyPreset, *, suite: Suite, checkpoint: Checkpoint, ivra: IVRAConfig) -> None:
    """What ``build_policy`` refuses in the settings, the config and IVRA against the VLM's depth, read
    from ``config.json`` alone (no weights): every arm of a campaign is checked before its first episode."""
    from libero_ivra.ivra import resolve_layers
    from libero_ivra.policies.pi05.config import read_config
    from libero_ivra.policies.pi05.policy import check_ivra

    _check_settings(preset)
    config = _with_settings(preset, read_config(checkpoint.folder))
    check_ivra(ivra)
    if ivra.enabled:
        try:
            resolve_layers(config.shape.vlm.depth, ivra.layers)
        except ValueError as e:
            raise UserError(f"π0.5 IVRA settings: {e}") from None


def make_tiny_checkpoint(directory, seed: int = 0):
    from libero_ivra.policies.pi05.tiny import make_tiny_checkpoint as make

    return make(directory, seed=seed)
