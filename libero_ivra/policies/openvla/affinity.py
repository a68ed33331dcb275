"""OpenVLA's inputs to the affinity figure: the 224 x 224 image the model sees, the vision
patch features IVRA uses (``ivra.source``, default DINOv2's second-to-last block) and the
LLM's 256 visual tokens at the IVRA layer with IVRA off and on."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np
import torch

from libero_ivra.affinity import AffinityView, capture_block, ivra_layer
from libero_ivra.presets import IVRAConfig
from libero_ivra.policies.openvla.policy import OpenVLAPolicy
from libero_ivra.policies.prismatic.observation import libero_preprocess


@torch.no_grad()
def affinity_views(policy: OpenVLAPolicy, frames: Mapping[str, np.ndarray], instruction: str,
                   ivra: IVRAConfig) -> list[AffinityView]:
    """One view (agentview). Leaves the model without IVRA afterwards."""
    model = policy.model
    camera = policy.cameras[0]
    image = libero_preprocess(frames[camera], crop=policy.center_crop)
    pixel_values = policy.processor.pixel_values([image])
    (input_ids,) = policy.processor.input_ids([instruction])
    backbone, block = model.vision_backbone.resolve_source(ivra.source or "dino:-2")
    _, tapped = model.embed_images(pixel_values, {backbone: block})
    layers = model.language_model.model.layers
    index, at_input = ivra_layer(ivra, len(layers))
    n = model.vision_backbone.num_patches
    grid = int(round(n**0.5))
    tokens = {}
    try:
        for enabled in (False, True):
            model.configure_ivra(dataclasses.replace(ivra, enabled=enabled))
            with capture_block(layers, index, at_input) as captured:
                model([input_ids], pixel_values)
            tokens[enabled] = captured[0][0, 1 : 1 + n].numpy()  # one unpadded prompt: patches right after BOS
    finally:
        model.configure_ivra(None)
    return [AffinityView(camera, image, grid, tapped[backbone][0, 0].float().cpu().numpy(), tokens[False], tokens[True])]
