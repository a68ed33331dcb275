"""Load an X-VLA checkpoint in LeRobot's layout (a folder or hub id) strictly, on the meta device.

The folder holds LeRobot's files (``policies.lerobot``): ``config.json`` of type ``xvla`` with the
whole Florence-2 architecture under ``florence_config`` (no Florence-2 repo is needed), the weights
(keymap.py) and both processor pipelines. The tokenizer is the tokenizer step's ``tokenizer_name``
(else the config's, default ``facebook/bart-large``): a folder next to the checkpoint, a folder as given, or a hub id
through the Hugging Face cache. Every weight of the model must be in ``model.safetensors`` and
nothing else may be (the LM bias left by the deleted ``lm_head`` is the one known extra): a
renamed key is one line, never random weights.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import torch

from libero_ivra import hub
from libero_ivra.errors import UserError
from libero_ivra.policies.device import resolve_device
from libero_ivra.policies.lerobot import Processors, assign_strict, read_config, read_processors, read_weights
from libero_ivra.policies.meta_init import parameters_on_meta
from libero_ivra.policies.xvla import keymap
from libero_ivra.policies.xvla.config import POLICY_TYPE, XVLAConfig, xvla_config
from libero_ivra.policies.xvla.modeling import XVLA
from libero_ivra.policies.xvla.processing import XVLAProcessor, domain_id

log = logging.getLogger(__name__)

TOKENIZER_FILES = ("tokenizer.json", "tokenizer_config.json", "special_tokens_map.json", "vocab.json", "merges.txt",
                   "added_tokens.json")
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


@dataclass
class Loaded:
    model: XVLA
    processor: XVLAProcessor
    processors: Processors
    folder: Path


def tokenizer_source(name: str, checkpoint: Path) -> hub.Checkpoint:
    """The tokenizer ``name`` names: a folder next to the checkpoint, a folder as given, or a hub id (cache first)."""
    beside = checkpoint / Path(name).expanduser()
    if not Path(name).expanduser().is_absolute() and beside.is_dir():
        return hub.Checkpoint(beside.resolve(), True)
    return hub.resolve(name, TOKENIZER_FILES, "X-VLA tokenizer")


def tokenizer_name(cfg: XVLAConfig, processors: Processors) -> str:
    """The tokenizer step's name, else the config's ``tokenizer_name`` (default facebook/bart-large)."""
    return processors.tokenizer.name if processors.tokenizer and processors.tokenizer.name else cfg.tokenizer_name


def read_settings(folder: Path) -> tuple[XVLAConfig, Processors]:
    """The config and both processor pipelines of a checkpoint folder (JSON only, no weights)."""
    return xvla_config(read_config(folder, POLICY_TYPE), f"X-VLA checkpoint {folder}"), read_processors(folder)


def loaded_sources(folder: Path) -> dict[str, tuple[hub.Checkpoint, tuple[str, ...]]]:
    """The tokenizer folder X-VLA reads besides its checkpoint, with its files, for the run's fingerprint."""
    return {"tokenizer": (tokenizer_source(tokenizer_name(*read_settings(folder)), folder), TOKENIZER_FILES)}


def load_tokenizer(folder: Path):
    from transformers import AutoTokenizer

    try:
        return AutoTokenizer.from_pretrained(str(folder))
    except (OSError, ValueError) as e:
        raise UserError(f"the X-VLA tokenizer in {folder} cannot be read: {str(e).splitlines()[0]}") from None


def build_on_meta(cfg: XVLAConfig, device: torch.device) -> XVLA:
    """The model with its parameters on the meta device (buffers real, on ``device``)."""
    with torch.device(device), parameters_on_meta():
        return XVLA(cfg)


def load_model(folder: Path, cfg: XVLAConfig, device: torch.device, dtype: torch.dtype | None = None) -> XVLA:
    where = f"X-VLA checkpoint {folder}"
    mapped = keymap.remap(read_weights(folder), where)
    if mapped.unexpected:
        names = ", ".join(mapped.unexpected[:3]) + (f" and {len(mapped.unexpected) - 3} more" if len(mapped.unexpected) > 3 else "")
        raise UserError(f"{where} holds {len(mapped.unexpected)} weight(s) this model does not have: {names} "
                        "(another layout or a newer LeRobot?)")
    model = build_on_meta(cfg, device)
    assign_strict(model, mapped.tensors, prefix="", where=where, device=device)
    # _apply_dtype (modeling_xvla.py): the whole model in the config's dtype.
    model.to(dtype or DTYPES[cfg.dtype]).eval().requires_grad_(False)
    log.info("X-VLA %s: %d tensors loaded, %d unused (%s)", folder, len(mapped.tensors), len(mapped.ignored),
             ", ".join(mapped.ignored))
    return model


def load_xvla(folder: Path, device: str | torch.device = "cpu", dtype: torch.dtype | None = None) -> Loaded:
    """X-VLA from a LeRobot checkpoint folder, on ``device`` in ``dtype`` (default: the config's)."""
    folder = Path(folder)
    cfg, processors = read_settings(folder)  # before the weights: a missing file is found in milliseconds
    tokenizer = load_tokenizer(tokenizer_source(tokenizer_name(cfg, processors), folder).folder)
    processor = XVLAProcessor(cfg, processors, tokenizer, domain_id(folder))
    model = load_model(folder, cfg, resolve_device(device), dtype)
    return Loaded(model, processor, processors, folder)
