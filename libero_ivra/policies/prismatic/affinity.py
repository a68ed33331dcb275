"""The affinity figure's inputs for a Prismatic model (OpenVLA, OpenVLA-OFT), one view per image.

Per image of one sample: the 224 x 224 image the model sees, the vision patch features IVRA uses
(``ivra.source``, default DINOv2's second-to-last block) and that image's 256 LLM tokens at the
IVRA layer with IVRA off and on. Image v's patches sit at positions ``1 + 256 v`` onwards (right
after BOS) in both models.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import numpy as np
import torch

from libero_ivra.affinity import AffinityView, capture_block, ivra_layer
from libero_ivra.presets import IVRAConfig
from libero_ivra.policies.prismatic.modeling import PrismaticVLA


@torch.no_grad()
def prismatic_views(model: PrismaticVLA, cameras: Sequence[str], images: Sequence[np.ndarray],
                    pixel_values: torch.Tensor, ivra: IVRAConfig, forward: Callable[[], object]) -> list[AffinityView]:
    """One view per camera; ``forward()`` runs the model once on the sample. Leaves the model without IVRA."""
    backbone, block = model.vision_backbone.resolve_source(ivra.source or "dino:-2")
    _, tapped = model.embed_images(pixel_values, {backbone: block})
    layers = model.language_model.model.layers
    index, at_input = ivra_layer(ivra, len(layers))
    tokens = {}
    try:
        for enabled in (False, True):
            model.configure_ivra(dataclasses.replace(ivra, enabled=enabled))
            with capture_block(layers, index, at_input) as captured:
                forward()
            tokens[enabled] = captured[0][0].numpy()  # the first pass, one unpadded sample
    finally:
        model.configure_ivra(None)
    n = model.vision_backbone.num_patches
    grid = int(round(n**0.5))
    spans = [slice(1 + v * n, 1 + (v + 1) * n) for v in range(len(cameras))]
    return [AffinityView(camera, image, grid, tapped[backbone][0, v].float().cpu().numpy(),
                         tokens[False][span], tokens[True][span])
            for v, (camera, image, span) in enumerate(zip(cameras, images, spans))]
