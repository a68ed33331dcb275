"""``resize_with_pad`` as LeRobot's policies use it (``lerobot@v0.4.4:src/lerobot/policies/
smolvla/modeling_smolvla.py:135-154``, ``pi05/modeling_pi05.py`` ``resize_with_pad_torch``).

Bilinear, ``align_corners=False``, no antialias, aspect ratio kept (``ratio = max(w / W, h / H)``,
sizes truncated by ``int``), padded with ``pad_value``. Where the padding goes is a per-model fact
(``PLACEMENTS``): SmolVLA pads on the left and top; π0.5 (openpi's function) splits it, ``divmod(pad,
2)``, the odd row or column going below or right (a 240x320 frame to 224: 168x224, 28 rows above
and 28 below). The callers differ in ``pad_value`` and when they resize too: SmolVLA pads with 0
before ``2x - 1`` (pads become -1); π0.5 pads with -1 before ``2x - 1`` (pads become -3) and
resizes only when the size differs.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


#: Where the padding goes: all at the top and left (SmolVLA), or split around the image (π0.5).
PLACEMENTS = ("top_left", "centre")


def resize_with_pad(img: torch.Tensor, width: int, height: int, pad_value: float,
                    placement: str = "top_left") -> torch.Tensor:
    """``[B, C, h, w]`` -> ``[B, C, height, width]``: resized to fit, padded as ``placement`` says."""
    if placement not in PLACEMENTS:
        raise ValueError(f"placement must be one of {PLACEMENTS}, got {placement!r}")
    if img.dim() != 4:
        raise ValueError(f"(b, c, h, w) expected, got shape {tuple(img.shape)}")
    cur_height, cur_width = img.shape[2:]
    ratio = max(cur_width / width, cur_height / height)
    resized_height, resized_width = int(cur_height / ratio), int(cur_width / ratio)
    resized = F.interpolate(img, size=(resized_height, resized_width), mode="bilinear", align_corners=False)
    pad_height, pad_width = max(0, int(height - resized_height)), max(0, int(width - resized_width))
    if placement == "top_left":
        return F.pad(resized, (pad_width, 0, pad_height, 0), value=pad_value)
    top, left = pad_height // 2, pad_width // 2
    return F.pad(resized, (left, pad_width - left, top, pad_height - top), value=pad_value)
