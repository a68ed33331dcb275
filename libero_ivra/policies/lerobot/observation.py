"""LeRobot's LIBERO observation path, from the simulator's arrays to the policy's tensors.

``preprocess_observation`` (``lerobot@v0.4.4:src/lerobot/envs/utils.py:59-101``): each camera
uint8 HWC -> contiguous float32 CHW / 255; the robot state stays float64. Then the env processor
``LiberoProcessorStep`` (``processor/env_processor.py:49-153``): every image flipped on H and W
(180 degrees), and the state ``cat(eef_pos, axis_angle(eef_quat), gripper_qpos).float()``: the
quaternion is (x, y, z, w), the axis-angle is computed in float32 with ``w`` clamped to [-1, 1]
and no sign fix (the angle may exceed pi), zero where ``sqrt(1 - w^2) <= 1e-10``; position and
gripper go from float64 to float32 once, in the final ``.float()``.
"""

from __future__ import annotations

import numpy as np
import torch

#: robosuite observations the state is built from, in order (LiberoEnv._format_raw_obs).
STATE_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
STATE_DIM = 8


def image_tensor(frames: np.ndarray) -> torch.Tensor:
    """``[B, H, W, 3]`` uint8 -> contiguous ``[B, 3, H, W]`` float32 in [0, 1] (``preprocess_observation``).

    No flip here: the LeRobot protocol sets ``rotate_180 = true``, so the environment layer hands
    over frames already turned as ``LiberoProcessorStep`` turns them (``flip_180`` is that step,
    for raw renders). Flipping uint8 before the division gives the same values as after it.
    """
    x = torch.from_numpy(np.ascontiguousarray(frames))
    if x.dtype != torch.uint8 or x.dim() != 4 or x.shape[-1] != 3:
        raise ValueError(f"frames must be uint8 [B, H, W, 3], got {x.dtype} {tuple(x.shape)}")
    x = x.permute(0, 3, 1, 2).contiguous().to(torch.float32)
    x /= 255
    return x


def flip_180(images: torch.Tensor) -> torch.Tensor:
    """``LiberoProcessorStep``'s turn of ``[B, C, H, W]`` images: ``torch.flip`` over H and W."""
    return torch.flip(images, dims=[2, 3])


def quat_to_axis_angle(quat: torch.Tensor) -> torch.Tensor:
    """``[B, 4]`` quaternions (x, y, z, w) -> ``[B, 3]`` axis-angle, float32 (``_quat2axisangle``)."""
    quat = quat.to(torch.float32)
    w = quat[:, 3].clamp(-1.0, 1.0)
    den = torch.sqrt(torch.clamp(1.0 - w * w, min=0.0))
    result = torch.zeros((quat.shape[0], 3), device=quat.device)
    mask = den > 1e-10
    if mask.any():
        angle = 2.0 * torch.acos(w[mask])
        result[mask] = quat[mask, :3] / den[mask].unsqueeze(1) * angle.unsqueeze(1)
    return result


def libero_state(eef_pos: np.ndarray, eef_quat: np.ndarray, gripper_qpos: np.ndarray) -> torch.Tensor:
    """The 8-D LIBERO state ``[B, 8]`` float32 from float64 robot observations ``[B, 3]``, ``[B, 4]``, ``[B, 2]``."""
    pos = torch.from_numpy(np.asarray(eef_pos, dtype=np.float64))
    grip = torch.from_numpy(np.asarray(gripper_qpos, dtype=np.float64))
    axis_angle = quat_to_axis_angle(torch.from_numpy(np.asarray(eef_quat, dtype=np.float64)))
    return torch.cat((pos, axis_angle, grip), dim=-1).float()
