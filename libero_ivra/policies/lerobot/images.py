"""``resize_with_pad`` as LeRobot's policies use it (``lerobot@v0.4.4:src/lerobot/policies/
smolvla/modeling_smolvla.py:135-154``; π0.5 has the same function).

Bilinear, ``align_corners=False``, no antialias, aspect ratio kept (``ratio = max(w / W, h / H)``,
sizes truncated by ``int``), padding on the left and top with ``pad_value``. The callers differ
in ``pad_value`` and when they resize: SmolVLA pads with 0 before ``2x - 1`` (pads become -1);
π0.5 pads with -1 before ``2x - 1`` (pads become -3) and resizes only when the size differs.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def resize_with_pad(img: torch.Tensor, width: int, height: int, pad_value: float) -> torch.Tensor:
    """``[B, C, h, w]`` -> ``[B, C, height, width]``: resized to fit, padded at the top and left."""
    if img.dim() != 4:
        raise ValueError(f"(b, c, h, w) expected, got shape {tuple(img.shape)}")
    cur_height, cur_width = img.shape[2:]
    ratio = max(cur_width / width, cur_height / height)
    resized_height, resized_width = int(cur_height / ratio), int(cur_width / ratio)
    resized = F.interpolate(img, size=(resized_height, resized_width), mode="bilinear", align_corners=False)
    pad_height, pad_width = max(0, int(height - resized_height)), max(0, int(width - resized_width))
    return F.pad(resized, (pad_width, 0, pad_height, 0), value=pad_value)
