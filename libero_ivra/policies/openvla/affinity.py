"""OpenVLA's inputs to the affinity figure: one view (agentview), see ``prismatic.affinity``."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from libero_ivra.affinity import AffinityView
from libero_ivra.presets import IVRAConfig
from libero_ivra.policies.openvla.policy import OpenVLAPolicy
from libero_ivra.policies.prismatic.affinity import prismatic_views
from libero_ivra.policies.prismatic.observation import libero_preprocess


def affinity_views(policy: OpenVLAPolicy, frames: Mapping[str, np.ndarray], instruction: str,
                   ivra: IVRAConfig) -> list[AffinityView]:
    """One view (agentview). Leaves the model without IVRA afterwards."""
    camera = policy.cameras[0]
    image = libero_preprocess(frames[camera], crop=policy.center_crop)
    pixel_values = policy.processor.pixel_values([image])
    (input_ids,) = policy.processor.input_ids([instruction])
    return prismatic_views(policy.model, [camera], [image], pixel_values, ivra,
                           lambda: policy.model([input_ids], pixel_values))
