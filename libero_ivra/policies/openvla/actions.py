"""Action de-tokenization and un-normalization, as OpenVLA does it.

References: openvla/openvla ``prismatic/vla/action_tokenizer.py`` (bins) and
``prismatic/extern/hf/modeling_prismatic.py::OpenVLAForActionPrediction.predict_action``
(un-normalization), ``experiments/robot/libero/run_libero_eval.py`` (unnorm_key fallback),
``experiments/robot/robot_utils.py`` (gripper post-processing).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from libero_ivra.errors import UserError


def bin_centers(n_bins: int = 256) -> np.ndarray:
    """The 255 centres of ``n_bins`` equal bins over [-1, 1] (``np.linspace(-1, 1, n_bins)`` edges)."""
    edges = np.linspace(-1.0, 1.0, n_bins)
    return (edges[:-1] + edges[1:]) / 2.0


def tokens_to_normalized(tokens: np.ndarray, action_vocab_size: int, n_bins: int = 256) -> np.ndarray:
    """Token ids -> normalized actions in [-1, 1].

    Index ``clip(action_vocab_size - token - 1, 0, n_bins - 2)``: the 256 action tokens are the
    top ids of the un-padded vocab (31744..31999 for OpenVLA-7B); any other id lands on an edge bin.
    """
    centers = bin_centers(n_bins)
    idx = np.clip(action_vocab_size - np.asarray(tokens, dtype=np.int64) - 1, 0, centers.shape[0] - 1)
    return centers[idx]


def unnormalize(normalized: np.ndarray, action_stats: Mapping[str, Any]) -> np.ndarray:
    """BOUNDS_Q99 inverse on the masked dimensions; unmasked ones (the gripper) stay normalized."""
    q01 = np.asarray(action_stats["q01"], dtype=np.float64)
    q99 = np.asarray(action_stats["q99"], dtype=np.float64)
    mask = np.asarray(action_stats.get("mask", np.ones_like(q01, dtype=bool)), dtype=bool)
    return np.where(mask, 0.5 * (normalized + 1.0) * (q99 - q01) + q01, normalized)


def resolve_unnorm_key(norm_stats: Mapping[str, Any], key: str) -> str:
    """The statistics key for a suite: ``key`` itself, else ``key + "_no_noops"`` (run_libero_eval.py)."""
    if key in norm_stats:
        return key
    if f"{key}_no_noops" in norm_stats:
        return f"{key}_no_noops"
    known = ", ".join(sorted(norm_stats)) or "none"
    raise UserError(f"the checkpoint has no action statistics for {key!r}; known unnorm keys: {known}")


def postprocess_gripper(actions: np.ndarray) -> np.ndarray:
    """LIBERO gripper: ``sign(2g - 1)`` then invert, so -1 opens and +1 closes (robot_utils.py)."""
    out = np.array(actions, dtype=np.float64, copy=True)
    out[..., -1] = -np.sign(2.0 * out[..., -1] - 1.0)
    return out
