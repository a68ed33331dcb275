"""OpenVLA-OFT's inputs to the affinity figure: one view per camera (third-person, wrist), see
``prismatic.affinity``. The affinity is per view (docs/oft.md), so each view's maps stand on their own."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from libero_ivra.affinity import AffinityView
from libero_ivra.presets import IVRAConfig
from libero_ivra.policies.oft.policy import OFTPolicy
from libero_ivra.policies.prismatic.affinity import prismatic_views


def affinity_views(policy: OFTPolicy, frames: Mapping[str, np.ndarray], instruction: str,
                   ivra: IVRAConfig) -> list[AffinityView]:
    """Two views, in the protocol's camera order. Leaves the model without IVRA afterwards."""
    pixel_values, proprio = policy.pixel_values([frames]), policy.proprio([frames])
    input_ids = policy.input_ids(instruction)
    return prismatic_views(policy.model, policy.cameras, policy.images(frames), pixel_values, ivra,
                           lambda: policy.model([input_ids], pixel_values, proprio))
