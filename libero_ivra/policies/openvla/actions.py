"""Action de-tokenization and un-normalization, as OpenVLA does it.

References: openvla/openvla ``prismatic/vla/action_tokenizer.py`` (bins) and
``prismatic/extern/hf/modeling_prismatic.py::OpenVLAForActionPrediction.predict_action``
(un-normalization), ``experiments/robot/libero/run_libero_eval.py`` (unnorm_key fallback),
``experiments/robot/robot_utils.py`` (gripper post-processing).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from libero_ivra.errors import UserError, shorten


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


def check_bounds(stats: Any, n: int, what: str) -> None:
    """BOUNDS_Q99 statistics as loaded: ``q01`` and ``q99`` lists of ``n`` finite numbers, an optional
    ``mask`` of ``n`` booleans. Checked at load, so a bad file stops the command before any episode
    (a NaN bound would send NaN actions to the simulator; a string one fail every step)."""
    if not isinstance(stats, Mapping):
        raise UserError(f"{what} must be an object with q01 and q99")
    for field in ("q01", "q99", *(("mask",) if "mask" in stats else ())):
        values = stats.get(field)
        if not isinstance(values, list) or len(values) != n:
            raise UserError(f"{what}: {field} must list {n} values, got {shorten(repr(values))}")
        for i, v in enumerate(values):
            if field == "mask":
                if not isinstance(v, bool):
                    raise UserError(f"{what}: mask[{i}] must be true or false, got {shorten(repr(v))}")
            elif isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise UserError(f"{what}: {field}[{i}] must be a finite number, got {shorten(repr(v))}")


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
