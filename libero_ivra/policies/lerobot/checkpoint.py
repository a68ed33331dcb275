"""LeRobot's checkpoint folder: ``config.json`` with its ``type``, ``model.safetensors`` under
LeRobot's own names, and the strict assignment of those tensors to a model built on the meta device.

LeRobot writes a policy with ``PreTrainedPolicy.save_pretrained`` (``lerobot@v0.4.4:
src/lerobot/policies/pretrained.py``): a draccus ``config.json`` whose ``type`` names the policy
(``smolvla``, ``pi05``), ``model.safetensors`` (``safetensors.torch.save_model``) and the two
processor pipelines (``processors.py``). LeRobot loads the weights with ``strict=False``
(pretrained.py:88), so a renamed key silently leaves random weights; here every weight the
model needs must be there, and an unknown one is refused too: either is one line and exit 2.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from torch import nn

from libero_ivra.errors import UserError
from libero_ivra.policies.meta_init import assign_tensors, check_materialised, check_untied

CONFIG = "config.json"
WEIGHTS = "model.safetensors"


def read_json(path: Path, what: str) -> Any:
    """A JSON file of a checkpoint; missing or invalid is one line."""
    if not path.is_file():
        raise UserError(f"{what} lacks {path.name} ({path.parent})")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise UserError(f"{path} is not valid JSON ({e}); download the checkpoint again") from None


def read_config(folder: Path, policy_type: str) -> dict[str, Any]:
    """``config.json`` of a LeRobot checkpoint whose ``type`` must be ``policy_type``."""
    config = read_json(folder / CONFIG, f"LeRobot checkpoint {folder}")
    if not isinstance(config, dict):
        raise UserError(f"{folder / CONFIG} is no JSON object")
    found = config.get("type")
    if found != policy_type:
        raise UserError(f"{folder} holds a LeRobot {found!r} policy, not {policy_type!r} (config.json 'type')")
    return config


def read_weights(folder: Path) -> dict[str, torch.Tensor]:
    """Every tensor of ``model.safetensors`` under its LeRobot name."""
    path = folder / WEIGHTS
    if not path.is_file():
        raise UserError(f"LeRobot checkpoint {folder} has no {WEIGHTS}")
    try:
        with safe_open(path, framework="pt") as f:
            return {k: f.get_tensor(k) for k in f.keys()}
    except SafetensorError as e:
        raise UserError(f"{path} is damaged or incomplete ({e}); download it again") from None


def weight_shapes(folder: Path) -> dict[str, tuple[int, ...]]:
    """The shapes of ``model.safetensors`` without reading the tensors."""
    path = folder / WEIGHTS
    if not path.is_file():
        raise UserError(f"LeRobot checkpoint {folder} has no {WEIGHTS}")
    try:
        with safe_open(path, framework="pt") as f:
            return {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    except SafetensorError as e:
        raise UserError(f"{path} is damaged or incomplete ({e}); download it again") from None


def _listed(names: list[str]) -> str:
    more = f" and {len(names) - 3} more" if len(names) > 3 else ""
    return ", ".join(names[:3]) + more


@dataclass(frozen=True)
class Assigned:
    """What a strict load did: the checkpoint keys it did not load on purpose (e.g. an unused ``lm_head``)."""

    ignored: tuple[str, ...]


def assign_strict(model: nn.Module, tensors: Mapping[str, torch.Tensor], *, prefix: str, where: str,
                  ignored: Iterable[str] = (), device: str | torch.device = "cpu") -> Assigned:
    """Put the checkpoint's tensors into ``model`` (built on the meta device), refusing any mismatch.

    ``tensors`` are named as in the checkpoint; ``prefix + module name`` is the checkpoint name of
    each of ``model``'s parameters and persistent buffers. ``ignored``: checkpoint names known to be
    unused by inference (loaded by nobody, never an error). Missing, unexpected and wrongly shaped
    tensors are a ``UserError`` naming the first three.
    """
    check_untied(model)
    own = model.state_dict(keep_vars=True)
    wanted = {prefix + k: k for k in own}
    skip = set(ignored)
    missing = sorted(n for n in wanted if n not in tensors)
    if missing:
        raise UserError(f"{where} lacks {len(missing)} weight(s) the model needs: {_listed(missing)}")
    unexpected = sorted(n for n in tensors if n not in wanted and n not in skip)
    if unexpected:
        raise UserError(f"{where} holds {len(unexpected)} weight(s) this model does not have: {_listed(unexpected)} "
                        "(another layout or a newer LeRobot?)")
    for name, key in wanted.items():
        if tuple(tensors[name].shape) != tuple(own[key].shape):
            raise UserError(f"{where}: {name} has shape {tuple(tensors[name].shape)}, the config implies "
                            f"{tuple(own[key].shape)}")
    assign_tensors(model, {key: tensors[name] for name, key in wanted.items()}, device)
    check_materialised(model)
    return Assigned(tuple(sorted(n for n in tensors if n in skip)))
