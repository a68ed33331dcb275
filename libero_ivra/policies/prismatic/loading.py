"""Reading released Prismatic checkpoints: ``config.json`` and the safetensors weights.

The state dict keeps the official names (``vision_backbone.featurizer.*``,
``vision_backbone.fused_featurizer.*``, ``projector.fc1/fc2/fc3.*``, ``language_model.*``).
The one rename: the reference stores timm's LayerScale ``gamma`` as ``scale_factor``
(``ls_apply_patch`` in modeling_prismatic.py), mapped here in both directions.

Models are built with their parameters on the meta device (``build_on_meta``) and the
checkpoint's tensors put in their place: no random initialisation.
"""

from __future__ import annotations

import contextlib
import json
import re
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from libero_ivra.errors import UserError
from libero_ivra.policies.meta_init import assign_tensors, check_untied, parameters_on_meta
from libero_ivra.policies.prismatic.config import OpenVLAConfig
from libero_ivra.policies.prismatic.modeling import PRISMATIC_PARTS, PrismaticVLA

_LAYERSCALE = re.compile(r"\.(ls[12])\.scale_factor$")
_GAMMA = re.compile(r"\.(ls[12])\.gamma$")
Model = TypeVar("Model", bound=nn.Module)


def from_official_key(key: str) -> str:
    """Checkpoint name -> module name (``ls1.scale_factor`` -> timm 1.x ``ls1.gamma``)."""
    return _LAYERSCALE.sub(r".\1.gamma", key)


def to_official_key(key: str) -> str:
    """Module name -> checkpoint name."""
    return _GAMMA.sub(r".\1.scale_factor", key)


def read_json(path: Path) -> Any:
    if not path.is_file():
        raise UserError(f"checkpoint file missing: {path}")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise UserError(f"{path} is not valid JSON: {e}") from None


def read_config(folder: Path) -> OpenVLAConfig:
    """``config.json`` as written by the reference's ``OpenVLAConfig``."""
    return OpenVLAConfig.from_dict(read_json(folder / "config.json"), source=str(folder / "config.json"))


def weight_files(folder: Path) -> list[Path]:
    """The safetensors shards, from ``model.safetensors.index.json`` or ``model.safetensors``."""
    index = folder / "model.safetensors.index.json"
    if index.is_file():
        shards = sorted(set(read_json(index).get("weight_map", {}).values()))
        missing = [s for s in shards if not (folder / s).is_file()]
        if not shards or missing:
            raise UserError(f"checkpoint {folder}: weight shard missing: {missing[0] if missing else '(empty index)'}")
        return [folder / s for s in shards]
    single = folder / "model.safetensors"
    if not single.is_file():
        raise UserError(f"checkpoint {folder} has no model.safetensors or model.safetensors.index.json")
    return [single]


def _prismatic_state(model: PrismaticVLA) -> dict[str, torch.Tensor]:
    """The model's entries that ``model.safetensors`` holds, under their official names."""
    return {to_official_key(k): v for k, v in model.state_dict().items() if k.split(".", 1)[0] in PRISMATIC_PARTS}


def load_weights(model: PrismaticVLA, files: list[Path], device: str | torch.device) -> None:
    """Put official-named tensors in place in ``model`` (built with parameters on the meta device).

    Every vision backbone, projector and language model entry must be present and shapes must
    match; each tensor is cast to the dtype the model was built in and moved to ``device``.
    """
    expected = _prismatic_state(model)
    seen: set[str] = set()
    for file in files:
        try:
            tensors = load_file(str(file))
        except (SafetensorError, OSError) as e:
            raise UserError(f"could not read {file}: {e}") from None
        for key, tensor in tensors.items():
            if key not in expected:
                raise UserError(f"{file.name}: unexpected tensor {key!r}; not a Prismatic checkpoint of this layout")
            if tuple(tensor.shape) != tuple(expected[key].shape):
                raise UserError(
                    f"{file.name}: {key} has shape {list(tensor.shape)} but the config implies {list(expected[key].shape)}"
                )
        assign_tensors(model, {from_official_key(k): v for k, v in tensors.items()}, device)
        seen.update(tensors)
        del tensors
    missing = sorted(set(expected) - seen)
    if missing:
        raise UserError(f"checkpoint lacks {len(missing)} tensors, e.g. {missing[0]}")


def save_weights(model: PrismaticVLA, path: Path) -> None:
    """Write the Prismatic parts of ``model`` as one safetensors file with the official key names."""
    save_file({k: v.contiguous() for k, v in _prismatic_state(model).items()}, str(path))


@contextlib.contextmanager
def default_dtype(dtype: torch.dtype) -> Iterator[None]:
    previous = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        yield
    finally:
        torch.set_default_dtype(previous)


def build_on_meta(build: Callable[[], Model], device: str | torch.device, dtype: torch.dtype) -> Model:
    """``build()`` with its parameters on the meta device, created in ``dtype`` on ``device``.

    The modules are created directly in ``dtype`` (as ``from_pretrained(torch_dtype=...)`` does),
    so buffers computed in float32, such as the rotary inverse frequencies, stay float32; the
    buffers are built on ``device`` as usual. The checkpoint's tensors then go in their place.
    """
    with torch.device(device), default_dtype(dtype), parameters_on_meta():
        model = build()
    check_untied(model)
    return model
