"""Block attention masks of LeRobot's flow-matching VLAs (``make_att_2d_masks``, big_vision's rule).

``att_markers[B, N]``: 1 where a new block starts (earlier tokens cannot see it), 0 where the
token joins the block before it. Token i sees token j when j is valid and
``cumsum(markers)[j] <= cumsum(markers)[i]``; padding (``pad_masks`` False) is seen by nobody
and sees nobody. SmolVLA: images and language 0, the state token 1, every action token 1
(causal actions); π0.5: prefix all 0, actions ``[1, 0, ..., 0]`` (one bidirectional block).
"""

from __future__ import annotations

import torch


def make_att_2d_masks(pad_masks: torch.Tensor, att_markers: torch.Tensor) -> torch.Tensor:
    """``[B, N]`` bool pad mask and ``[B, N]`` block markers -> ``[B, N, N]`` bool (row attends to column)."""
    if pad_masks.dim() != 2 or att_markers.dim() != 2:
        raise ValueError(f"masks must be [B, N], got {tuple(pad_masks.shape)} and {tuple(att_markers.shape)}")
    cumsum = torch.cumsum(att_markers.to(torch.int64), dim=1)
    att_2d = cumsum[:, None, :] <= cumsum[:, :, None]
    pad_2d = pad_masks[:, None, :] & pad_masks[:, :, None]
    return att_2d & pad_2d


def position_ids(pad_masks: torch.Tensor) -> torch.Tensor:
    """Positions that padding does not advance: ``cumsum(pad) - 1``."""
    return torch.cumsum(pad_masks.to(torch.int64), dim=1) - 1
