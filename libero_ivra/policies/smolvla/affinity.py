"""SmolVLA's inputs to the affinity figure: one view per camera, on the 8 x 8 grid of its 64 prefix
tokens; the vision tower's features pooled per token (IVRA's source), and the prefix tokens at the
first IVRA layer and position with IVRA off and on."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np
import torch

from libero_ivra.affinity import AffinityView
from libero_ivra.errors import UserError
from libero_ivra.presets import IVRAConfig
from libero_ivra.policies.smolvla import ivra as smolvla_ivra
from libero_ivra.policies.smolvla.policy import SmolVLAPolicy


@torch.inference_mode()
def affinity_views(policy: SmolVLAPolicy, frames: Mapping[str, np.ndarray], instruction: str,
                   ivra: IVRAConfig) -> list[AffinityView]:
    model = policy.model
    try:
        layers = smolvla_ivra.resolve_layers(dataclasses.replace(ivra, enabled=True), len(model.vlm_with_expert.text_model.layers))
    except ValueError as e:
        raise UserError(f"SmolVLA IVRA settings: {e}") from None
    tokens, mask = policy.tokens([instruction])
    images, state = policy.images([frames]), policy.state([frames])
    model_images, masks = model.prepare_images(images)
    embs, pad, att, features = model.embed_prefix(model_images, masks, tokens, mask, state)
    per_image, scale = model.tokens_per_image, model.vlm_config.scale_factor
    mix = smolvla_ivra.prefix_hook(ivra, layers, features[: len(images)], scale, per_image)
    captured = {}
    for enabled in (False, True):
        def hook(layer, point, hidden, enabled=enabled):
            out = mix(layer, point, hidden) if enabled else hidden
            if layer == layers[0] and point == ivra.position:
                captured[enabled] = out[0, : len(images) * per_image].float().cpu().numpy()
            return out
        model.prefix_pass(embs, pad, att, hook=hook)
    grid = int(round(per_image ** 0.5))
    views = []
    for v, cam in enumerate(policy.views):
        shown = ((model_images[v][0].float().clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8).permute(1, 2, 0).cpu().numpy()
        encoder = smolvla_ivra.pooled_features(features[v], scale)[0].cpu().numpy()
        span = slice(v * per_image, (v + 1) * per_image)
        views.append(AffinityView(cam, shown, grid, encoder, captured[False][span], captured[True][span]))
    return views
