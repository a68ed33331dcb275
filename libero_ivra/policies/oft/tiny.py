"""A small random OpenVLA-OFT checkpoint in the released layout, for tests and the plumbing demo.

The files are those of a released LIBERO checkpoint: config.json, model.safetensors with the
official key names, dataset_statistics.json with a ``<suite>_no_noops`` entry (action and
proprio statistics) for each of the four suites, generation_config.json,
preprocessor_config.json, a tokenizer, and the two heads as DDP state dicts
(``action_head--<step>_checkpoint.pt``, ``proprio_projector--<step>_checkpoint.pt``, keys prefixed
``module.``), at the tiny widths of ``prismatic.tiny`` (32 LLM layers, so IVRA's layer 20
exists). Its weights are random: actions are meaningless.
"""

from __future__ import annotations

from pathlib import Path

import torch

from libero_ivra.policies.oft.loading import HEADS
from libero_ivra.policies.oft.modeling import OpenVLAOFT
from libero_ivra.policies.prismatic.loading import save_weights
from libero_ivra.policies.prismatic.tiny import (
    LIBERO_SUITES, TINY_ACTION_STATS, random_tiny, tiny_config_dict, write_support_files,
)

#: Placeholder proprio statistics (eef position, axis-angle, gripper qpos), the same for every suite.
TINY_PROPRIO_STATS = {
    "q01": [-0.3021, -0.2614, 0.8923, 1.9517, -1.5022, -0.6233, 0.0012, -0.04],
    "q99": [0.1318, 0.3105, 1.2811, 3.3012, 1.1034, 0.4817, 0.04, -0.0012],
}
#: The training step the released file names carry (the per-suite and combined ones differ); any will do.
TINY_STEP = 0


def make_tiny_checkpoint(directory: str | Path, seed: int = 0) -> Path:
    """Write a random tiny OpenVLA-OFT checkpoint to ``directory`` (created if needed) and return it."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    entry = {"action": TINY_ACTION_STATS, "proprio": TINY_PROPRIO_STATS, "num_trajectories": 1, "num_transitions": 1}
    statistics = {f"{suite}_no_noops": entry for suite in LIBERO_SUITES}
    config = tiny_config_dict(statistics)
    model, _ = random_tiny(OpenVLAOFT, config, seed)
    save_weights(model, out / "model.safetensors")
    for head in HEADS:
        state = {f"module.{k}": v.clone() for k, v in getattr(model, head).state_dict().items()}
        torch.save(state, out / f"{head}--{TINY_STEP}_checkpoint.pt")
    write_support_files(out, config, statistics)
    return out
