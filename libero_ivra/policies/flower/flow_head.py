"""FLOWER's flow-matching action head (the "Flow Transformer").

Follows FVC flower/models/networks/transformers.py (``FlowBlock``, ``FlowerAttention``,
``FlowerCrossAttention``, ``SwiGlu``, ``TimestepEmbedder``, ``FreqEmbedder``,
``SharedAdaLNController``) and ``FLOWERVLA.dit_forward`` in flower/models/flower.py, restricted
to what the LIBERO checkpoints run: the ``eef_delta`` action type, cross-attention to the VLM
tokens, RoPE self-attention, no proprioception, no readout token.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from libero_ivra.policies.flower.config import FlowerConfig

#: Parameter-free LayerNorm epsilon of FVC ``stateless_norm``.
STATELESS_EPS = 1e-6
#: RMSNorm epsilon (timm ``RmsNorm`` as used by FVC, default eps).
RMS_EPS = 1e-6


def stateless_norm(x: torch.Tensor) -> torch.Tensor:
    """LayerNorm without parameters over the last dim (biased variance, eps 1e-6)."""
    mean = x.mean(dim=-1, keepdim=True)
    var = x.var(dim=-1, keepdim=True, unbiased=False)
    return (x - mean) / torch.sqrt(var + STATELESS_EPS)


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """adaLN modulation ``x * (1 + scale) + shift`` with per-sample ``[B, D]`` signals."""
    return x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


def rope_tables(head_dim: int, max_len: int, theta: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``precompute_freqs_1d``: cos and sin ``[max_len, head_dim / 2]`` with ``theta ** (-2i / d)``."""
    freqs = theta ** (-torch.arange(0, head_dim, 2).float() / head_dim)
    angles = torch.arange(max_len).float().unsqueeze(1) * freqs.unsqueeze(0)
    return angles.cos(), angles.sin()


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate the two halves of the head dim (``apply_rotary_pos_emb``), positions ``0..T-1``."""
    t = x.size(-2)
    cos, sin = cos[:t], sin[:t]
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat([x1 * cos - x2 * sin, x2 * cos + x1 * sin], dim=-1)


class FlowerSelfAttention(nn.Module):
    """Causal self-attention over the action tokens: qkv without bias, per-head QK-RMSNorm, RoPE.

    The RoPE tables are buffers (``cos``, ``sin``) so that released checkpoints restore theirs
    (they may disagree with ``rope_theta``; flower.md 1.4). The released code passes an explicit
    causal mask together with ``is_causal=True``; the intended behaviour, plain causal
    attention, is what runs here.
    """

    def __init__(self, dim: int, n_heads: int, max_len: int, theta: float) -> None:
        super().__init__()
        self.n_heads = n_heads
        self.head_dim = dim // n_heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=False)
        self.proj = nn.Linear(dim, dim, bias=False)
        self.q_norm = nn.RMSNorm(self.head_dim, eps=RMS_EPS)
        self.k_norm = nn.RMSNorm(self.head_dim, eps=RMS_EPS)
        cos, sin = rope_tables(self.head_dim, max_len, theta)
        self.register_buffer("cos", cos)
        self.register_buffer("sin", sin)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, c = x.shape
        q, k, v = self.qkv(x).reshape(b, t, 3, self.n_heads, self.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
        q = apply_rope(self.q_norm(q), self.cos, self.sin)
        k = apply_rope(self.k_norm(k), self.cos, self.sin)
        out = F.scaled_dot_product_attention(q, k, v, is_causal=True, scale=self.head_dim**-0.5)
        return self.proj(out.transpose(1, 2).reshape(b, t, c))


class FlowerCrossAttention(nn.Module):
    """Cross-attention from the action tokens to the VLM context: no bias, QK-RMSNorm, no RoPE.

    ``context_mask`` (``[B, L]``, True = attend) masks padded prompt tokens in batched calls;
    the released code has no mask (its batch of one has no padding).
    """

    def __init__(self, dim: int, n_heads: int) -> None:
        super().__init__()
        self.n_heads = n_heads
        self.head_dim = dim // n_heads
        self.q_proj = nn.Linear(dim, dim, bias=False)
        self.k_proj = nn.Linear(dim, dim, bias=False)
        self.v_proj = nn.Linear(dim, dim, bias=False)
        self.proj = nn.Linear(dim, dim, bias=False)
        self.q_norm = nn.RMSNorm(self.head_dim, eps=RMS_EPS)
        self.k_norm = nn.RMSNorm(self.head_dim, eps=RMS_EPS)

    def forward(self, x: torch.Tensor, context: torch.Tensor, context_mask: torch.Tensor | None) -> torch.Tensor:
        b, t, c = x.shape
        s = context.shape[1]
        q = self.q_norm(self.q_proj(x).reshape(b, t, self.n_heads, self.head_dim).transpose(1, 2))
        k = self.k_norm(self.k_proj(context).reshape(b, s, self.n_heads, self.head_dim).transpose(1, 2))
        v = self.v_proj(context).reshape(b, s, self.n_heads, self.head_dim).transpose(1, 2)
        mask = None if context_mask is None else context_mask[:, None, None, :]
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, scale=self.head_dim**-0.5)
        return self.proj(out.transpose(1, 2).reshape(b, t, c))


class SwiGLU(nn.Module):
    """``proj(silu(fc1(x)) * fc2(x))``, all without bias (FVC ``SwiGlu``)."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden, bias=False)
        self.fc2 = nn.Linear(dim, hidden, bias=False)
        self.proj = nn.Linear(hidden, dim, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(F.silu(self.fc1(x)) * self.fc2(x))


class FlowBlock(nn.Module):
    """One FlowBlock (``FlowBlock.forward`` with cross-attention and the global adaLN).

    ``x1 = x + gate_msa * SA(mod(norm1(x)))``; ``x2 = x1 + CA(norm2(x1), ctx)``;
    ``out = x2 + gate_mlp * MLP(mod(norm3(x2)))``. The six signals are this block's
    ``adaLN_modulation(c)`` plus the shared controller's first six chunks.
    """

    def __init__(self, cfg: FlowerConfig) -> None:
        super().__init__()
        dim = cfg.dit_dim
        self.norm1 = nn.RMSNorm(dim, eps=RMS_EPS)
        self.norm2 = nn.RMSNorm(dim, eps=RMS_EPS)
        self.norm3 = nn.RMSNorm(dim, eps=RMS_EPS)
        self.self_attn = FlowerSelfAttention(dim, cfg.n_heads, cfg.query_seq_len, cfg.rope_theta)
        self.cross_attn = FlowerCrossAttention(dim, cfg.n_heads)
        self.mlp = SwiGLU(dim, cfg.mlp_hidden)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, cfg.lora_dim), nn.Linear(cfg.lora_dim, 6 * dim))

    def forward(
        self,
        x: torch.Tensor,
        c: torch.Tensor,
        context: torch.Tensor,
        context_mask: torch.Tensor | None,
        global_signals: tuple[torch.Tensor, ...],
    ) -> torch.Tensor:
        own = self.adaLN_modulation(c).chunk(6, dim=1)
        shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp = (a + g for a, g in zip(own, global_signals))
        x = x + gate_msa.unsqueeze(1) * self.self_attn(modulate(self.norm1(x), shift_msa, scale_msa))
        x = x + self.cross_attn(self.norm2(x), context, context_mask)
        return x + gate_mlp.unsqueeze(1) * self.mlp(modulate(self.norm3(x), shift_mlp, scale_mlp))


class SinusoidalEmbedder(nn.Module):
    """Sinusoidal features ``[cos, sin]`` then MLP(256 -> D -> D) with SiLU.

    ``TimestepEmbedder``: frequencies ``1000 * exp(-ln(10000) i / 128)``.
    ``FreqEmbedder`` (control frequency): ``exp(-ln(1000) i / 128)``, no factor.
    """

    def __init__(self, dim: int, max_period: float, factor: float, features: int = 256) -> None:
        super().__init__()
        self.features = features
        self.max_period = max_period
        self.factor = factor
        self.mlp = nn.Sequential(nn.Linear(features, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.features // 2
        freqs = self.factor * torch.exp(-math.log(self.max_period) * torch.arange(half, device=t.device).float() / half)
        args = t.float()[:, None] * freqs[None]
        emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
        return self.mlp(emb.to(self.mlp[0].weight.dtype))


class SharedAdaLN(nn.Module):
    """``SharedAdaLNController`` of the action type: SiLU -> Linear(D -> 9D, no bias), 9 chunks."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.linear = nn.Linear(dim, 9 * dim, bias=False)

    def forward(self, c: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return self.linear(F.silu(c)).chunk(9, dim=-1)


class ActionEncoder(nn.Module):
    """timm ``Mlp(7 -> D -> D)`` with exact GELU (``action_encoders['eef_delta']``)."""

    def __init__(self, action_dim: int, dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(action_dim, dim)
        self.fc2 = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class FlowHead(nn.Module):
    """The velocity field ``v(z, t | context)`` of FLOWER's rectified flow.

    ``project_context`` is ``cond_linear(cond_norm(features))``; it does not depend on t, so the
    sampler computes it once per chunk instead of once per step as ``dit_forward`` does.
    """

    def __init__(self, cfg: FlowerConfig) -> None:
        super().__init__()
        dim = cfg.dit_dim
        self.frequency = cfg.frequency
        self.cond_norm = nn.RMSNorm(cfg.context_dim, eps=RMS_EPS)
        self.cond_linear = nn.Linear(cfg.context_dim, dim, bias=False)
        self.t_embedder = SinusoidalEmbedder(dim, max_period=10000.0, factor=1000.0)
        self.frequency_embedder = SinusoidalEmbedder(dim, max_period=1000.0, factor=1.0)
        self.global_adaln = SharedAdaLN(dim)
        self.action_encoder = ActionEncoder(cfg.action_dim, dim)
        self.action_decoder = nn.Linear(dim, cfg.action_dim)
        self.blocks = nn.ModuleList(FlowBlock(cfg) for _ in range(cfg.n_layers))

    def project_context(self, features: torch.Tensor) -> torch.Tensor:
        return self.cond_linear(self.cond_norm(features))

    def conditioning(self, t: torch.Tensor) -> torch.Tensor:
        """``global_cond = stateless_norm(t_emb) + stateless_norm(freq_emb)``.

        The proprio term ``stateless_norm(zeros)`` of the released code is exactly zero and is
        left out (``use_proprio: false``).
        """
        freq = self.frequency_embedder(torch.full_like(t, self.frequency, dtype=torch.float32))
        return stateless_norm(self.t_embedder(t)) + stateless_norm(freq)

    def forward(
        self, z: torch.Tensor, t: torch.Tensor, context: torch.Tensor, context_mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``z [B, T, 7]``, ``t [B]``, projected ``context [B, L, D]`` -> velocity ``[B, T, 7]``."""
        c = self.conditioning(t)
        signals = self.global_adaln(c)[:6]
        x = self.action_encoder(z)
        for block in self.blocks:
            x = block(x, c, context, context_mask, signals)
        return self.action_decoder(x)
