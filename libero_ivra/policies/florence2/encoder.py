"""Florence-2's DaViT tower, multimodal projector and BART encoder (no decoder), as FLOWER and
X-VLA run them.

Built from transformers' native Florence-2 modules. Both delete Florence-2's decoder and LM head
(FVC flower/models/flower.py ``_setup_vlm``; X-VLA ``modeling_xvla.py:78-88``); here they are
never built.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
import dataclasses
from contextlib import contextmanager
from typing import Any

import torch
from torch import nn
from transformers import BartConfig, Florence2Config, Florence2VisionConfig
from transformers.models.bart.modeling_bart import BartEncoder
from transformers.models.florence2.modeling_florence2 import Florence2MultiModalProjector, Florence2VisionBackbone

from libero_ivra.ivra import IVRAConfig, IVRAInjector

#: Affinity sources for IVRA (see ``Florence2Encoder.capture_vision``); "" means the first.
IVRA_SOURCES = ("davit_keys", "davit_output")



def florence2_config(vision_sizes: Mapping[str, Any], text_sizes: Mapping[str, Any]) -> Florence2Config:
    """The native ``Florence2Config`` for the vision tower, projector and encoder (inference: no dropout)."""
    vision = Florence2VisionConfig(**vision_sizes, drop_path_rate=0.0)
    text = BartConfig(
        **text_sizes,
        decoder_layers=0,
        dropout=0.0,
        attention_dropout=0.0,
        activation_dropout=0.0,
        encoder_layerdrop=0.0,
    )
    text._attn_implementation = "sdpa"
    vision._attn_implementation = "sdpa"
    return Florence2Config(vision_config=vision, text_config=text)


class Florence2Encoder(nn.Module):
    """Florence-2 cut down to what FLOWER and X-VLA run.

    ``encode_images``: per image ``1 + g*g`` tokens, the spatially pooled token first, then the
    patches in row-major order (``Florence2MultiModalProjector``; flower.md 5).
    ``encoder``: the 12-layer post-LN BART encoder over ``inputs_embeds`` (learned positions over
    the whole sequence, then ``layernorm_embedding``; flower.md 1.2 step 6).
    ``encoder.embed_tokens`` is the shared token embedding (scale 1.0).
    """

    def __init__(self, vision_sizes: Mapping[str, Any], text_sizes: Mapping[str, Any]) -> None:
        super().__init__()
        config = florence2_config(vision_sizes, text_sizes)
        self.vision_tower = Florence2VisionBackbone(config.vision_config)
        self.multi_modal_projector = Florence2MultiModalProjector(config)
        self.encoder = BartEncoder(config.text_config)

    @property
    def key_projection(self) -> nn.Linear:
        """The qkv Linear of the last DaViT block's channel attention (the released IVRA code's source)."""
        return self.vision_tower.blocks[-1][-1].channel_block.channel_attn.qkv

    def encode_images(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """``[B, 3, H, W]`` normalised pixels -> ``[B, 1 + g*g, d]`` image tokens."""
        maps = self.vision_tower(pixel_values).last_hidden_state
        return self.multi_modal_projector(maps)

    @contextmanager
    def capture_vision(self, source: str) -> Iterator[list[torch.Tensor]]:
        """Record patch features of the vision pass run inside the block, as ``[B, g*g, C]``.

        ``davit_keys``: the key third of the last block's channel-attention qkv output (what the
        released IVRA FLOWER overlay reads, there in a second vision pass).
        ``davit_output``: the last DaViT stage output, i.e. the patch features before projection.
        """
        captured: list[torch.Tensor] = []
        if source == "davit_keys":
            module: nn.Module = self.key_projection

            def hook(_m: nn.Module, _inp: tuple, out: torch.Tensor) -> None:
                captured.append(out.chunk(3, dim=-1)[1].float())

        elif source == "davit_output":
            module = self.vision_tower.blocks[-1][-1]

            def hook(_m: nn.Module, _inp: tuple, out: torch.Tensor) -> None:
                captured.append(out.flatten(2).transpose(1, 2).float())

        else:
            raise ValueError(f"unknown Florence-2 IVRA source {source!r}; use davit_keys or davit_output")
        handle = module.register_forward_hook(hook)
        try:
            yield captured
        finally:
            handle.remove()

    def install_ivra(self, current: IVRAInjector | None, ivra: IVRAConfig, model: str) -> tuple[IVRAInjector | None, IVRAConfig]:
        """Remove ``current`` and, when ``ivra`` is enabled, hook the encoder's layers; returns the new
        injector (None when disabled) and the settings with the source and layer indices resolved."""
        source = ivra.source or IVRA_SOURCES[0]
        if source not in IVRA_SOURCES:
            raise ValueError(f"unknown {model} IVRA source {ivra.source!r}; use one of {', '.join(IVRA_SOURCES)}")
        if current is not None:
            current.remove()
        ivra = dataclasses.replace(ivra, source=source)
        if not ivra.enabled:
            return None, ivra
        injector = IVRAInjector(self.encoder.layers, ivra)
        return injector, dataclasses.replace(ivra, layers=injector.layer_indices)

    def embed(self, input_ids: torch.Tensor) -> torch.Tensor:
        return self.encoder.embed_tokens(input_ids)

    def encode(self, inputs_embeds: torch.Tensor, attention_mask: torch.Tensor | None) -> torch.Tensor:
        return self.encoder(inputs_embeds=inputs_embeds, attention_mask=attention_mask).last_hidden_state
