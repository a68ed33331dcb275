"""OpenVLA-OFT (Kim et al. 2025) for LIBERO: an 8-step action chunk decoded in parallel.

Mirrors moojink/openvla-oft at 213c5ff: ``prismatic/extern/hf/modeling_prismatic.py``
(``predict_action`` on the L1-regression path: ``_prepare_input_for_action_prediction``,
``_process_proprio_features``, ``_build_multimodal_attention``,
``_regression_or_discrete_prediction``), ``prismatic/models/projectors.py`` (``ProprioProjector``)
and ``prismatic/models/action_heads.py`` (``L1RegressionActionHead``), on the shared
``prismatic.modeling.PrismaticVLA``.

One sample's sequence (oft.md 5), positions for a prompt of L ids (BOS and "▁" included)::

    [BOS] [image 0: 256 patches] [image 1: 256] [proprio] [prompt ids after BOS] [56 zeros] [stop]
    0     1 ..                   257 ..         513       514 .. 512 + L         ..         569 + L

The 56 action placeholders (7 dimensions x 8 steps) are exact zero embeddings (the reference
multiplies their embeddings by zero; positions enter only through RoPE), the stop token keeps
its embedding. There is one language-model forward: no generation, no KV cache, no lm_head
logits (``language_model.model`` is called; the lm_head stays in the checkpoint). The head
reads the final-norm hidden states at rows ``[p, p + 56)``, ``p = 512 + L`` the position of the
prompt's last token: one position left of the placeholders, as the released heads were trained
(``finetune.py`` takes ``last_hidden_states[:, num_patches:-1]``; moojink/openvla-oft #44).

Attention is bidirectional over every token. That is what the reference runs: its transformers
fork changes ``LlamaSdpaAttention`` to ``is_causal=False``, and with sdpa, an all-ones mask and no
cache transformers 4.40.1 hands the layers no mask at all (oft.md 6). transformers 5 builds a
causal mask inside ``LlamaModel.forward`` unless given a 4D one, so the model passes a
materialised bidirectional mask over the real tokens (pad key columns masked) and marks every
attention layer non-causal. ``bidirectional=False`` builds the causal model that stock
transformers (and the fork's eager and FA2 paths) would run; it exists to show the difference
(up to 1.38 on the tiny golden fixture's normalised chunk).

Numerics (``set_numerics``): ``strict`` runs every sample in a forward of its own (vision,
projector, LLM, head), as the reference does (``predict_action`` handles batch 1 only), so a
sample's chunk is bit-identical whatever else is in the batch; ``fast`` runs one right-padded
batch (pad positions masked as keys, each sample's head rows read at its own offset).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn
from transformers.masking_utils import create_bidirectional_mask

from libero_ivra.policies.oft.actions import ACTION_DIM, PROPRIO_DIM
from libero_ivra.policies.prismatic.config import OpenVLAConfig
from libero_ivra.policies.prismatic.modeling import PrismaticVLA
from libero_ivra.presets import NUMERICS_MODES

#: NUM_ACTIONS_CHUNK of the LIBERO constants (prismatic/vla/constants.py).
NUM_ACTIONS_CHUNK = 8
ACTION_PLACEHOLDERS = ACTION_DIM * NUM_ACTIONS_CHUNK
#: STOP_INDEX (constants.py): ``</s>``, appended after the placeholders.
STOP_TOKEN_ID = 2


class ProprioProjector(nn.Module):
    """The robot state as one LLM token: Linear(8, D), GELU, Linear(D, D)."""

    def __init__(self, proprio_dim: int, llm_dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(proprio_dim, llm_dim, bias=True)
        self.act_fn1 = nn.GELU()
        self.fc2 = nn.Linear(llm_dim, llm_dim, bias=True)

    def forward(self, proprio: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act_fn1(self.fc1(proprio)))


class MLPResNetBlock(nn.Module):
    """``x + ReLU(Linear(LayerNorm(x)))``."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.ffn = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim), nn.ReLU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.ffn(x)


class MLPResNet(nn.Module):
    """LayerNorm, Linear, ReLU, residual blocks, LayerNorm, Linear (LayerNorm eps 1e-5)."""

    def __init__(self, num_blocks: int, input_dim: int, hidden_dim: int, output_dim: int) -> None:
        super().__init__()
        self.layer_norm1 = nn.LayerNorm(input_dim)
        self.fc1 = nn.Linear(input_dim, hidden_dim)
        self.relu = nn.ReLU()
        self.mlp_resnet_blocks = nn.ModuleList([MLPResNetBlock(hidden_dim) for _ in range(num_blocks)])
        self.layer_norm2 = nn.LayerNorm(hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, output_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.relu(self.fc1(self.layer_norm1(x)))
        for block in self.mlp_resnet_blocks:
            x = block(x)
        return self.fc2(self.layer_norm2(x))


class L1RegressionActionHead(nn.Module):
    """The 56 head rows ``[B, 56, D]`` -> the normalised chunk ``[B, 8, 7]``: action step k reads
    rows 7k .. 7k + 6 concatenated, through a two-block MLPResNet."""

    def __init__(self, input_dim: int, hidden_dim: int) -> None:
        super().__init__()
        self.model = MLPResNet(num_blocks=2, input_dim=input_dim * ACTION_DIM, hidden_dim=hidden_dim, output_dim=ACTION_DIM)

    def forward(self, actions_hidden_states: torch.Tensor) -> torch.Tensor:
        return self.model(actions_hidden_states.reshape(actions_hidden_states.shape[0], NUM_ACTIONS_CHUNK, -1))


@dataclass
class OFTBatch:
    """Right-padded LLM inputs of a batch."""

    inputs_embeds: torch.Tensor  # [B, T, H]
    attention_mask: torch.Tensor  # [B, T], 0 on right padding
    head_starts: torch.Tensor  # [B], the first head row: the prompt's last token
    visual_starts: torch.Tensor  # [B, N], each image's first patch


@dataclass
class OFTOutput:
    normalized_actions: torch.Tensor  # [B, 8, 7]
    actions_hidden_states: torch.Tensor  # [B, 56, H], the head's input rows
    hidden_states: tuple[torch.Tensor, ...] | None = None  # the LLM's, when asked for


class OpenVLAOFT(PrismaticVLA):
    """The OpenVLA-OFT network: Prismatic on N images, a proprio token, parallel L1 decoding."""

    def __init__(self, config: OpenVLAConfig, bidirectional: bool = True) -> None:
        super().__init__(config, attn_implementation="sdpa")
        hidden = self.language_model.config.hidden_size
        self.proprio_projector = ProprioProjector(PROPRIO_DIM, hidden)
        self.action_head = L1RegressionActionHead(hidden, hidden)
        self.bidirectional = bidirectional
        if bidirectional:
            for layer in self.language_model.model.layers:
                layer.self_attn.is_causal = False
        self.numerics = "strict"

    def set_numerics(self, numerics: str) -> None:
        """``strict``: one sample per forward; ``fast``: one right-padded batch. Both sdpa."""
        if numerics not in NUMERICS_MODES:
            raise ValueError(f"numerics must be 'strict' or 'fast', got {numerics!r}")
        self.numerics = numerics

    # ------------------------------------------------------------------------ inputs

    def llm_inputs(self, seqs: Sequence[torch.Tensor], patches: torch.Tensor, proprio_tokens: torch.Tensor) -> OFTBatch:
        """``[BOS, patches, proprio, prompt after BOS, 56 zeros, stop]`` per sample, right-padded.

        seqs: prompts with BOS first and "▁" last; patches ``[B, N * 256, H]``; proprio_tokens ``[B, H]``.
        """
        if not len(seqs) == patches.shape[0] == proprio_tokens.shape[0]:
            raise ValueError(f"{len(seqs)} prompts, {patches.shape[0]} image sets and {proprio_tokens.shape[0]} states")
        embed = self.language_model.get_input_embeddings()
        stop = torch.tensor([STOP_TOKEN_ID], device=self.device, dtype=torch.long)
        rows = []
        for s, p, q in zip(seqs, patches, proprio_tokens):
            tokens = embed(torch.cat([s, stop]))
            placeholders = tokens.new_zeros(ACTION_PLACEHOLDERS, tokens.shape[1])
            rows.append(torch.cat([tokens[:1], p, q[None], tokens[1:-1], placeholders, tokens[-1:]]))
        total = max(r.shape[0] for r in rows)
        mask = torch.zeros(len(rows), total, dtype=torch.long, device=self.device)
        for b, r in enumerate(rows):
            mask[b, : r.shape[0]] = 1
        n_images = patches.shape[1] // self.vision_backbone.num_patches
        starts = 1 + self.vision_backbone.num_patches * torch.arange(n_images, device=self.device)
        return OFTBatch(
            inputs_embeds=torch.stack([nn.functional.pad(r, (0, 0, 0, total - r.shape[0])) for r in rows]),
            attention_mask=mask,
            head_starts=torch.tensor([patches.shape[1] + s.numel() for s in seqs], device=self.device),
            visual_starts=starts.expand(len(rows), -1),
        )

    def _language_model_mask(self, batch: OFTBatch) -> torch.Tensor:
        """The 4D bidirectional mask over the real tokens; the 2D mask (made causal inside) for the causal build."""
        if not self.bidirectional:
            return batch.attention_mask
        return create_bidirectional_mask(config=self.language_model.config, inputs_embeds=batch.inputs_embeds,
                                         attention_mask=batch.attention_mask, allow_is_bidirectional_skip=False)

    # ----------------------------------------------------------------------- forward

    @torch.inference_mode()
    def forward(
        self,
        input_ids: torch.Tensor | Sequence[torch.Tensor],
        pixel_values: torch.Tensor,
        proprio: torch.Tensor,
        attention_mask: torch.Tensor | None = None,
        output_hidden_states: bool = False,
    ) -> OFTOutput:
        """One batched pass (of the numerics mode nothing applies here): normalised chunks ``[B, 8, 7]``.

        input_ids: the prompts (see ``PrismaticVLA``), "▁" appended where not already last;
        pixel_values ``[B, 6 N, 224, 224]``; proprio ``[B, 8]``, normalised.
        """
        seqs = self._with_empty_token(self._sequences(input_ids, attention_mask))
        patches, tapped = self.embed_images(pixel_values, self._ivra_taps())
        proprio_tokens = self.proprio_projector(proprio.to(self.device, self.dtype))
        batch = self.llm_inputs(seqs, patches, proprio_tokens)
        positions = torch.arange(batch.inputs_embeds.shape[1], device=self.device)[None].expand(len(seqs), -1)
        with self._ivra_prefill(batch.visual_starts, tapped):
            out = self.language_model.model(
                inputs_embeds=batch.inputs_embeds,
                attention_mask=self._language_model_mask(batch),
                position_ids=positions,
                use_cache=False,
                output_hidden_states=output_hidden_states,
            )
        rows = batch.head_starts[:, None] + torch.arange(ACTION_PLACEHOLDERS, device=self.device)
        head_input = out.last_hidden_state[torch.arange(len(seqs), device=self.device)[:, None], rows]
        return OFTOutput(self.action_head(head_input), head_input, out.hidden_states if output_hidden_states else None)

    def predict_normalized(
        self,
        input_ids: torch.Tensor | Sequence[torch.Tensor],
        pixel_values: torch.Tensor,
        proprio: torch.Tensor,
        attention_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Normalised chunks ``[B, 8, 7]`` in the numerics mode: strict samples one forward each."""
        if self.numerics == "fast":
            return self(input_ids, pixel_values, proprio, attention_mask).normalized_actions
        seqs = self._sequences(input_ids, attention_mask)
        return torch.cat([self([s], pixel_values[b : b + 1], proprio[b : b + 1]).normalized_actions
                          for b, s in enumerate(seqs)])
