"""X-VLA's inputs to the affinity figure: the agent view at the model's input, the DaViT patch
features IVRA uses, and the BART encoder's agent-view patch tokens at the IVRA layer with IVRA
off and on. The wrist view never passes the encoder, so it has no figure."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np
import torch

from libero_ivra.affinity import AffinityView, capture_block, ivra_layer
from libero_ivra.policies.xvla.modeling import AGENT_PATCH_START
from libero_ivra.policies.xvla.policy import XVLAPolicy
from libero_ivra.policies.xvla.processing import IMAGENET_MEAN, IMAGENET_STD
from libero_ivra.presets import IVRAConfig


@torch.inference_mode()
def affinity_views(policy: XVLAPolicy, frames: Mapping[str, np.ndarray], instruction: str,
                   ivra: IVRAConfig) -> list[AffinityView]:
    model = policy.model
    restore = policy.ivra
    batch = policy.inputs([frames], [instruction])
    layers = model.vlm.encoder.layers
    index, at_input = ivra_layer(ivra, len(layers))
    _, patches = model.image_features(batch.pixel_values, batch.image_mask, capture=ivra.source or "davit_keys")
    rows, cols = model.grid(*batch.pixel_values.shape[-2:])
    if rows != cols:
        raise ValueError(f"the affinity figure needs a square DaViT grid, got {rows} x {cols}")
    n = rows * cols
    tokens = {}
    try:
        for enabled in (False, True):
            policy.configure_ivra(dataclasses.replace(ivra, enabled=enabled))
            with capture_block(layers, index, at_input) as captured:
                model.encode(batch.pixel_values, batch.image_mask, batch.input_ids)
            tokens[enabled] = captured[0][0][AGENT_PATCH_START: AGENT_PATCH_START + n].float().cpu().numpy()
    finally:
        policy.configure_ivra(restore)
    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
    shown = ((batch.pixel_values[0, 0].float().cpu() * std + mean).clamp(0, 1) * 255).round().to(torch.uint8)
    camera = policy.loaded.processor.cameras[0]
    return [AffinityView(camera, shown.permute(1, 2, 0).numpy(), rows, patches[0].float().cpu().numpy(),
                         tokens[False], tokens[True])]
