"""openpi's LIBERO client side: the observation ``examples/libero/main.py`` sends a served policy.

openpi ``examples/libero/main.py`` and ``packages/openpi-client/src/openpi_client/image_tools.py``
(reference/serving.md, LIBERO client loop): both 256x256 renders turned 180 degrees (the
environment layer does that, the preset's ``rotate_180``), then ``resize_with_pad`` to 224 (PIL
bilinear, zero padding, centred: a copy of ``tf.image.resize_with_pad``) and ``convert_to_uint8``;
the state ``[eef_pos, quat2axisangle(eef_quat), gripper_qpos]``; the task's language as ``prompt``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
from PIL import Image

from libero_ivra.serving.protocol import LIBERO_STATE_KEYS, OPENPI_IMAGE, OPENPI_PROMPT, OPENPI_STATE, OPENPI_WRIST

__all__ = ["LIBERO_STATE_KEYS", "observation", "quat2axisangle", "resize_with_pad"]


def resize_with_pad(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """``image_tools.resize_with_pad`` for one HxWx3 uint8 image: PIL bilinear to fit, zero padding centred."""
    if image.shape[:2] == (height, width):
        return image
    pil = Image.fromarray(image)
    ratio = max(pil.width / width, pil.height / height)
    resized_h, resized_w = int(pil.height / ratio), int(pil.width / ratio)
    resized = pil.resize((resized_w, resized_h), resample=Image.BILINEAR)
    canvas = Image.new(resized.mode, (width, height), 0)
    canvas.paste(resized, (max(0, int((width - resized_w) / 2)), max(0, int((height - resized_h) / 2))))
    return np.asarray(canvas)


def quat2axisangle(quat: np.ndarray) -> np.ndarray:
    """``_quat2axisangle`` of examples/libero/main.py (robosuite's): (x, y, z, w) -> axis-angle, w clipped."""
    w = min(1.0, max(-1.0, float(quat[3])))
    den = math.sqrt(1.0 - w * w)
    if math.isclose(den, 0.0):
        return np.zeros(3)
    return np.asarray(quat[:3], dtype=np.float64) * 2.0 * math.acos(w) / den


def observation(frames: Mapping[str, np.ndarray], instruction: str, cameras: tuple[str, str], size: int) -> dict:
    """The request openpi's LIBERO client sends for one step."""
    agent, wrist = cameras
    return {
        OPENPI_IMAGE: resize_with_pad(np.asarray(frames[agent], dtype=np.uint8), size, size),
        OPENPI_WRIST: resize_with_pad(np.asarray(frames[wrist], dtype=np.uint8), size, size),
        OPENPI_STATE: np.concatenate([frames["robot0_eef_pos"], quat2axisangle(frames["robot0_eef_quat"]),
                                      frames["robot0_gripper_qpos"]]).astype(np.float64),
        OPENPI_PROMPT: instruction,
    }
