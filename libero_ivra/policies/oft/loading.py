"""Loading released OpenVLA-OFT checkpoints (a folder, or the hub snapshot of an id).

A released folder holds (moojink/openvla-oft ``experiments/robot/openvla_utils.py``):

- ``config.json`` and the safetensors shards of the Prismatic network (``prismatic.loading``);
- ``dataset_statistics.json``, which replaces ``config.json``'s ``norm_stats`` (``_load_dataset_stats``,
  for hub ids and local folders alike): per suite key (``libero_goal_no_noops``, ...; the
  combined checkpoint holds one per suite) the action and proprio statistics;
- ``preprocessor_config.json``, whose bf16-rounded DINOv2 mean and std the reference normalises with;
- the tokenizer (the policy's prompts need it);
- ``action_head--<step>_checkpoint.pt`` and ``proprio_projector--<step>_checkpoint.pt``: state dicts of
  the DDP-wrapped heads (keys prefixed ``module.``), read with ``torch.load(weights_only=True)``;
  the reference picks the one file whose name holds the component's name and "checkpoint"
  (``find_checkpoint_file``).

Every piece is built with its parameters on the meta device and the checkpoint's tensors put
in their place; any file missing or wrong is a one-line ``UserError``.
"""

from __future__ import annotations

import pickle
import re
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn

from libero_ivra.errors import UserError, shorten
from libero_ivra import hub
from libero_ivra.kinds import CHECKPOINT_FILES
from libero_ivra.policies.meta_init import assign_tensors, check_materialised
from libero_ivra.policies.oft.modeling import OpenVLAOFT
from libero_ivra.policies.prismatic.loading import build_on_meta, load_weights, read_config, read_json, weight_files
from libero_ivra.policies.prismatic.processing import PrismaticProcessor, empty_token_id, has_tokenizer, load_tokenizer

#: The heads shipped beside the weights: module attribute = the name their files carry.
HEADS = ("action_head", "proprio_projector")
#: What a checkpoint snapshot needs from the hub (no remote code); the heads are pickles, read weights-only.
HUB_PATTERNS = CHECKPOINT_FILES["oft"]
STATISTICS = "dataset_statistics.json"
PREPROCESSOR = "preprocessor_config.json"
_DDP_PREFIX = "module."


def load_statistics(folder: Path) -> dict:
    """``dataset_statistics.json``: ``{unnorm key: {"action": ..., "proprio": ...}}``."""
    if not (folder / STATISTICS).is_file():
        raise UserError(f"OpenVLA-OFT checkpoint {folder} has no {STATISTICS} (the action and proprio statistics)")
    statistics = read_json(folder / STATISTICS)
    if not isinstance(statistics, dict) or not statistics:
        raise UserError(f"{folder / STATISTICS} must hold an object with one entry per dataset")
    return statistics


def load_processor(folder: Path) -> PrismaticProcessor:
    """The tokenizer and the image processor of ``preprocessor_config.json`` (required: its
    normalisation constants are the ones the reference applies)."""
    if not (folder / PREPROCESSOR).is_file():
        raise UserError(f"OpenVLA-OFT checkpoint {folder} has no {PREPROCESSOR}")
    return PrismaticProcessor.from_pretrained(folder)


def head_file(folder: Path, head: str) -> Path:
    """The one file whose name holds ``head`` and "checkpoint" (``find_checkpoint_file``)."""
    found = sorted(p for p in folder.iterdir() if head in p.name and "checkpoint" in p.name and p.is_file())
    if len(found) != 1:
        listed = ", ".join(p.name for p in found) or "none"
        raise UserError(f"OpenVLA-OFT checkpoint {folder}: expected one {head}--<step>_checkpoint.pt, found {listed}")
    return found[0]


_ANSI = re.compile(r"\x1b\[[0-9;]*m")


def _load_failure(error: BaseException) -> str:
    """torch.load's failure in one plain line: its message is long, carries terminal escapes and,
    for a file holding more than tensors, advises loading it with ``weights_only=False``, which
    would run the pickle's code: that is never done here, so the line names what was refused."""
    lines = [line.strip() for line in _ANSI.sub("", str(error)).splitlines() if line.strip()]
    if not lines:
        return type(error).__name__
    if lines[0].startswith("Weights only load failed"):
        cause = [line for line in lines[1:] if "weights_only" not in line and not line.startswith("Check the documentation")]
        return "it holds objects other than tensors, which are never unpickled" + (f" ({shorten(cause[0], 120)})" if cause else "")
    return shorten(lines[0], 160)


def read_head(path: Path, module: nn.Module) -> dict[str, torch.Tensor]:
    """The state dict in ``path`` for ``module``: leading ``module.`` stripped, names and shapes checked."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError) as e:
        raise UserError(f"could not read {path.name}: {_load_failure(e)}") from None
    if not isinstance(state, Mapping) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise UserError(f"{path.name} does not hold a state dict of tensors")
    tensors = {(k[len(_DDP_PREFIX):] if k.startswith(_DDP_PREFIX) else k): v for k, v in state.items()}
    expected = module.state_dict()
    unexpected, missing = sorted(set(tensors) - set(expected)), sorted(set(expected) - set(tensors))
    if unexpected or missing:
        what = f"unexpected tensor {unexpected[0]!r}" if unexpected else f"lacks {len(missing)} tensors, e.g. {missing[0]}"
        raise UserError(f"{path.name}: {what}; not an OpenVLA-OFT {type(module).__name__} of this checkpoint")
    for key, tensor in tensors.items():
        if not tensor.is_floating_point():
            raise UserError(f"{path.name}: {key} holds {str(tensor.dtype).removeprefix('torch.')} values; an "
                            "OpenVLA-OFT head holds floating-point weights")
        if tuple(tensor.shape) != tuple(expected[key].shape):
            raise UserError(f"{path.name}: {key} has shape {list(tensor.shape)} but the config implies "
                            f"{list(expected[key].shape)}")
    return tensors


def load_oft(
    path_or_id: str | Path,
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float32,
    bidirectional: bool = True,
) -> OpenVLAOFT:
    """The model of a checkpoint (folder or hub id), in ``dtype`` on ``device``, heads included.

    bidirectional=False builds the causal variant (see ``modeling``), for comparisons only.
    """
    folder = hub.resolve(str(path_or_id), HUB_PATTERNS).folder
    config = read_config(folder)
    files = weight_files(folder)
    head_files = {head: head_file(folder, head) for head in HEADS}
    model = build_on_meta(lambda: OpenVLAOFT(config, bidirectional=bidirectional), device, dtype)
    heads = {head: read_head(path, getattr(model, head)) for head, path in head_files.items()}  # small: checked first
    load_weights(model, files, device)
    for head, tensors in heads.items():
        assign_tensors(getattr(model, head), tensors, device)
    check_materialised(model)
    if has_tokenizer(folder):  # the policy needs it (load_processor); the model alone takes 29871 without
        model.empty_token_id = empty_token_id(load_tokenizer(folder))
    return model.eval().requires_grad_(False)
