"""OpenVLA-7B built from timm ViTs and the native transformers ``LlamaForCausalLM``.

Mirrors openvla/openvla ``prismatic/extern/hf/modeling_prismatic.py`` (``PrismaticVisionBackbone``,
``PrismaticProjector``, ``PrismaticForConditionalGeneration.forward``,
``OpenVLAForActionPrediction.predict_action``) with the official state-dict names, so the
released checkpoints load unchanged; it adds batched greedy decoding with left padding.

Token layout of one sample, exactly as the reference builds it: ``[BOS, 256 image patches,
prompt ids after BOS..., empty token]``, positions 0..L+255. A batch left-pads every sample to
the longest, with an attention mask and per-sample position ids starting at 0 on BOS, so each
sample computes what it would alone, up to rounding: padding changes the shapes of the matrix
products and attention reductions, and so the last bits of the logits.

Numerics (``set_numerics``): ``fast`` decodes a batch in one left-padded SDPA forward; ``strict``
decodes each sample in a forward of its own (vision, projector, LLM), as the reference does
(``predict_action`` supports batch 1 only), so a sample's tokens are bit-identical whatever
else is in the batch. Strict attention is FlashAttention-2 when ``flash_attn`` is installed and
the model is on CUDA (the reference loads ``attn_implementation="flash_attention_2"``), eager
otherwise.
"""

from __future__ import annotations

import contextlib
import importlib.util
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import timm
import torch
from torch import nn
from transformers import DynamicCache, LlamaForCausalLM

from libero_ivra.errors import UserError
from libero_ivra.ivra import IVRAConfig, IVRAInjector, affinity_weights
from libero_ivra.policies.openvla.actions import resolve_unnorm_key, tokens_to_normalized, unnormalize
from libero_ivra.policies.openvla.config import OpenVLAConfig, llama_config

#: SentencePiece "▁" of the Llama-2 tokenizer; the reference appends it before generating
#: (``predict_action``). Used only when a checkpoint folder carries no tokenizer to look it up in.
LLAMA2_EMPTY_TOKEN_ID = 29871
#: LIBERO actions are 7-D; the reference generates ``len(q01)`` = 7 tokens.
ACTION_TOKENS = 7
#: Feature sources IVRA can take its affinity from: name -> backbone attribute.
FEATURE_BACKBONES = {"dino": "featurizer", "siglip": "fused_featurizer"}


def numerics_attention(numerics: str, device: torch.device) -> str:
    """The LLM attention implementation of a numerics mode on ``device``.

    fast: SDPA. strict: FlashAttention-2 when installed and on CUDA (the reference's
    ``get_vla``), else eager; either way batch 1 per forward.
    """
    if numerics == "fast":
        return "sdpa"
    if numerics != "strict":
        raise ValueError(f"numerics must be 'strict' or 'fast', got {numerics!r}")
    flash = device.type == "cuda" and importlib.util.find_spec("flash_attn") is not None
    return "flash_attention_2" if flash else "eager"


class FusedVisionBackbone(nn.Module):
    """DINOv2 (``featurizer``) and SigLIP (``fused_featurizer``) side by side.

    Each ViT returns the patch tokens output by its second-to-last block, prefix tokens
    (DINOv2: 1 class + 4 registers) dropped and no final norm: the reference's
    ``get_intermediate_layers(x, n={depth - 2})``. Channels 0-2 of ``pixel_values`` feed
    DINOv2, 3-5 SigLIP; the features are concatenated DINOv2 first.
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
        """Fused patch features ``[B, 256, D_dino + D_siglip]`` and the tapped block outputs.

        taps: ``{"dino" | "siglip": block index}`` of extra patch-token outputs to return (the
        default output blocks cost nothing extra; earlier blocks neither).
        """
        taps = dict(taps or {})
        images = torch.split(pixel_values, [3, 3], dim=1)
        features, tapped = [], {}
        for name, x in zip(FEATURE_BACKBONES, images):
            vit = getattr(self, FEATURE_BACKBONES[name])
            output_block = len(vit.blocks) - 2
            blocks = [output_block] + ([taps[name]] if name in taps else [])
            outs = self.block_patch_tokens(vit, x, blocks)
            features.append(outs[output_block])
            if name in taps:
                tapped[name] = outs[taps[name]]
        return torch.cat(features, dim=2), tapped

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


@dataclass
class MultimodalBatch:
    """Left-padded LLM inputs of a batch and where each sample's image patches start."""

    inputs_embeds: torch.Tensor  # [B, T, H]
    attention_mask: torch.Tensor  # [B, T], 0 on left padding
    position_ids: torch.Tensor  # [B, T], 0 on BOS
    visual_starts: torch.Tensor  # [B, 1], index of the first patch (right after BOS)


class OpenVLA(nn.Module):
    """The OpenVLA policy network: fused vision backbone, projector, Llama-2 LLM.

    ``input_ids`` may be given as a sequence of 1-D id tensors of any lengths (one per
    sample), or as a ``[B, L]`` tensor, optionally with an ``attention_mask`` whose zeros mark
    padding (left or right); either way each sample must start with BOS. Batching is done
    internally by left padding.
    """

    def __init__(self, config: OpenVLAConfig, attn_implementation: str = "sdpa") -> None:
        super().__init__()
        self.config = config
        self.vision_backbone = FusedVisionBackbone(config)
        text = llama_config(config.text_config, attn_implementation)
        self.projector = FusedMLPProjector(self.vision_backbone.embed_dim, text.hidden_size)
        self.language_model = LlamaForCausalLM(text)
        self.norm_stats: dict = dict(config.norm_stats)
        self.empty_token_id = LLAMA2_EMPTY_TOKEN_ID
        self.bos_token_id = int(text.bos_token_id)
        self.checkpoint_dir: Path | None = None
        self._ivra: IVRAInjector | None = None
        self._ivra_source: tuple[str, int] | None = None  # (backbone name, block index)
        self._ivra_clip_negative = True
        self.numerics = "fast"

    @classmethod
    def from_pretrained(
        cls,
        path_or_id: str | Path,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
        attn_implementation: str = "sdpa",
    ) -> "OpenVLA":
        """Load a released checkpoint from a local folder or a Hugging Face hub id (see loading.py)."""
        from libero_ivra.policies.openvla.loading import load_openvla

        return load_openvla(path_or_id, device=device, dtype=dtype, attn_implementation=attn_implementation)

    @property
    def device(self) -> torch.device:
        return self.projector.fc1.weight.device

    @property
    def dtype(self) -> torch.dtype:
        return self.projector.fc1.weight.dtype

    def set_numerics(self, numerics: str) -> None:
        """``strict``: one sample per forward, FlashAttention-2 or eager; ``fast``: batched SDPA."""
        self.language_model.set_attn_implementation(numerics_attention(numerics, self.device))
        self.numerics = numerics

    # ----------------------------------------------------------------------------- IVRA

    def configure_ivra(self, config: IVRAConfig | None) -> None:
        """Attach IVRA to the LLM layers (``config.enabled``), or detach it (None / disabled).

        Affinities come from the patch tokens of the vision block ``config.source`` names
        (default ``"dino:-2"``: the DINOv2 output block the model computes anyway).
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
    def _ivra_prefill(self, batch: MultimodalBatch, tapped: dict[str, torch.Tensor]) -> Iterator[None]:
        if self._ivra is None:
            yield
            return
        name, _ = self._ivra_source
        weights = affinity_weights(tapped[name].float(), clip_negative=self._ivra_clip_negative)
        with self._ivra.visual_tokens(batch.visual_starts, weights[:, None]):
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
        """Projected patch embeddings ``[B, 256, H]`` and tapped vision block outputs."""
        features, tapped = self.vision_backbone(pixel_values.to(self.device, self.dtype), taps)
        return self.projector(features), tapped

    def multimodal_batch(self, seqs: Sequence[torch.Tensor], patches: torch.Tensor) -> MultimodalBatch:
        """Left-padded ``[BOS, patches, rest of prompt]`` embeddings (the reference's "Multimodal Forward")."""
        if len(seqs) != patches.shape[0]:
            raise ValueError(f"{len(seqs)} prompts but {patches.shape[0]} images")
        embed = self.language_model.get_input_embeddings()
        n_patches = patches.shape[1]
        lengths = [s.numel() + n_patches for s in seqs]
        total = max(lengths)
        rows, masks, positions = [], [], []
        for s, p, n in zip(seqs, patches, lengths):
            pad = total - n
            tokens = embed(s)
            rows.append(torch.cat([tokens.new_zeros(pad, tokens.shape[1]), tokens[:1], p, tokens[1:]]))
            masks.append(torch.cat([torch.zeros(pad, dtype=torch.long), torch.ones(n, dtype=torch.long)]))
            positions.append((torch.arange(total) - pad).clamp(min=0))
        starts = torch.tensor([[total - n + 1] for n in lengths], dtype=torch.long)
        return MultimodalBatch(
            inputs_embeds=torch.stack(rows),
            attention_mask=torch.stack(masks).to(self.device),
            position_ids=torch.stack(positions).to(self.device),
            visual_starts=starts.to(self.device),
        )

    # ----------------------------------------------------------------------- forward

    @torch.inference_mode()
    def forward(
        self,
        input_ids: torch.Tensor | Sequence[torch.Tensor],
        pixel_values: torch.Tensor,
        attention_mask: torch.Tensor | None = None,
        output_hidden_states: bool = False,
        logits_to_keep: int = 0,
    ):
        """One multimodal forward over the prompts as given (no empty token added, no cache), always
        batched: of the numerics mode only its attention implementation applies here.

        Returns the ``LlamaForCausalLM`` output; its sequence is the left-padded multimodal one.
        logits_to_keep: compute logits for the last this many positions only (0: all).
        """
        seqs = self._sequences(input_ids, attention_mask)
        patches, tapped = self.embed_images(pixel_values, self._ivra_taps())
        batch = self.multimodal_batch(seqs, patches)
        with self._ivra_prefill(batch, tapped):
            return self.language_model(
                inputs_embeds=batch.inputs_embeds,
                attention_mask=batch.attention_mask,
                position_ids=batch.position_ids,
                use_cache=False,
                output_hidden_states=output_hidden_states,
                logits_to_keep=logits_to_keep,
            )

    @torch.inference_mode()
    def predict_tokens(
        self,
        input_ids: torch.Tensor | Sequence[torch.Tensor],
        pixel_values: torch.Tensor,
        attention_mask: torch.Tensor | None = None,
        max_new_tokens: int = ACTION_TOKENS,
    ) -> torch.LongTensor:
        """Greedy action tokens ``[B, max_new_tokens]`` over the full vocab, with a KV cache.

        The empty token is appended to each prompt unless already last. IVRA (when configured)
        mixes the visual tokens during the prefill only; cached decode steps are plain. Strict
        numerics decode the samples one at a time.
        """
        seqs = self._with_empty_token(self._sequences(input_ids, attention_mask))
        if self.numerics == "strict":
            return torch.cat([self._greedy([s], pixel_values[b : b + 1], max_new_tokens) for b, s in enumerate(seqs)])
        return self._greedy(seqs, pixel_values, max_new_tokens)

    def _greedy(self, seqs: list[torch.Tensor], pixel_values: torch.Tensor, max_new_tokens: int) -> torch.LongTensor:
        """Greedy decoding of one left-padded batch."""
        patches, tapped = self.embed_images(pixel_values, self._ivra_taps())
        batch = self.multimodal_batch(seqs, patches)
        cache = DynamicCache(config=self.language_model.config)
        with self._ivra_prefill(batch, tapped):
            out = self.language_model(
                inputs_embeds=batch.inputs_embeds,
                attention_mask=batch.attention_mask,
                position_ids=batch.position_ids,
                cache=cache,
                use_cache=True,
                logits_to_keep=1,
            )
        mask, position = batch.attention_mask, batch.position_ids[:, -1:]
        generated = [out.logits[:, -1].argmax(dim=-1)]
        for _ in range(max_new_tokens - 1):
            mask = torch.cat([mask, mask.new_ones(mask.shape[0], 1)], dim=1)
            position = position + 1
            out = self.language_model(
                input_ids=generated[-1][:, None],
                attention_mask=mask,
                position_ids=position,
                cache=cache,
                use_cache=True,
            )
            generated.append(out.logits[:, -1].argmax(dim=-1))
        return torch.stack(generated, dim=1)

    def decode_actions(self, tokens: torch.Tensor | np.ndarray, unnorm_key: str) -> np.ndarray:
        """Action token ids ``[B, 7]`` -> un-normalized actions (gripper still in [0, 1])."""
        stats = self.norm_stats[resolve_unnorm_key(self.norm_stats, unnorm_key)]["action"]
        tokens = tokens.cpu().numpy() if isinstance(tokens, torch.Tensor) else np.asarray(tokens)
        normalized = tokens_to_normalized(tokens, self.config.action_vocab_size, self.config.n_action_bins)
        return unnormalize(normalized, stats)

    def predict_action(
        self,
        input_ids: torch.Tensor | Sequence[torch.Tensor],
        pixel_values: torch.Tensor,
        unnorm_key: str,
        attention_mask: torch.Tensor | None = None,
    ) -> np.ndarray:
        """``OpenVLAForActionPrediction.predict_action`` for a batch: float64 ``[B, 7]``, before gripper post-processing."""
        resolve_unnorm_key(self.norm_stats, unnorm_key)
        return self.decode_actions(self.predict_tokens(input_ids, pixel_values, attention_mask), unnorm_key)
