"""Loading released OpenVLA checkpoints: folder or hub id, config, statistics, weights.

The state dict keeps the official names (``vision_backbone.featurizer.*``,
``vision_backbone.fused_featurizer.*``, ``projector.fc1/fc2/fc3.*``, ``language_model.*``).
The one rename: the reference stores timm's LayerScale ``gamma`` as ``scale_factor``
(``ls_apply_patch`` in modeling_prismatic.py), mapped here in both directions.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from libero_ivra.errors import UserError
from libero_ivra.policies import CHECKPOINT_FILES, hub
from libero_ivra.policies.meta_init import assign_tensors, check_materialised, check_untied, parameters_on_meta
from libero_ivra.policies.openvla.config import OpenVLAConfig
from libero_ivra.policies.openvla.modeling import OpenVLA
from libero_ivra.policies.openvla.processing import empty_token_id, has_tokenizer, load_tokenizer

HUB_PATTERNS = CHECKPOINT_FILES["openvla"]
_LAYERSCALE = re.compile(r"\.(ls[12])\.scale_factor$")
_GAMMA = re.compile(r"\.(ls[12])\.gamma$")


def from_official_key(key: str) -> str:
    """Checkpoint name -> module name (``ls1.scale_factor`` -> timm 1.x ``ls1.gamma``)."""
    return _LAYERSCALE.sub(r".\1.gamma", key)


def to_official_key(key: str) -> str:
    """Module name -> checkpoint name."""
    return _GAMMA.sub(r".\1.scale_factor", key)


def resolve_checkpoint(path_or_id: str | Path) -> tuple[Path, bool]:
    """A local checkpoint folder, and whether it was given as a local folder (not a hub id)."""
    checkpoint = hub.resolve(str(path_or_id), HUB_PATTERNS)
    return checkpoint.folder, checkpoint.local


def _read_json(path: Path) -> Any:
    if not path.is_file():
        raise UserError(f"checkpoint file missing: {path}")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise UserError(f"{path} is not valid JSON: {e}") from None


def load_config(folder: Path, local: bool = True) -> OpenVLAConfig:
    """``config.json``; norm stats from ``dataset_statistics.json`` when the folder is local.

    That is ``openvla_utils.py::get_vla``: it overrides ``norm_stats`` from the statistics file
    only for a local checkpoint directory; hub ids keep those in ``config.json``.
    """
    config = OpenVLAConfig.from_dict(_read_json(folder / "config.json"), source=str(folder / "config.json"))
    stats_file = folder / "dataset_statistics.json"
    if local and stats_file.is_file():
        config = dataclasses.replace(config, norm_stats=_read_json(stats_file))
    if not config.norm_stats:
        raise UserError(f"checkpoint {folder} has no action statistics (norm_stats / dataset_statistics.json)")
    return config


def weight_files(folder: Path) -> list[Path]:
    """The safetensors shards, from ``model.safetensors.index.json`` or ``model.safetensors``."""
    index = folder / "model.safetensors.index.json"
    if index.is_file():
        shards = sorted(set(_read_json(index).get("weight_map", {}).values()))
        missing = [s for s in shards if not (folder / s).is_file()]
        if not shards or missing:
            raise UserError(f"checkpoint {folder}: weight shard missing: {missing[0] if missing else '(empty index)'}")
        return [folder / s for s in shards]
    single = folder / "model.safetensors"
    if not single.is_file():
        raise UserError(f"checkpoint {folder} has no model.safetensors or model.safetensors.index.json")
    return [single]


def load_weights(model: OpenVLA, files: list[Path], device: str | torch.device) -> None:
    """Put official-named tensors in place in ``model`` (built with parameters on the meta device).

    Every parameter must be present and shapes must match; each tensor is cast to the dtype the
    model was built in and moved to ``device``.
    """
    expected = {to_official_key(k): v for k, v in model.state_dict().items()}
    seen: set[str] = set()
    for file in files:
        try:
            tensors = load_file(str(file))
        except (SafetensorError, OSError) as e:
            raise UserError(f"could not read {file}: {e}") from None
        for key, tensor in tensors.items():
            if key not in expected:
                raise UserError(f"{file.name}: unexpected tensor {key!r}; not an OpenVLA checkpoint of this layout")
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
    check_materialised(model)


def save_weights(model: OpenVLA, path: Path) -> None:
    """Write ``model`` as one safetensors file with the official key names."""
    save_file({to_official_key(k): v.contiguous() for k, v in model.state_dict().items()}, str(path))


@contextlib.contextmanager
def default_dtype(dtype: torch.dtype) -> Iterator[None]:
    previous = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        yield
    finally:
        torch.set_default_dtype(previous)


def load_openvla(
    path_or_id: str | Path,
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float32,
    attn_implementation: str = "sdpa",
) -> OpenVLA:
    """Resolve a checkpoint (folder or hub id) and load it; see ``load_from_folder``."""
    folder, local = resolve_checkpoint(path_or_id)
    return load_from_folder(folder, load_config(folder, local), device, dtype, attn_implementation)


def load_from_folder(
    folder: Path,
    config: OpenVLAConfig,
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float32,
    attn_implementation: str = "sdpa",
) -> OpenVLA:
    """Build the model for ``config`` and load the folder's weights, in ``dtype`` on ``device``.

    The modules are created directly in ``dtype`` (as ``from_pretrained(torch_dtype=...)`` does),
    so buffers computed in float32, such as the rotary inverse frequencies, stay float32. The
    parameters are created on the meta device and the checkpoint's tensors put in their place
    (``meta_init``): no random initialisation; the buffers are built on ``device`` as usual.
    """
    files = weight_files(folder)
    with torch.device(device), default_dtype(dtype), parameters_on_meta():
        model = OpenVLA(config, attn_implementation=attn_implementation)
    check_untied(model)
    load_weights(model, files, device)
    if has_tokenizer(folder):
        model.empty_token_id = empty_token_id(load_tokenizer(folder))
    model.checkpoint_dir = folder
    return model.eval().requires_grad_(False)
