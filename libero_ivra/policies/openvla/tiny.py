"""A small random OpenVLA checkpoint in the official layout, for tests and the plumbing demo.

The files are those of a released LIBERO checkpoint (config.json, model.safetensors with the
official key names, dataset_statistics.json, generation_config.json, preprocessor_config.json,
a tokenizer) at the tiny widths of ``prismatic.tiny``. Its weights are random: actions are
meaningless.
"""

from __future__ import annotations

from pathlib import Path

import torch

from libero_ivra.policies.openvla.modeling import OpenVLA
from libero_ivra.policies.prismatic.loading import save_weights
from libero_ivra.policies.prismatic.tiny import (
    LIBERO_SUITES, TINY_ACTION_STATS, random_tiny, tiny_config_dict, write_support_files,
)

_ACTION_TOKENS = slice(31744, 32000)


def make_tiny_checkpoint(directory: str | Path, seed: int = 0) -> Path:
    """Write a random tiny OpenVLA checkpoint to ``directory`` (created if needed) and return it."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    stats = {"action": TINY_ACTION_STATS, "num_trajectories": 1, "num_transitions": 1}
    norm_stats = {key: stats for key in LIBERO_SUITES}
    config = tiny_config_dict(norm_stats)
    model, generator = random_tiny(OpenVLA, config, seed)
    with torch.no_grad():  # greedy decoding lands on action tokens
        head = model.language_model.lm_head.weight
        head[_ACTION_TOKENS] += torch.randn(head[_ACTION_TOKENS].shape, generator=generator) * 0.6
    save_weights(model, out / "model.safetensors")
    write_support_files(out, config, norm_stats)
    return out
