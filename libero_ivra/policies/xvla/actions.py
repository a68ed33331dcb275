"""X-VLA's ee6d action space and its conversion to LIBERO's 7-D absolute action.

Model side (``action_hub.py:113-172``): 20 dims, per arm xyz, rot6d, gripper (arm 1: 0-2, 3-8, 9;
arm 2: 10-12, 13-18, 19). ``preprocess`` zeroes the gripper dims of x_t and of the proprio before
every transformer call; ``postprocess`` puts a sigmoid on them.

Env side (``processor_xvla.py:489-521``, ``utils.py:6-109``), in numpy float32 as the reference
computes it: ``[xyz, axis_angle(rot6d), gripper]``. The rot6d is Gram-Schmidt'ed into a matrix whose
**columns** are b1, b2, b3 = b1 x b2 (the convention of the state's first two columns), then
robosuite's ``mat2quat`` (the largest eigenvector of the symmetric K matrix / 3, w >= 0) and
``quat2axisangle``; the gripper is +1 where sigmoid > 0.5, else -1. Arm 2 is dropped.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from libero_ivra.policies.xvla.config import GRIPPER_DIMS

#: ``np.where(gripper > 0.5, 1.0, -1.0)`` on the sigmoid (processor_xvla.py:514-515), i.e. logit > 0.
GRIPPER_THRESHOLD = 0.5


def preprocess(proprio: torch.Tensor, x_t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Copies of ``proprio [B, P]`` and ``x_t [B, T, 20]`` with the gripper dims zeroed."""
    proprio, x_t = proprio.clone(), x_t.clone()
    dims = [d for d in GRIPPER_DIMS if d < proprio.shape[-1]]
    proprio[..., dims] = 0.0
    x_t[..., list(GRIPPER_DIMS)] = 0.0
    return proprio, x_t


def postprocess(action: torch.Tensor) -> torch.Tensor:
    """The chunk with a sigmoid on the gripper dims."""
    out = action.clone()
    out[..., list(GRIPPER_DIMS)] = torch.sigmoid(out[..., list(GRIPPER_DIMS)])
    return out


def mat2quat(rmat: np.ndarray) -> np.ndarray:
    """robosuite's ``mat2quat`` in float32: (x, y, z, w) with w >= 0 (``utils.py:6-47``)."""
    m = np.asarray(rmat).astype(np.float32)[:3, :3]
    zero = np.float32(0.0)
    k = np.array([
        [m[0, 0] - m[1, 1] - m[2, 2], zero, zero, zero],
        [m[0, 1] + m[1, 0], m[1, 1] - m[0, 0] - m[2, 2], zero, zero],
        [m[0, 2] + m[2, 0], m[1, 2] + m[2, 1], m[2, 2] - m[0, 0] - m[1, 1], zero],
        [m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1], m[0, 0] + m[1, 1] + m[2, 2]],
    ])
    k /= 3.0
    w, v = np.linalg.eigh(k)
    q = v[np.array([3, 0, 1, 2]), np.argmax(w)]
    if q[0] < 0.0:
        np.negative(q, q)
    return q[np.array([1, 2, 3, 0])]


def quat2axisangle(quat: np.ndarray) -> np.ndarray:
    """robosuite's ``quat2axisangle``: w clamped to [-1, 1], zero where ``sqrt(1 - w^2)`` is close to 0."""
    quat = quat.copy()
    quat[3] = min(max(quat[3], -1.0), 1.0)
    den = np.sqrt(1.0 - quat[3] * quat[3])
    if math.isclose(den, 0.0):
        return np.zeros(3)
    return (quat[:3] * 2.0 * math.acos(quat[3])) / den


def rot6d_to_matrix(r6d: np.ndarray) -> np.ndarray:
    """``[N, 6]`` -> ``[N, 3, 3]`` with columns b1, b2, b3 (``rotate6d_to_axis_angle``, utils.py:72-96)."""
    a1, a2 = r6d[:, 0:3], r6d[:, 3:6]
    b1 = a1 / (np.linalg.norm(a1, axis=-1, keepdims=True) + 1e-6)
    b2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = b2 / (np.linalg.norm(b2, axis=-1, keepdims=True) + 1e-6)
    return np.stack([b1, b2, np.cross(b1, b2, axis=-1)], axis=-1)


def rot6d_to_axis_angle(r6d: np.ndarray) -> np.ndarray:
    """``[N, 6]`` -> ``[N, 3]`` axis-angle."""
    return np.stack([quat2axisangle(mat2quat(m)) for m in rot6d_to_matrix(r6d)], axis=0)


def env_actions(chunk: np.ndarray) -> np.ndarray:
    """``[N, 20]`` model actions (after the sigmoid) -> ``[N, 7]`` float32 env actions."""
    a = np.asarray(chunk, dtype=np.float32)
    out = np.concatenate([a[:, :3], rot6d_to_axis_angle(a[:, 3:9]), a[:, 9:10]], axis=-1)
    out[:, -1] = np.where(out[:, -1] > GRIPPER_THRESHOLD, 1.0, -1.0)
    return out.astype(np.float32)
