"""Loading released OpenVLA checkpoints: folder or hub id, config, statistics, weights.

The files and their names are Prismatic's (``prismatic.loading``); what is OpenVLA's own is
where the action statistics come from and the single ``model.safetensors`` holding everything.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from libero_ivra.errors import UserError
from libero_ivra import hub
from libero_ivra.kinds import CHECKPOINT_FILES
from libero_ivra.policies.meta_init import check_materialised
from libero_ivra.policies.openvla.modeling import OpenVLA
from libero_ivra.policies.prismatic.config import OpenVLAConfig
from libero_ivra.policies.prismatic.loading import build_on_meta, load_weights, read_config, read_json, weight_files
from libero_ivra.policies.prismatic.processing import empty_token_id, has_tokenizer, load_tokenizer

HUB_PATTERNS = CHECKPOINT_FILES["openvla"]


def resolve_checkpoint(path_or_id: str | Path) -> tuple[Path, bool]:
    """A local checkpoint folder, and whether it was given as a local folder (not a hub id)."""
    checkpoint = hub.resolve(str(path_or_id), HUB_PATTERNS)
    return checkpoint.folder, checkpoint.local


def load_config(folder: Path, local: bool = True) -> OpenVLAConfig:
    """``config.json``; norm stats from ``dataset_statistics.json`` when the folder is local.

    That is ``openvla_utils.py::get_vla``: it overrides ``norm_stats`` from the statistics file
    only for a local checkpoint directory; hub ids keep those in ``config.json``.
    """
    config = read_config(folder)
    stats_file = folder / "dataset_statistics.json"
    if local and stats_file.is_file():
        config = dataclasses.replace(config, norm_stats=read_json(stats_file))
    if not config.norm_stats:
        raise UserError(f"checkpoint {folder} has no action statistics (norm_stats / dataset_statistics.json)")
    return config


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
    """Build the model for ``config`` on the meta device and load the folder's weights, in
    ``dtype`` on ``device`` (``prismatic.loading.build_on_meta``)."""
    files = weight_files(folder)
    model = build_on_meta(lambda: OpenVLA(config, attn_implementation=attn_implementation), device, dtype)
    load_weights(model, files, device)
    check_materialised(model)
    if has_tokenizer(folder):
        model.empty_token_id = empty_token_id(load_tokenizer(folder))
    model.checkpoint_dir = folder
    return model.eval().requires_grad_(False)
