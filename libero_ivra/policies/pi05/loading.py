"""Load a LeRobot π0.5 checkpoint folder into ``PI05Model``: meta-device build, strict keys.

LeRobot loads with ``strict=False`` and prints the error (``modeling_pi05.py:1021, 1046-1047``), so
a file that misses weights runs with random ones. Here every key of the model must be in the file
and every key of the file in the model, with its shape; the one allowed absence is the VLM's
``embed_tokens.weight``, tied to ``paligemma.lm_head.weight`` (the file's metadata records the tie).
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open

from libero_ivra.errors import UserError
from libero_ivra.policies.meta_init import check_materialised, parameters_on_meta
from libero_ivra.policies.pi05.config import Pi05Config, read_config
from libero_ivra.policies.pi05.modeling import FLOAT32_PARAMS, PI05Model, tie_embeddings

log = logging.getLogger(__name__)

WEIGHTS = "model.safetensors"
TIED_KEY = "model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"


def build_on_meta(config: Pi05Config) -> PI05Model:
    """The model with every parameter on the meta device (shapes only), embeddings tied."""
    with parameters_on_meta():
        model = PI05Model(config)
    tie_embeddings(model)
    return model


def count_parameters(model: torch.nn.Module) -> int:
    """Distinct parameters (the tied embedding counted once), as ``PI05Pytorch`` counts them."""
    return sum(p.numel() for p in model.parameters())


def read_weights(folder: Path) -> dict[str, torch.Tensor]:
    path = Path(folder) / WEIGHTS
    if not path.is_file():
        raise UserError(f"π0.5 checkpoint {folder} has no {WEIGHTS}")
    try:
        with safe_open(str(path), framework="pt") as f:
            return {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError) as error:
        raise UserError(f"π0.5 weights {path} are unreadable: {error}") from None


def check_keys(model: PI05Model, tensors: dict[str, torch.Tensor], folder: Path) -> None:
    """Refuse (one line) a file whose keys or shapes differ from the model's."""
    own = {k: v for k, v in model.state_dict(keep_vars=True).items() if k != TIED_KEY}
    missing = sorted(set(own) - set(tensors))
    unexpected = sorted(set(tensors) - set(own))
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing (e.g. {missing[0]})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected (e.g. {unexpected[0]})")
        raise UserError(f"π0.5 checkpoint {folder} does not match its config: weights " + ", ".join(parts))
    for key, tensor in tensors.items():
        if tuple(tensor.shape) != tuple(own[key].shape):
            raise UserError(f"π0.5 checkpoint {folder}: {key} has shape {tuple(tensor.shape)}, the config gives "
                            f"{tuple(own[key].shape)}")


def model_dtype(name: str, dtype: torch.dtype) -> torch.dtype:
    """LeRobot's mixed precision: in bfloat16 the listed parameters stay float32."""
    if dtype == torch.float32 or any(part in name for part in FLOAT32_PARAMS):
        return torch.float32
    return dtype


def load_model(folder: Path, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32,
               config: Pi05Config | None = None) -> PI05Model:
    """``PI05Model`` from a checkpoint folder, on ``device``, in ``dtype`` (float32, or bfloat16 with
    LeRobot's float32 exceptions)."""
    folder = Path(folder)
    config = config or read_config(folder)
    tensors = read_weights(folder)
    model = build_on_meta(config)
    check_keys(model, tensors, folder)
    model.load_state_dict(
        {k: v.to(device=device, dtype=model_dtype(k, dtype)) for k, v in tensors.items()}, strict=False, assign=True
    )
    tie_embeddings(model)
    model.to(device)  # buffers (rotary tables) built on the CPU
    check_materialised(model)
    return model.eval().requires_grad_(False)
