"""The FLOWER VLA: Florence-2 encoder features -> flow head -> 10 x 7 action chunk.

Token layout per sample (FVC ``FLOWERVLA.encode_observations``; flower.md 1.2 and 1.3), with g
the DaViT grid side and ``n = 1 + g*g`` tokens per view::

    [ static pooled | static g*g patches | wrist pooled | wrist g*g patches | <Flow> | prompt ]
      0               1 .. g*g             n               n+1 .. 2n-1         2n       2n+1 ..

The whole sequence goes through the BART encoder; its output (no pooling, no readout token) is
the cross-attention context of the flow head.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from libero_ivra.ivra import IVRAConfig, IVRAInjector, affinity_weights
from libero_ivra.policies.florence2.encoder import Florence2Encoder
from libero_ivra.policies.flower.config import FlowerConfig
from libero_ivra.policies.flower.flow_head import FlowHead
from libero_ivra.policies.flower.sampling import euler_sample



def visual_patch_starts(grid: int, num_views: int) -> list[int]:
    """Sequence offset of each view's first patch token: the pooled token before it is skipped.

    g = 4, two views: [1, 18]; g = 7: [1, 51]. The released IVRA overlay used [0, g*g] instead,
    which covers the pooled tokens and shifts the wrist span (fixture README, "IVRA outputs").
    """
    per_view = 1 + grid * grid
    return [v * per_view + 1 for v in range(num_views)]


def released_span_starts(grid: int, num_views: int) -> list[int]:
    """The released IVRA overlay's span starts ``v * g*g``: g = 4, two views: [0, 16].

    Each span is g*g long, so the static one covers its pooled token and patches 1..g*g-1 and
    the wrist one the last static patch, the wrist pooled token and its first patches
    (fixture README, "IVRA outputs"). Spans ``released`` reproduce it; ``patches`` is the
    correction (``visual_patch_starts``).
    """
    return [v * grid * grid for v in range(num_views)]


SPAN_STARTS = {"patches": visual_patch_starts, "released": released_span_starts}


def resized_size(height: int, width: int, size: int) -> tuple[int, int]:
    """torchvision's ``Resize(size)`` output for an int size: the shorter edge becomes ``size``,
    the longer ``int(size * long / short)``."""
    if height <= width:
        return size, int(size * width / height)
    return int(size * height / width), size


def resize_uint8(images: torch.Tensor, size: int) -> torch.Tensor:
    """``[N, 3, H, W]`` uint8 through torchvision v1 ``transforms.Resize(size, antialias=True)``.

    What v1 does with a uint8 tensor: nothing when the size already fits; otherwise bilinear
    antialiased interpolation in float32, rounded half to even, cast back to uint8. (The v2
    functional resize uses a native uint8 kernel instead, which differs by one level on about
    a fifth of the values.) The same operations run on every device.
    """
    out = resized_size(images.shape[-2], images.shape[-1], size)
    if out == tuple(images.shape[-2:]):
        return images
    resized = F.interpolate(images.float(), size=out, mode="bilinear", align_corners=False, antialias=True)
    return resized.round().to(torch.uint8)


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
    from the base Florence-2 table when one is given (flow_embedding.py), else to the mean of the
    checkpoint's non-added rows (``use_vocabulary_mean_flow_embedding``).
    """

    def __init__(self, config: FlowerConfig) -> None:
        super().__init__()
        self.config = config
        self.vlm = Florence2Encoder(config.vision, config.text)
        self.head = FlowHead(config)
        self.register_buffer("flow_embedding", torch.zeros(config.context_dim))
        self.ivra = IVRAConfig()
        self._injector: IVRAInjector | None = None

    # Setup.

    def use_vocabulary_mean_flow_embedding(self) -> None:
        """The stand-in ``<Flow>``: mean of the checkpoint's rows before the added ``<Flow>`` row."""
        table = self.vlm.encoder.embed_tokens.weight
        self.set_flow_embedding(table[:-1].float().mean(dim=0))

    def set_flow_embedding(self, value: torch.Tensor) -> None:
        """``<Flow>`` := ``value`` (e.g. the mean of the base Florence-2 table, flow_embedding.py)."""
        with torch.no_grad():
            self.flow_embedding.copy_(value.to(self.flow_embedding.dtype))

    def configure_ivra(self, ivra: IVRAConfig) -> None:
        """Install (or, when disabled, remove) IVRA on the encoder layers."""
        self._injector, self.ivra = self.vlm.install_ivra(self._injector, ivra, "FLOWER")

    # Inputs.

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """``[..., H, W, 3]`` uint8 RGB -> normalised ``[..., 3, S, S]`` float pixels.

        The LIBERO val transforms as FLOWER's LIBERO evaluation applies them: uint8 CHW,
        torchvision v1 ``Resize(S, antialias=True)`` on uint8 (``resize_uint8``), /255,
        ``Normalize(mean, std)``.
        """
        t = self.config.transform
        lead = images.shape[:-3]
        chw = resize_uint8(images.reshape(-1, *images.shape[-3:]).permute(0, 3, 1, 2), t.size)
        mean = torch.tensor(t.mean, device=chw.device).view(1, 3, 1, 1)
        std = torch.tensor(t.std, device=chw.device).view(1, 3, 1, 1)
        pixels = (chw.float() / 255.0 - mean) / std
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
        starts = torch.tensor(SPAN_STARTS[self.ivra.spans](self.grid(), v), dtype=torch.long).expand(b, v)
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
