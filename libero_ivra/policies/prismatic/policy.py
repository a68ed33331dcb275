"""What the OpenVLA and OpenVLA-OFT policies share: the checks of their preset settings, and
giving the model back."""

from __future__ import annotations

from collections.abc import Iterable

import torch

from libero_ivra.errors import UserError
from libero_ivra.ivra import resolve_layers
from libero_ivra.policies.prismatic.config import OpenVLAConfig, text_config_effective
from libero_ivra.presets import IVRAConfig, PolicyPreset


def check_settings(preset: PolicyPreset, ivra: IVRAConfig, known: Iterable[str], family: str) -> None:
    """Only ``known`` ``[model]`` settings, and IVRA spans that mean something for Prismatic images."""
    unknown = sorted(set(preset.model) - set(known))
    if unknown:
        raise UserError(f"model preset {preset.name!r}: unknown {family} settings {', '.join(unknown)}")
    if ivra.enabled and ivra.spans != "patches":
        # "released" names the span layout of FLOWER's released IVRA code; a Prismatic image is one
        # block of patch tokens, so only "patches" means anything here.
        raise UserError(f"{family} IVRA spans must be 'patches' (its image tokens are all patches), got {ivra.spans!r}")


def check_llm_layers(config: OpenVLAConfig, ivra: IVRAConfig) -> None:
    """IVRA's layers against the Llama depth the checkpoint's ``text_config`` names (no weights read)."""
    if not ivra.enabled:
        return
    try:
        resolve_layers(text_config_effective(config.text_config)["num_hidden_layers"], ivra.layers)
    except ValueError as e:
        raise UserError(str(e)) from None


def release_model(policy) -> None:
    """Detach IVRA and drop ``policy.model``, returning its GPU memory."""
    model, policy.model = policy.model, None
    if model is None:
        return
    model.configure_ivra(None)
    on_cuda = model.device.type == "cuda"
    del model
    if on_cuda:
        torch.cuda.empty_cache()
