"""The X-VLA model: Florence-2 encoder features -> soft-prompted transformer -> x0-predicting flow.

Sequence (``modeling_xvla.py:157-192``, ``soft_transformer.py:375-415``; xvla.md 5), g the DaViT
grid side and n = 1 + g*g tokens per view (pooled token first, then the patches row-major)::

    BART encoder:  [ agent view n tokens | text (64, pads included, all attended) ]
    transformer:   [ chunk action tokens | vlm_proj(encoder out) | aux_visual_proj(views 1..) ] + pos_emb
                   then the domain's soft prompts appended, fully bidirectional; only the first
                   ``chunk`` outputs are decoded.

The wrist view (and every padded empty view, as zero features) never passes the encoder: its
DaViT tokens go straight to the transformer as auxiliary tokens.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from libero_ivra.ivra import IVRAConfig, IVRAInjector, affinity_weights
from libero_ivra.policies.florence2.encoder import Florence2Encoder
from libero_ivra.policies.xvla.actions import postprocess, preprocess
from libero_ivra.policies.xvla.config import ACTION_DIM, XVLAConfig

#: Sequence offset of the agent view's first patch in the encoder (its pooled token sits at 0).
AGENT_PATCH_START = 1


def timestep_embedding(t: torch.Tensor, dim: int, max_period: int = 100) -> torch.Tensor:
    """``[B]`` -> ``[B, dim]``: ``[cos(t f), sin(t f)]``, ``f_k = exp(-ln(max_period) k / (dim/2))`` in t's
    dtype (``soft_transformer.py:183-209``)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(0, half, dtype=t.dtype, device=t.device) / half)
    args = t[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1)
    return emb


class DomainAwareLinear(nn.Module):
    """A linear layer per domain: ``W = fc[domain].view(in, out)``, ``y = x @ W + bias[domain]``
    (``soft_transformer.py:215-255``)."""

    def __init__(self, input_size: int, output_size: int, num_domains: int) -> None:
        super().__init__()
        self.input_size, self.output_size = input_size, output_size
        self.fc = nn.Embedding(num_domains, output_size * input_size)
        self.bias = nn.Embedding(num_domains, output_size)

    def forward(self, x: torch.Tensor, domain_id: torch.Tensor) -> torch.Tensor:
        b = domain_id.shape[0]
        weight = self.fc(domain_id).view(b, self.input_size, self.output_size)
        bias = self.bias(domain_id).view(b, 1, self.output_size)
        return torch.matmul(x, weight) + bias


def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """SDPA with no mask: every token sees every token (soft_transformer.py:147-153)."""
    return F.scaled_dot_product_attention(q, k, v)


def time_grid(steps: int) -> list[float]:
    """The t of each denoising call, ``i / steps`` for i = steps..1 (modeling_xvla.py:252-267)."""
    return [i / steps for i in range(steps, 0, -1)]


class Attention(nn.Module):
    """Fused-qkv multi-head self-attention with bias, SDPA, no mask (``soft_transformer.py:92-164``)."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads, self.head_dim = num_heads, dim // num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
        x = attend(q, k, v)
        return self.proj(x.transpose(1, 2).reshape(b, n, c))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU(approximate="tanh")
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class TransformerBlock(nn.Module):
    """Pre-LN: ``x + attn(LN x)``, ``x + mlp(LN x)``."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.attn = Attention(dim, num_heads)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class SoftPromptedTransformer(nn.Module):
    """X-VLA's action transformer with domain-aware linears and per-domain soft prompts."""

    def __init__(self, cfg: XVLAConfig) -> None:
        super().__init__()
        d, domains = cfg.hidden_size, cfg.num_domains
        self.dim_time, self.len_soft_prompts, self.hidden_size = cfg.dim_time, cfg.len_soft_prompts, d
        self.blocks = nn.ModuleList(TransformerBlock(d, cfg.num_heads, cfg.mlp_ratio) for _ in range(cfg.depth))
        if cfg.use_hetero_proj:
            self.vlm_proj = DomainAwareLinear(cfg.projection_dim, d, domains)
            self.aux_visual_proj = DomainAwareLinear(cfg.projection_dim, d, domains)
        else:
            self.vlm_proj = nn.Linear(cfg.projection_dim, d)
            self.aux_visual_proj = nn.Linear(cfg.projection_dim, d)
        self.hetero = cfg.use_hetero_proj
        self.pos_emb = nn.Parameter(torch.zeros(1, cfg.max_len_seq, d))
        self.norm = nn.LayerNorm(d)
        self.action_encoder = DomainAwareLinear(ACTION_DIM + cfg.dim_time + cfg.proprio_dim, d, domains)
        self.action_decoder = DomainAwareLinear(d, ACTION_DIM, domains)
        if cfg.len_soft_prompts > 0:
            self.soft_prompt_hub = nn.Embedding(domains, cfg.len_soft_prompts * d)

    def project(self, vlm_features: torch.Tensor, aux: torch.Tensor, domain_id: torch.Tensor) -> torch.Tensor:
        """``[vlm_proj(encoder out), aux_visual_proj(aux)]``: the same at every denoising step."""
        if self.hetero:
            return torch.cat([self.vlm_proj(vlm_features, domain_id), self.aux_visual_proj(aux, domain_id)], dim=1)
        return torch.cat([self.vlm_proj(vlm_features), self.aux_visual_proj(aux)], dim=1)

    def embed(self, x_t: torch.Tensor, proprio: torch.Tensor, t: torch.Tensor, context: torch.Tensor,
              domain_id: torch.Tensor) -> torch.Tensor:
        """The blocks' input: action tokens, projected context, + pos_emb, then the soft prompts."""
        b, chunk = x_t.shape[:2]
        time = timestep_embedding(t, self.dim_time).unsqueeze(1).expand(b, chunk, self.dim_time)
        tokens = torch.cat([x_t, proprio.unsqueeze(1).expand(b, chunk, proprio.shape[-1]), time], dim=-1)
        x = torch.cat([self.action_encoder(tokens, domain_id), context], dim=1)
        if x.shape[1] > self.pos_emb.shape[1]:
            raise ValueError(f"sequence length {x.shape[1]} exceeds max_len_seq={self.pos_emb.shape[1]}")
        x = x + self.pos_emb[:, : x.shape[1]]
        if self.len_soft_prompts > 0:
            x = torch.cat([x, self.soft_prompt_hub(domain_id).view(b, self.len_soft_prompts, self.hidden_size)], dim=1)
        return x

    def forward(self, x_t: torch.Tensor, proprio: torch.Tensor, t: torch.Tensor, context: torch.Tensor,
                domain_id: torch.Tensor) -> torch.Tensor:
        """The predicted clean chunk ``[B, chunk, 20]``."""
        x = self.embed(x_t, proprio, t, context, domain_id)
        for block in self.blocks:
            x = block(x)
        return self.action_decoder(self.norm(x[:, : x_t.shape[1]]), domain_id)


@dataclass
class Encoded:
    """What the denoising steps reuse: encoder output ``[B, n + L, d]`` and aux tokens ``[B, (V-1) n, d]``."""

    vlm_features: torch.Tensor
    aux_visual_inputs: torch.Tensor


class XVLA(nn.Module):
    """X-VLA inference model (``XVLAModel``, modeling_xvla.py)."""

    def __init__(self, config: XVLAConfig) -> None:
        super().__init__()
        self.config = config
        self.vlm = Florence2Encoder(config.vision, config.text)
        self.transformer = SoftPromptedTransformer(config)
        self.ivra = IVRAConfig()
        self._injector: IVRAInjector | None = None

    @property
    def dtype(self) -> torch.dtype:
        return self.transformer.pos_emb.dtype

    def configure_ivra(self, ivra: IVRAConfig) -> None:
        """Install (or, when disabled, remove) IVRA on the BART encoder's layers."""
        if ivra.spans != "patches":  # one view in the encoder, its pooled token first: only the patches
            raise ValueError(f"X-VLA mixes the agent view's patch tokens (spans = \"patches\"), got spans = {ivra.spans!r}")
        self._injector, self.ivra = self.vlm.install_ivra(self._injector, ivra, "X-VLA")

    def grid(self, height: int, width: int) -> tuple[int, int]:
        """The DaViT feature map of an ``height x width`` input (strides and paddings of the convs)."""
        v = self.config.vision
        for k, s, p in zip(v["patch_size"], v["patch_stride"], v["patch_padding"]):
            height, width = (height + 2 * p - k) // s + 1, (width + 2 * p - k) // s + 1
        return height, width

    def image_features(self, pixel_values: torch.Tensor, image_mask: torch.Tensor,
                       capture: str | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``[B, V, 3, H, W]`` -> tokens ``[B, V, n, d]``, invalid views zero (``forward_vlm``: only valid
        views are encoded); with ``capture``, the agent view's patch features ``[B, g*g, C]`` of that pass."""
        b, v = pixel_values.shape[:2]
        flat_mask = image_mask.reshape(-1).to(torch.bool)
        if not bool(image_mask[:, 0].all()):
            raise ValueError("the first view must be valid in every sample")
        valid = pixel_values.flatten(0, 1)[flat_mask].to(self.dtype)
        if capture is None:
            feats, patches = self.vlm.encode_images(valid), None
        else:
            with self.vlm.capture_vision(capture) as captured:
                feats = self.vlm.encode_images(valid)
            (valid_patches,) = captured
            patches = valid_patches.new_zeros((b * v, *valid_patches.shape[1:]))
            patches[flat_mask] = valid_patches
            patches = patches.view(b, v, *valid_patches.shape[1:])[:, 0]
        tokens = feats.new_zeros((b * v, *feats.shape[1:]))
        tokens[flat_mask] = feats
        return tokens.view(b, v, *feats.shape[1:]), patches

    def encoder_inputs(self, tokens: torch.Tensor, input_ids: torch.Tensor) -> torch.Tensor:
        """``[agent view tokens | text embeddings]`` (``get_input_embeddings`` = ``shared``, unscaled)."""
        return torch.cat([tokens[:, 0], self.vlm.embed(input_ids).to(tokens.dtype)], dim=1)

    @contextmanager
    def _ivra_context(self, patches: torch.Tensor | None) -> Iterator[None]:
        if self._injector is None or patches is None:
            yield
            return
        weights = affinity_weights(patches[:, None], clip_negative=self.ivra.clip_negative)
        starts = torch.full((patches.shape[0], 1), AGENT_PATCH_START, dtype=torch.long)
        with self._injector.visual_tokens(starts, weights):
            yield

    def encode(self, pixel_values: torch.Tensor, image_mask: torch.Tensor, input_ids: torch.Tensor) -> Encoded:
        """The encoder over the agent view and the text, all positions attended (the reference's all-ones
        mask, passed as None); the other views as aux tokens. IVRA, when on, mixes the agent view's
        patch tokens inside the encoder."""
        capture = self.ivra.source if self._injector is not None else None
        tokens, patches = self.image_features(pixel_values, image_mask, capture)
        with self._ivra_context(patches):
            features = self.vlm.encode(self.encoder_inputs(tokens, input_ids), None)
        aux = tokens[:, 1:].reshape(tokens.shape[0], -1, tokens.shape[-1])
        return Encoded(features, aux)

    def denoise(self, enc: Encoded, proprio: torch.Tensor, domain_id: torch.Tensor, noise: torch.Tensor,
                steps: int | None = None) -> torch.Tensor:
        """``generate_actions``' loop (modeling_xvla.py:231-267): t = i/steps for i = steps..1,
        ``x_t = x1 t + a (1 - t)`` with ``a`` the previous x0 prediction (0 first), gripper dims zeroed
        in x_t and proprio; the last prediction, gripper through a sigmoid, is the chunk."""
        steps = max(1, int(steps or self.config.num_denoising_steps))  # generate_actions: max(1, int(steps))
        x1 = noise.to(self.dtype)
        b = x1.shape[0]
        context = self.transformer.project(enc.vlm_features, enc.aux_visual_inputs, domain_id)
        proprio = proprio.to(self.dtype)
        action = torch.zeros_like(x1)
        for time in time_grid(steps):
            t = torch.full((b,), time, device=x1.device, dtype=self.dtype)
            x_t = x1 * t.view(-1, 1, 1) + action * (1 - t).view(-1, 1, 1)
            proprio_m, x_t_m = preprocess(proprio, x_t)
            action = self.transformer(x_t_m, proprio_m, t, context, domain_id)
        return postprocess(action)

    @torch.no_grad()
    def forward(self, pixel_values: torch.Tensor, image_mask: torch.Tensor, input_ids: torch.Tensor,
                proprio: torch.Tensor, domain_id: torch.Tensor, noise: torch.Tensor,
                steps: int | None = None) -> torch.Tensor:
        """One chunk per sample ``[B, chunk, 20]`` (model space, before the env conversion)."""
        return self.denoise(self.encode(pixel_values, image_mask, input_ids), proprio, domain_id, noise, steps)
