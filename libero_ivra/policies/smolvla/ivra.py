"""IVRA on SmolVLA: the mix in the prefix pass's own layer loop (``SmolVLA.prefix_pass`` hook points).

Patch affinity (reference/smolvla.md 8): per camera, the vision tower's last hidden state (1024
patches after the post-LayerNorm), pooled over each prefix token's 4 x 4 pixel-shuffle block
(token t is block ``(t // 8, t % 8)`` of the 32 x 32 patch grid), gives one feature per visual
token; ``ivra.affinity_weights`` turns them into row-normalised weights, one matrix per camera.
Camera c's tokens are prefix positions ``[64 c, 64 c + 64)`` (no image special tokens). Empty
cameras, language, state and action tokens are never mixed. The mix (``ivra.ivra_mix``) happens
at the configured layers and point of the prefix pass only; the expert sees it through the KV
cache of those layers and the ones after them.
"""

from __future__ import annotations

import torch

from libero_ivra.ivra import affinity_weights, ivra_mix
from libero_ivra.presets import IVRAConfig
from libero_ivra.policies.smolvla.modeling import POINTS, PrefixHook

SOURCES = ("vision_last",)


def resolve_layers(config: IVRAConfig, n_layers: int) -> tuple[int, ...]:
    """The configured layers as indices into ``range(n_layers)``; ValueError when out of range or unsupported."""
    if config.source not in SOURCES:
        raise ValueError(f"source must be one of {', '.join(SOURCES)} for SmolVLA, got {config.source!r}")
    if config.spans != "patches":
        raise ValueError(f"SmolVLA has only the 'patches' spans, got {config.spans!r}")
    if config.position not in POINTS:
        raise ValueError(f"position must be one of {', '.join(POINTS)}, got {config.position!r}")
    out = []
    for layer in config.layers:
        if not -n_layers <= layer < n_layers:
            raise ValueError(f"layer {layer} is out of range for a VLM with {n_layers} layers")
        out.append(layer % n_layers)
    return tuple(sorted(out))


def pooled_features(features: torch.Tensor, scale: int) -> torch.Tensor:
    """``[B, N, d]`` patch features of one camera -> ``[B, N / scale^2, d]``: the mean over each token's block."""
    batch, n, d = features.shape
    side = int(round(n ** 0.5))
    blocks = features.float().view(batch, side // scale, scale, side // scale, scale, d)
    return blocks.mean(dim=(2, 4)).reshape(batch, (side // scale) ** 2, d)


def prefix_hook(config: IVRAConfig, layers: tuple[int, ...], features: list[torch.Tensor], scale: int,
                tokens_per_image: int) -> PrefixHook:
    """The hook that mixes each real camera's visual tokens at ``layers`` / ``config.position``."""
    pooled = torch.stack([pooled_features(f, scale) for f in features], dim=1)  # [B, V, 64, d]
    weights = affinity_weights(pooled, clip_negative=config.clip_negative)  # [B, V, 64, 64] float32
    n_views = len(features)
    end = n_views * tokens_per_image

    def hook(layer: int, point: str, hidden: torch.Tensor) -> torch.Tensor:
        if layer not in layers or point != config.position:
            return hidden
        visual = hidden[:, :end].reshape(hidden.shape[0], n_views, tokens_per_image, hidden.shape[-1])
        mixed = ivra_mix(visual, weights.to(hidden.device), config.lam).reshape(hidden.shape[0], end, hidden.shape[-1])
        return torch.cat([mixed, hidden[:, end:]], dim=1)

    return hook
