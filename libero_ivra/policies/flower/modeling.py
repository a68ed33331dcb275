"""The FLOWER VLA: Florence-2 encoder features -> flow head -> 10 x 7 action chunk.

Token layout per sample (FVC ``FLOWERVLA.encode_observations``; flower.md 1.2 and 1.3), with g
the DaViT grid side and ``n = 1 + g*g`` tokens per view::

    [ static pooled | static g*g patches | wrist pooled | wrist g*g patches | <Flow> | prompt ]
      0               1 .. g*g             n               n+1 .. 2n-1         2n       2n+1 ..

The whole sequence goes through the BART encoder; its output (no pooling, no readout token) is
the cross-attention context of the flow head.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import torch
from torch import nn
from torchvision.transforms.v2 import functional as TF

from libero_ivra.ivra import IVRAConfig, IVRAInjector, affinity_weights
from libero_ivra.policies.flower.config import FlowerConfig
from libero_ivra.policies.flower.flow_head import FlowHead
from libero_ivra.policies.flower.sampling import euler_sample
from libero_ivra.policies.flower.vlm import FlowerVLM

#: Affinity sources for IVRA (see ``FlowerVLM.capture_vision``); "" means the default.
IVRA_SOURCES = ("davit_keys", "davit_output")


def visual_patch_starts(grid: int, num_views: int) -> list[int]:
    """Sequence offset of each view's first patch token: the pooled token before it is skipped.

    g = 4, two views: [1, 18]; g = 7: [1, 51]. The released IVRA overlay used [0, g*g] instead,
    which covers the pooled tokens and shifts the wrist span (fixture README, "IVRA outputs").
    """
    per_view = 1 + grid * grid
    return [v * per_view + 1 for v in range(num_views)]


@dataclass
class Observation:
    """Encoder output of a batch: ``features [B, S, d]``; ``mask [B, S]`` (True = real token) or
    None when no sample is padded."""

    features: torch.Tensor
    mask: torch.Tensor | None


class FLOWER(nn.Module):
    """FLOWER VLA inference model.

    ``flow_embedding`` is the ``<Flow>`` embedding spliced in after the image tokens. In the
    released model it is a plain attribute fixed when ``resize_token_embeddings`` adds ``<Flow>``
    to the freshly loaded microsoft/Florence-2-large, i.e. (transformers >= 4.46, "mean
    resizing") the mean of Florence-2's own token embeddings; it is not in the checkpoint, and
    the saved ``<Flow>`` row is not what the model saw (flower.md Addendum). The loader sets it
    to the mean of the checkpoint's non-added rows (``use_vocabulary_mean_flow_embedding``).
    """

    def __init__(self, config: FlowerConfig) -> None:
        super().__init__()
        self.config = config
        self.vlm = FlowerVLM(config)
        self.head = FlowHead(config)
        self.register_buffer("flow_embedding", torch.zeros(config.context_dim))
        self.ivra = IVRAConfig()
        self._injector: IVRAInjector | None = None

    # Setup.

    def use_vocabulary_mean_flow_embedding(self) -> None:
        """``<Flow>`` := mean of the embedding rows before the last (the added ``<Flow>`` row)."""
        with torch.no_grad():
            table = self.vlm.encoder.embed_tokens.weight
            self.flow_embedding.copy_(table[:-1].float().mean(dim=0).to(table.dtype))

    def configure_ivra(self, ivra: IVRAConfig) -> None:
        """Install (or, when disabled, remove) IVRA on the encoder layers."""
        source = ivra.source or IVRA_SOURCES[0]
        if source not in IVRA_SOURCES:
            raise ValueError(f"unknown FLOWER IVRA source {ivra.source!r}; use one of {', '.join(IVRA_SOURCES)}")
        if self._injector is not None:
            self._injector.remove()
            self._injector = None
        self.ivra = dataclasses.replace(ivra, source=source)
        if ivra.enabled:
            self._injector = IVRAInjector(self.vlm.encoder.layers, self.ivra)

    # Inputs.

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """``[..., H, W, 3]`` uint8 RGB -> normalised ``[..., 3, S, S]`` float pixels.

        The LIBERO val transforms as FLOWER's LIBERO evaluation applies them: uint8 CHW,
        ``Resize(S, antialias=True)`` on uint8, /255, ``Normalize(mean, std)``.
        """
        t = self.config.transform
        lead = images.shape[:-3]
        chw = images.reshape(-1, *images.shape[-3:]).permute(0, 3, 1, 2)
        chw = TF.resize(chw, [t.size], antialias=True)
        pixels = TF.normalize(chw.float() / 255.0, list(t.mean), list(t.std))
        return pixels.reshape(*lead, *pixels.shape[-3:])

    def grid(self) -> int:
        return self.config.grid()

    # Encoding.

    def image_tokens(self, pixel_values: torch.Tensor, capture: str | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """All views of all samples in one vision pass.

        pixel_values ``[B, V, 3, S, S]`` -> tokens ``[B, V, 1 + g*g, d]`` and, with ``capture``,
        the patch features of the same pass ``[B, V, g*g, C]`` (IVRA's affinity source).
        """
        b, v = pixel_values.shape[:2]
        flat = pixel_values.flatten(0, 1).to(self.flow_embedding.dtype)
        if capture is None:
            return self.vlm.encode_images(flat).unflatten(0, (b, v)), None
        with self.vlm.capture_vision(capture) as captured:
            tokens = self.vlm.encode_images(flat)
        (patches,) = captured
        return tokens.unflatten(0, (b, v)), patches.unflatten(0, (b, v))

    def sequence(self, image_tokens: torch.Tensor, input_ids: torch.Tensor) -> torch.Tensor:
        """``[views | <Flow> | prompt]`` input embeddings ``[B, V*(1+g*g) + 1 + L, d]``."""
        b = image_tokens.shape[0]
        flow = self.flow_embedding.to(image_tokens.dtype).expand(b, 1, -1)
        text = self.vlm.embed(input_ids).to(image_tokens.dtype)
        return torch.cat([image_tokens.flatten(1, 2), flow, text], dim=1)

    @contextmanager
    def _ivra_context(self, patches: torch.Tensor | None) -> Iterator[None]:
        if self._injector is None or patches is None:
            yield
            return
        b, v = patches.shape[:2]
        weights = affinity_weights(patches, clip_negative=self.ivra.clip_negative)
        starts = torch.tensor(visual_patch_starts(self.grid(), v), dtype=torch.long).expand(b, v)
        with self._injector.visual_tokens(starts, weights):
            yield

    def encode_observations(
        self, pixel_values: torch.Tensor, input_ids: torch.Tensor, attention_mask: torch.Tensor | None = None
    ) -> Observation:
        """Encoder features of the full sequence; IVRA (when configured) mixes inside the encoder.

        ``attention_mask [B, L]`` marks real prompt tokens when prompts of different lengths are
        right-padded into one batch; padded keys are masked in the encoder and the head, so each
        sample gets what it would get alone.
        """
        capture = self.ivra.source if self._injector is not None else None
        tokens, patches = self.image_tokens(pixel_values, capture)
        embeds = self.sequence(tokens, input_ids)
        mask = None
        if attention_mask is not None and not bool(attention_mask.all()):
            prefix = torch.ones(embeds.shape[0], embeds.shape[1] - input_ids.shape[1], dtype=torch.bool, device=embeds.device)
            mask = torch.cat([prefix, attention_mask.to(device=embeds.device, dtype=torch.bool)], dim=1)
        with self._ivra_context(patches):
            features = self.vlm.encode(embeds, None if mask is None else mask.long())
        return Observation(features, mask)

    # Sampling.

    def sample(self, obs: Observation, noise: torch.Tensor, steps: int | None = None) -> torch.Tensor:
        """Euler-integrate the flow from ``noise [B, T, 7]``; actions clamped to [-1, 1].

        ``steps`` defaults to the checkpoint's ``num_sampling_steps``.
        """
        context = self.head.project_context(obs.features)
        return euler_sample(
            lambda z, t: self.head(z, t, context, obs.mask), noise.to(context.dtype), steps or self.config.sampling_steps
        )

    @torch.no_grad()
    def forward(
        self,
        pixel_values: torch.Tensor,
        input_ids: torch.Tensor,
        noise: torch.Tensor,
        attention_mask: torch.Tensor | None = None,
        steps: int | None = None,
    ) -> torch.Tensor:
        """One action chunk per sample: ``[B, V, 3, S, S]``, ``[B, L]``, ``[B, T, 7]`` -> ``[B, T, 7]``."""
        return self.sample(self.encode_observations(pixel_values, input_ids, attention_mask), noise, steps)
