"""π0.5's inputs to the affinity figure: per camera, the model's 224 x 224 input image, SigLIP's last
hidden state (the patch features IVRA uses, 16 x 16 per camera) and the Gemma prefix's visual tokens
at the IVRA layer with IVRA off and on (prefix pass only; the flow steps do not change them)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np
import torch

from libero_ivra.affinity import AffinityView, capture_block, ivra_layer
from libero_ivra.policies.pi05.policy import Pi05Policy
from libero_ivra.presets import IVRAConfig


@torch.inference_mode()
def affinity_views(policy: Pi05Policy, frames: Mapping[str, np.ndarray], instruction: str,
                   ivra: IVRAConfig) -> list[AffinityView]:
    core = policy.model.model
    layers = core.vlm.language_model.layers
    restore = policy.ivra
    batch = policy.inputs([frames], [instruction])
    device = policy.device
    images, masks = batch.images.to(device), batch.image_masks.to(device)
    ids, mask = batch.tokens.to(device), batch.token_mask.to(device)
    index, at_input = ivra_layer(ivra, len(layers))
    n = core.config.shape.tokens_per_image
    grid = int(round(n ** 0.5))
    tokens = {}
    try:
        for enabled in (False, True):
            policy.configure_ivra(dataclasses.replace(ivra, enabled=enabled))
            embs, pad, features = core.embed_prefix(images, masks, ids, mask)
            with capture_block(layers, index, at_input) as captured, \
                    core.ivra_context(policy.injector, features, masks):
                core.prefix_pass(embs, pad)
            tokens[enabled] = captured[0][0]
    finally:
        policy.configure_ivra(restore)
    shown = ((batch.images[0].permute(0, 2, 3, 1).float().clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8).numpy()
    patches = features[0].float().cpu().numpy()
    return [
        AffinityView(camera, shown[v], grid, patches[v], tokens[False][v * n: (v + 1) * n].numpy(),
                     tokens[True][v * n: (v + 1) * n].numpy())
        for v, camera in enumerate(policy.cameras.values())
    ]
