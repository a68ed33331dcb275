"""OpenVLA-7B: the shared Prismatic network with greedy action-token decoding.

Mirrors openvla/openvla ``prismatic/extern/hf/modeling_prismatic.py``
(``PrismaticForConditionalGeneration.forward``, ``OpenVLAForActionPrediction.predict_action``) on
``prismatic.modeling.PrismaticVLA``; it adds batched greedy decoding with left padding.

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

import importlib.util
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from transformers import DynamicCache

from libero_ivra.policies.openvla.actions import resolve_unnorm_key, tokens_to_normalized, unnormalize
from libero_ivra.policies.prismatic.config import OpenVLAConfig
from libero_ivra.policies.prismatic.modeling import PrismaticVLA

#: LIBERO actions are 7-D; the reference generates ``len(q01)`` = 7 tokens.
ACTION_TOKENS = 7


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


@dataclass
class MultimodalBatch:
    """Left-padded LLM inputs of a batch and where each sample's image patches start."""

    inputs_embeds: torch.Tensor  # [B, T, H]
    attention_mask: torch.Tensor  # [B, T], 0 on left padding
    position_ids: torch.Tensor  # [B, T], 0 on BOS
    visual_starts: torch.Tensor  # [B, 1], index of the first patch (right after BOS)


class OpenVLA(PrismaticVLA):
    """The OpenVLA policy network: the Prismatic network decoding 7 action tokens greedily.

    Batching is done internally by left padding.
    """

    def __init__(self, config: OpenVLAConfig, attn_implementation: str = "sdpa") -> None:
        super().__init__(config, attn_implementation)
        self.norm_stats: dict = dict(config.norm_stats)
        self.checkpoint_dir: Path | None = None
        self.numerics = "fast"

    def set_numerics(self, numerics: str) -> None:
        """``strict``: one sample per forward, FlashAttention-2 or eager; ``fast``: batched SDPA."""
        self.language_model.set_attn_implementation(numerics_attention(numerics, self.device))
        self.numerics = numerics

    # ------------------------------------------------------------------------ inputs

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
        with self._ivra_prefill(batch.visual_starts, tapped):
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
        with self._ivra_prefill(batch.visual_starts, tapped):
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
