"""OpenVLA-OFT's LIBERO numbers around the model: the 8-D proprio, its normalisation, and the
un-normalisation of the action chunk.

References (moojink/openvla-oft at 213c5ff): ``experiments/robot/libero/run_libero_eval.py``
``prepare_observation`` (proprio), ``experiments/robot/libero/libero_utils.py``
``quat2axisangle`` (robosuite's), ``experiments/robot/openvla_utils.py`` ``normalize_proprio``,
``prismatic/extern/hf/modeling_prismatic.py`` ``_unnormalize_actions``; BOUNDS_Q99 in
``prismatic/vla/constants.py``. The gripper post-processing and the unnorm-key fallback are
OpenVLA's (``policies.openvla.actions``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from libero_ivra.errors import UserError
from libero_ivra.policies.openvla.actions import check_bounds

#: The robosuite observations the proprio is made of, in order (run_libero_eval.py).
PROPRIO_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
PROPRIO_DIM = 8
ACTION_DIM = 7
#: Both normalisations add this to q99 - q01 (OpenVLA's un-normalisation does not).
BOUNDS_EPS = 1e-8


def quat2axisangle(quat: np.ndarray) -> np.ndarray:
    """Axis-angle of an ``(x, y, z, w)`` quaternion, with robosuite's numerics (transform_utils.py).

    The angle is ``2 acos(w)``, so it lies in [0, 2 pi] (no wrap to [-pi, pi]); w is clipped to
    [-1, 1] first, and a quaternion whose ``sqrt(1 - w^2)`` is exactly 0 gives zeros.
    """
    q = np.asarray(quat, dtype=np.float64)
    w = min(max(float(q[3]), -1.0), 1.0)
    den = np.sqrt(1.0 - w * w)
    if math.isclose(den, 0.0):
        return np.zeros(3)
    return (q[:3] * 2.0 * math.acos(w)) / den


def proprio_state(observation: Mapping[str, np.ndarray]) -> np.ndarray:
    """``concat(eef_pos, quat2axisangle(eef_quat), gripper_qpos)``: the eval's 8-D ``state``."""
    missing = [k for k in PROPRIO_KEYS if k not in observation]
    if missing:
        raise KeyError(f"OpenVLA-OFT needs the robot state {', '.join(missing)} with the frames")
    return np.concatenate([
        np.asarray(observation["robot0_eef_pos"], dtype=np.float64),
        quat2axisangle(observation["robot0_eef_quat"]),
        np.asarray(observation["robot0_gripper_qpos"], dtype=np.float64),
    ])


def _bounds(stats: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mask, q99, q01); the mask defaults to every dimension (the proprio statistics have none)."""
    low, high = np.array(stats["q01"]), np.array(stats["q99"])
    mask = stats.get("mask", np.ones_like(stats["q01"], dtype=bool))
    return mask, high, low


def normalize_proprio(state: np.ndarray, stats: Mapping[str, Any]) -> np.ndarray:
    """BOUNDS_Q99: ``clip(2 (x - q01) / (q99 - q01 + 1e-8) - 1, -1, 1)`` (float64)."""
    mask, high, low = _bounds(stats)
    return np.clip(np.where(mask, 2 * (state - low) / (high - low + BOUNDS_EPS) - 1, state), a_min=-1.0, a_max=1.0)


def unnormalize_actions(normalized: np.ndarray, stats: Mapping[str, Any]) -> np.ndarray:
    """BOUNDS_Q99 inverse on the masked dimensions, ``0.5 (a + 1) (q99 - q01 + 1e-8) + q01``; the
    gripper (unmasked) is returned as the head gave it.

    ``normalized`` is the head output as the reference hands it over (float32): ``a + 1`` and
    the factor 0.5 are then float32 operations, as there, and the rest float64.
    """
    mask, high, low = _bounds(stats)
    return np.where(mask, 0.5 * (normalized + 1) * (high - low + BOUNDS_EPS) + low, normalized)


def suite_statistics(statistics: Mapping[str, Any], key: str) -> tuple[dict, dict]:
    """The action and proprio statistics of ``statistics[key]``, checked to fit LIBERO (7 and 8 values)."""
    entry = statistics[key]
    what = f"dataset_statistics.json: {key}"
    if not isinstance(entry, Mapping):
        raise UserError(f"{what} must be an object with action and proprio statistics")
    check_bounds(entry.get("action"), ACTION_DIM, f"{what} action")
    check_bounds(entry.get("proprio"), PROPRIO_DIM, f"{what} proprio")
    return dict(entry["action"]), dict(entry["proprio"])
