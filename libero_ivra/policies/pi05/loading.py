"""Load a LeRobot π0.5 checkpoint folder into ``PI05Model``: meta-device build, strict keys.

LeRobot loads with ``strict=False`` and prints the error (``modeling_pi05.py:1021, 1046-1047``), so
a file that misses weights runs with random ones. Here every key of the model must be in the file
and every key of the file in the model, with its shape (``lerobot.checkpoint.assign_strict``); the one
allowed absence is the VLM's ``embed_tokens.weight``, tied to ``paligemma.lm_head.weight`` (the
file's metadata records the tie), which takes the LM head's values.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch

from libero_ivra.policies.lerobot.checkpoint import assign_strict, read_weights
from libero_ivra.policies.meta_init import check_materialised, parameters_on_meta
from libero_ivra.policies.pi05.config import Pi05Config, read_config
from libero_ivra.policies.pi05.modeling import FLOAT32_PARAMS, PI05Model, tie_embeddings, untie_embeddings

log = logging.getLogger(__name__)

WEIGHTS = "model.safetensors"
TIED_KEY = "model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"
LM_HEAD_KEY = "model.paligemma_with_expert.paligemma.lm_head.weight"


def build_on_meta(config: Pi05Config) -> PI05Model:
    """The model with every parameter on the meta device (shapes only), embeddings tied."""
    with parameters_on_meta():
        model = PI05Model(config)
    tie_embeddings(model)
    return model


def count_parameters(model: torch.nn.Module) -> int:
    """Distinct parameters (the tied embedding counted once), as ``PI05Pytorch`` counts them."""
    return sum(p.numel() for p in model.parameters())


def model_dtype(name: str, dtype: torch.dtype) -> torch.dtype:
    """LeRobot's mixed precision: in bfloat16 the listed parameters stay float32."""
    if dtype == torch.float32 or any(part in name for part in FLOAT32_PARAMS):
        return torch.float32
    return dtype


def load_model(folder: Path, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32,
               config: Pi05Config | None = None) -> PI05Model:
    """``PI05Model`` from a checkpoint folder, on ``device``, in ``dtype`` (float32, or bfloat16 with
    LeRobot's float32 exceptions). Keys and shapes are checked by the LeRobot core's strict loader."""
    folder = Path(folder)
    config = config or read_config(folder)
    tensors = read_weights(folder)
    with parameters_on_meta():
        model = PI05Model(config)
    untie_embeddings(model)  # transformers ties them at build; the embedding gets the LM head's tensor, then is tied to it
    for name, param in model.named_parameters():
        param.data = param.data.to(model_dtype(name, dtype))
    if LM_HEAD_KEY in tensors and TIED_KEY not in tensors:
        tensors[TIED_KEY] = tensors[LM_HEAD_KEY]
    assign_strict(model, tensors, prefix="", where=f"π0.5 checkpoint {folder}", device=device)
    tie_embeddings(model)
    model.to(device)  # buffers (rotary tables) built on the CPU
    check_materialised(model)
    return model.eval().requires_grad_(False)
