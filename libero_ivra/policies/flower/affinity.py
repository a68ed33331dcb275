"""FLOWER's inputs to the affinity figure: per view, the frame at the model's input size, the
DaViT patch features IVRA uses, and the encoder's visual tokens with IVRA off and on."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np
import torch
import torchvision.transforms.functional as TF

from libero_ivra.affinity import AffinityView, capture_block, ivra_layer
from libero_ivra.presets import IVRAConfig
from libero_ivra.policies.flower.modeling import visual_patch_starts
from libero_ivra.policies.flower.policy import FLOWERPolicy


@torch.no_grad()
def affinity_views(policy: FLOWERPolicy, frames: Mapping[str, np.ndarray], instruction: str,
                   ivra: IVRAConfig) -> list[AffinityView]:
    model = policy.model
    restore = model.ivra
    images = policy.images([frames])  # [1, V, H, W, 3] uint8
    pixels = model.preprocess(images.to(policy.device))
    ids, mask = policy.tokenize([instruction])
    ids, mask = ids.to(policy.device), mask.to(policy.device)
    views = images.shape[1]
    g = model.grid()
    starts = visual_patch_starts(g, views)
    _, patches = model.image_tokens(pixels, capture=ivra.source or "davit_keys")
    index, at_input = ivra_layer(ivra, len(model.vlm.encoder.layers))
    tokens = {}
    try:
        for enabled in (False, True):
            model.configure_ivra(dataclasses.replace(ivra, enabled=enabled))
            with capture_block(model.vlm.encoder.layers, index, at_input) as captured:
                model.encode_observations(pixels, ids, mask)
            tokens[enabled] = captured[0][0]
    finally:
        model.configure_ivra(restore)
    size = model.config.transform.size
    shown = TF.resize(images[0].permute(0, 3, 1, 2), [size], antialias=True).permute(0, 2, 3, 1).numpy()
    return [
        AffinityView(cam, shown[v], g, patches[0, v].float().cpu().numpy(),
                     tokens[False][starts[v]: starts[v] + g * g].numpy(),
                     tokens[True][starts[v]: starts[v] + g * g].numpy())
        for v, cam in enumerate(policy.cameras[:views])
    ]
