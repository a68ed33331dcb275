"""Load a released SmolVLA checkpoint (a LeRobot folder or hub id) strictly, on the meta device.

The folder holds LeRobot's files (``policies.lerobot``); the base VLM's config and tokenizer come
from the ``vlm_model_name`` / ``tokenizer_name`` it names (a hub id, through the Hugging Face
cache, or a folder next to the checkpoint). Every weight of the model must be in
``model.safetensors`` and nothing else may be (the unused ``lm_head`` is the one known extra):
LeRobot loads with ``strict=False`` and would leave random weights instead.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import torch

from libero_ivra.errors import UserError
from libero_ivra.hub import Checkpoint
from libero_ivra.policies.device import resolve_device
from libero_ivra.policies.lerobot import Processors, assign_strict, read_config, read_processors, read_weights
from libero_ivra.policies.lerobot.vlm import BASE_VLM_FILES, resolve_base_vlm
from libero_ivra.policies.meta_init import parameters_on_meta
from libero_ivra.policies.smolvla.config import POLICY_TYPE, SmolVLAConfig, base_config
from libero_ivra.policies.smolvla.modeling import SmolVLA

log = logging.getLogger(__name__)

PREFIX = "model."
#: Saved by LeRobot, never used by inference.
IGNORED = ("model.vlm_with_expert.vlm.lm_head.weight",)


@dataclass
class Loaded:
    model: SmolVLA
    processors: Processors
    tokenizer: object  # a transformers tokenizer
    folder: Path
    base_vlm: Path


def model_dtype(device: torch.device) -> torch.dtype:
    """bfloat16 on CUDA, float32 elsewhere."""
    return torch.bfloat16 if device.type == "cuda" else torch.float32


def cast(model: SmolVLA, dtype: torch.dtype) -> SmolVLA:
    """``model`` in ``dtype``, except ``action_out_proj``: the reference casts the expert's output to
    float32 before it (modeling_smolvla.py:900-903), so it stays float32 and so do the velocities."""
    model.to(dtype)
    model.action_out_proj.to(torch.float32)
    return model


def build_on_meta(cfg: SmolVLAConfig, vlm_config) -> SmolVLA:
    with parameters_on_meta():
        return SmolVLA(cfg, vlm_config)


def load_tokenizer(folder: Path):
    from transformers import AutoTokenizer

    try:
        return AutoTokenizer.from_pretrained(str(folder))
    except (OSError, ValueError) as e:
        raise UserError(f"the SmolVLA tokenizer in {folder} cannot be read: {str(e).splitlines()[0]}") from None


def policy_config(folder: Path) -> SmolVLAConfig:
    """The checkpoint's ``config.json`` as a ``SmolVLAConfig`` (checked as it is read)."""
    return SmolVLAConfig.from_dict(read_config(folder, POLICY_TYPE), str(folder / "config.json"))


def read_settings(folder: Path) -> tuple[SmolVLAConfig, Processors]:
    """The config and processors of a SmolVLA checkpoint folder (no weights read)."""
    return policy_config(folder), read_processors(folder)


def base_sources(folder: Path, cfg: SmolVLAConfig, processors: Processors) -> dict[str, Checkpoint]:
    """The folders SmolVLA reads besides its checkpoint: the base VLM (its config, and its tokenizer
    unless the tokenizer step names another, which is then ``tokenizer``)."""
    base = resolve_base_vlm(cfg.vlm_model_name, folder)
    tok_name = processors.tokenizer.name if processors.tokenizer and processors.tokenizer.name else cfg.vlm_model_name
    if tok_name == cfg.vlm_model_name:
        return {"base VLM": base}
    return {"base VLM": base, "tokenizer": resolve_base_vlm(tok_name, folder)}


def loaded_sources(folder: Path) -> dict[str, tuple[Checkpoint, tuple[str, ...]]]:
    """``base_sources`` of a checkpoint folder with the files read from each, for the run's fingerprint."""
    return {role: (source, BASE_VLM_FILES) for role, source in base_sources(folder, *read_settings(folder)).items()}


def vlm_layer_count(folder: Path) -> int:
    """The layers of the VLM the checkpoint runs (its ``num_vlm_layers``), from the config files alone."""
    folder = Path(folder)
    cfg, processors = read_settings(folder)
    return base_config(base_sources(folder, cfg, processors)["base VLM"].folder, cfg).text_config.num_hidden_layers


def load_smolvla(folder: Path, device: str | torch.device = "cpu", dtype: torch.dtype | None = None) -> Loaded:
    """SmolVLA from a checkpoint folder, on ``device`` in ``dtype`` (default: ``model_dtype``)."""
    folder = Path(folder)
    cfg, processors = read_settings(folder)  # before the weights: a missing file is found in milliseconds
    sources = base_sources(folder, cfg, processors)
    base = sources["base VLM"].folder
    vlm_config = base_config(base, cfg)
    tokenizer = load_tokenizer(sources.get("tokenizer", sources["base VLM"]).folder)
    device = resolve_device(device)
    with torch.device(device):
        model = build_on_meta(cfg, vlm_config)
    report = assign_strict(model, read_weights(folder), prefix=PREFIX, where=f"SmolVLA checkpoint {folder}",
                           ignored=IGNORED, device=device)
    cast(model, dtype or model_dtype(device)).eval().requires_grad_(False)
    log.info("SmolVLA %s: %d tensors loaded, %d unused (%s)", folder, len(model.state_dict()), len(report.ignored),
             ", ".join(report.ignored))
    return Loaded(model, processors, tokenizer, folder, base)
