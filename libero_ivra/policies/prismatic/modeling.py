"""The Prismatic network OpenVLA and OpenVLA-OFT share: fused DINOv2 + SigLIP backbone, MLP
projector and the native transformers ``LlamaForCausalLM``, with IVRA on the LLM layers.

Mirrors ``prismatic/extern/hf/modeling_prismatic.py`` of openvla/openvla and moojink/openvla-oft
(``PrismaticVisionBackbone``, ``PrismaticProjector``, the language model of
``PrismaticForConditionalGeneration``) with the official state-dict names, so the released
checkpoints load unchanged. What each model adds on top (greedy action tokens; OFT's proprio
token, action placeholders and L1 head) lives in its own package.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping, Sequence

import timm
import torch
from torch import nn
from transformers import LlamaForCausalLM

from libero_ivra.errors import UserError
from libero_ivra.ivra import IVRAConfig, IVRAInjector, affinity_weights
from libero_ivra.policies.prismatic.config import OpenVLAConfig, llama_config

#: SentencePiece "▁" of the Llama-2 tokenizer; both references append it to the prompt
#: (``predict_action``). Used only when a checkpoint folder carries no tokenizer to look it up in.
LLAMA2_EMPTY_TOKEN_ID = 29871
#: Feature sources IVRA can take its affinity from: name -> backbone attribute.
FEATURE_BACKBONES = {"dino": "featurizer", "siglip": "fused_featurizer"}
#: Pixel channels per image: DINOv2's three, then SigLIP's three.
CHANNELS_PER_IMAGE = 6
#: The state-dict prefixes of the released ``model.safetensors`` (OFT's heads ship in files of their own).
PRISMATIC_PARTS = ("vision_backbone", "projector", "language_model")


class FusedVisionBackbone(nn.Module):
    """DINOv2 (``featurizer``) and SigLIP (``fused_featurizer``) side by side, on N images.

    Each ViT returns the patch tokens output by its second-to-last block, prefix tokens
    (DINOv2: 1 class + 4 registers) dropped and no final norm: the reference's
    ``get_intermediate_layers(x, n={depth - 2})``. ``pixel_values`` hold 6 channels per image
    (OpenVLA: one image, OFT: third-person then wrist); of each image, channels 0-2 feed
    DINOv2 and 3-5 SigLIP, and the features are concatenated DINOv2 first. The images are
    encoded one after the other and their patches concatenated along the sequence, first image
    first (OFT's ``num_images_in_input`` loop).
    """

    def __init__(self, config: OpenVLAConfig) -> None:
        super().__init__()
        vits = []
        for timm_id, size in zip(config.timm_model_ids, config.image_sizes):
            overrides = config.timm_overrides.get(timm_id, {})
            vits.append(timm.create_model(timm_id, pretrained=False, num_classes=0, img_size=size, **overrides))
        self.featurizer, self.fused_featurizer = vits
        self.embed_dim = self.featurizer.embed_dim + self.fused_featurizer.embed_dim

    @property
    def num_patches(self) -> int:
        """Patches per image (256 at 224 px)."""
        return self.featurizer.patch_embed.num_patches

    @staticmethod
    def block_patch_tokens(vit: nn.Module, images: torch.Tensor, blocks: Sequence[int]) -> dict[int, torch.Tensor]:
        """Patch tokens output by each block index in ``blocks`` (timm 0.9 ``_intermediate_layers``)."""
        x = vit.patch_embed(images)
        x = vit._pos_embed(x)
        x = vit.patch_drop(x)
        x = vit.norm_pre(x)
        wanted, out = set(blocks), {}
        for i, block in enumerate(vit.blocks[: max(wanted) + 1]):
            x = block(x)
            if i in wanted:
                out[i] = x[:, vit.num_prefix_tokens :]
        return out

    def forward(
        self, pixel_values: torch.Tensor, taps: Mapping[str, int] | None = None
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Fused patch features ``[B, N * 256, D_dino + D_siglip]`` and the tapped block outputs
        ``{name: [B, N, 256, d]}``, from ``pixel_values [B, 6 N, H, W]``.

        taps: ``{"dino" | "siglip": block index}`` of extra patch-token outputs to return (the
        default output blocks cost nothing extra; earlier blocks neither).
        """
        if pixel_values.dim() != 4 or pixel_values.shape[1] % CHANNELS_PER_IMAGE:
            raise ValueError(f"pixel_values must be [B, 6 * images, H, W], got shape {tuple(pixel_values.shape)}")
        taps = dict(taps or {})
        features, tapped = [], {name: [] for name in taps}
        for image in torch.split(pixel_values, CHANNELS_PER_IMAGE, dim=1):
            fused = []
            for name, x in zip(FEATURE_BACKBONES, torch.split(image, [3, 3], dim=1)):
                vit = getattr(self, FEATURE_BACKBONES[name])
                output_block = len(vit.blocks) - 2
                blocks = [output_block] + ([taps[name]] if name in taps else [])
                outs = self.block_patch_tokens(vit, x, blocks)
                fused.append(outs[output_block])
                if name in taps:
                    tapped[name].append(outs[taps[name]])
            features.append(torch.cat(fused, dim=2))
        return torch.cat(features, dim=1), {name: torch.stack(views, dim=1) for name, views in tapped.items()}

    def resolve_source(self, source: str) -> tuple[str, int]:
        """Parse ``"dino:K"`` / ``"siglip:K"`` (K a block index, negative counts from the end)."""
        name, sep, index = source.partition(":")
        if name not in FEATURE_BACKBONES or not sep:
            raise UserError(f"IVRA source {source!r} must look like 'dino:K' or 'siglip:K'")
        try:
            k = int(index)
        except ValueError:
            raise UserError(f"IVRA source {source!r}: block index {index!r} is not an integer") from None
        depth = len(getattr(self, FEATURE_BACKBONES[name]).blocks)
        if not -depth <= k < depth:
            raise UserError(f"IVRA source {source!r}: the {name} encoder has {depth} blocks")
        return name, k % depth


class FusedMLPProjector(nn.Module):
    """``no-align+fused-gelu-mlp``: fc1 (D -> 4D), GELU, fc2 (4D -> llm), GELU, fc3 (llm -> llm)."""

    def __init__(self, vision_dim: int, llm_dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(vision_dim, 4 * vision_dim, bias=True)
        self.act_fn1 = nn.GELU()
        self.fc2 = nn.Linear(4 * vision_dim, llm_dim, bias=True)
        self.act_fn2 = nn.GELU()
        self.fc3 = nn.Linear(llm_dim, llm_dim, bias=True)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.fc3(self.act_fn2(self.fc2(self.act_fn1(self.fc1(features)))))


class PrismaticVLA(nn.Module):
    """Vision backbone, projector and Llama-2 LLM under their official names, and IVRA on its layers.

    Prompts are given as a sequence of 1-D id tensors of any lengths (one per sample), or as a
    ``[B, L]`` tensor, optionally with an ``attention_mask`` whose zeros mark padding (left or
    right); either way each sample must start with BOS.
    """

    def __init__(self, config: OpenVLAConfig, attn_implementation: str = "sdpa") -> None:
        super().__init__()
        self.config = config
        self.vision_backbone = FusedVisionBackbone(config)
        text = llama_config(config.text_config, attn_implementation)
        self.projector = FusedMLPProjector(self.vision_backbone.embed_dim, text.hidden_size)
        self.language_model = LlamaForCausalLM(text)
        self.empty_token_id = LLAMA2_EMPTY_TOKEN_ID
        self.bos_token_id = int(text.bos_token_id)
        self._ivra: IVRAInjector | None = None
        self._ivra_source: tuple[str, int] | None = None  # (backbone name, block index)
        self._ivra_clip_negative = True

    @property
    def device(self) -> torch.device:
        return self.projector.fc1.weight.device

    @property
    def dtype(self) -> torch.dtype:
        return self.projector.fc1.weight.dtype

    # ----------------------------------------------------------------------------- IVRA

    def configure_ivra(self, config: IVRAConfig | None) -> None:
        """Attach IVRA to the LLM layers (``config.enabled``), or detach it (None / disabled).

        Affinities come from the patch tokens of the vision block ``config.source`` names
        (default ``"dino:-2"``: the DINOv2 output block the model computes anyway), one matrix
        per image.
        """
        if self._ivra is not None:
            self._ivra.remove()
            self._ivra, self._ivra_source = None, None
        if config is None or not config.enabled:
            return
        source = self.vision_backbone.resolve_source(config.source or "dino:-2")
        try:
            injector = IVRAInjector(self.language_model.model.layers, config)
        except ValueError as e:
            raise UserError(str(e)) from None
        self._ivra, self._ivra_source, self._ivra_clip_negative = injector, source, config.clip_negative

    def _ivra_taps(self) -> dict[str, int]:
        """The vision block outputs the affinity needs, ``{backbone: block}`` (none without IVRA)."""
        if self._ivra_source is None:
            return {}
        name, block = self._ivra_source
        return {name: block}

    @contextlib.contextmanager
    def _ivra_prefill(self, visual_starts: torch.Tensor, tapped: dict[str, torch.Tensor]) -> Iterator[None]:
        """Mix the visual tokens (the images' first patches at ``visual_starts [B, N]``) in the passes inside."""
        if self._ivra is None:
            yield
            return
        name, _ = self._ivra_source
        weights = affinity_weights(tapped[name].float(), clip_negative=self._ivra_clip_negative)  # [B, N, 256, 256]
        with self._ivra.visual_tokens(visual_starts, weights):
            yield

    # ------------------------------------------------------------------------ inputs

    def _sequences(
        self, input_ids: torch.Tensor | Sequence[torch.Tensor], attention_mask: torch.Tensor | None
    ) -> list[torch.Tensor]:
        if isinstance(input_ids, torch.Tensor):
            if input_ids.dim() != 2:
                raise ValueError(f"input_ids must be [B, L] or a sequence of 1-D tensors, got shape {tuple(input_ids.shape)}")
            if attention_mask is None:
                seqs = list(input_ids)
            else:
                seqs = [row[m.bool()] for row, m in zip(input_ids, attention_mask)]
        else:
            seqs = [torch.as_tensor(s, dtype=torch.long) for s in input_ids]
        for s in seqs:
            if s.dim() != 1 or s.numel() == 0 or int(s[0]) != self.bos_token_id:
                raise ValueError(f"every prompt must be a non-empty 1-D id sequence starting with BOS ({self.bos_token_id})")
        return [s.to(self.device, torch.long) for s in seqs]

    def _with_empty_token(self, seqs: list[torch.Tensor]) -> list[torch.Tensor]:
        """Append the empty token where it is not already last (``predict_action``)."""
        empty = torch.tensor([self.empty_token_id], device=self.device, dtype=torch.long)
        return [s if int(s[-1]) == self.empty_token_id else torch.cat([s, empty]) for s in seqs]

    def embed_images(
        self, pixel_values: torch.Tensor, taps: Mapping[str, int] | None = None
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Projected patch embeddings ``[B, N * 256, H]`` and tapped vision block outputs ``{name: [B, N, 256, d]}``."""
        features, tapped = self.vision_backbone(pixel_values.to(self.device, self.dtype), taps)
        return self.projector(features), tapped
