"""SmolVLA (Shukor et al., 2025; LeRobot's ``smolvla``) on transformers' native SmolVLM classes.

Module tree and names follow LeRobot's (``lerobot@v0.4.4:src/lerobot/policies/smolvla/``, M =
``modeling_smolvla.py``, X = ``smolvlm_with_expert.py``), so the checkpoint's keys load as they
are, under ``model.``:

- ``vlm_with_expert.vlm.model``: transformers' ``SmolVLMModel`` (SigLIP-style ``vision_model``,
  pixel-shuffle ``connector``, Llama ``text_model`` truncated to ``num_vlm_layers``); the unused
  ``lm_head`` is not built.
- ``vlm_with_expert.lm_expert``: a Llama model of width ``expert_width_multiplier`` x the text
  width, without token embeddings; its cross-attention layers' k/v take the VLM's k/v width.
- ``state_proj``, ``action_in_proj``, ``action_out_proj``, ``action_time_mlp_in/out``.

The decoder layers are never called as modules (X :403-498): the layer loop here calls their
pieces, as the reference does, with SmolVLA's own RoPE (base 10000 whatever ``rope_theta`` says,
half-split layout, float32; X :28-51) and its eager attention (q, k in float32, masked logits at
``finfo(float32).min``; X :504-549).

Inference (M :800-903): one prefix pass ``[images 64 tokens each, language, state]`` through the
VLM fills a KV cache (keys after RoPE); then ``num_steps`` Euler steps, each an expert-only pass
over the 50 action tokens: even expert layers self-attend over ``[cached prefix k/v, own k/v]``,
odd ones cross-attend to the cache through their own k/v projections, with query positions
restarting at 0. IVRA mixes the visual tokens in the prefix pass's layer loop only; the change
reaches the expert through the KV cache of the layers from the mixed one on.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn
from transformers import AutoModel, SmolVLMModel
from transformers.models.smolvlm.modeling_smolvlm import SmolVLMVisionEmbeddings

from libero_ivra.policies.lerobot.images import resize_with_pad
from libero_ivra.policies.lerobot.masks import make_att_2d_masks, position_ids
from libero_ivra.policies.lerobot.sampling import euler_sample, sinusoidal_time_embedding
from libero_ivra.policies.smolvla.config import SmolVLAConfig, get_intermediate_size

#: A hook that may replace a hidden state of the prefix pass: ``(layer, point, hidden) -> hidden``.
PrefixHook = Callable[[int, str, torch.Tensor], torch.Tensor]
#: The points of a decoder layer where a prefix hook is called (IVRA's positions).
POINTS = ("P0", "P1", "P2", "P3", "P4", "output")


def apply_rope(x: torch.Tensor, positions: torch.Tensor, max_wavelength: float = 10_000) -> torch.Tensor:
    """RoPE of ``x [B, L, H, D]`` at ``positions [B, L]``, half-split layout, in float32 (X :28-51)."""
    d_half = x.shape[-1] // 2
    dtype = x.dtype
    x = x.to(torch.float32)
    freq_exponents = (2.0 / x.shape[-1]) * torch.arange(d_half, dtype=torch.float32, device=x.device)
    timescale = max_wavelength ** freq_exponents
    radians = positions[..., None].to(torch.float32) / timescale[None, None, :].to(torch.float32)
    radians = radians[..., None, :]
    sin, cos = torch.sin(radians), torch.cos(radians)
    x1, x2 = x.split(d_half, dim=-1)
    out = torch.empty_like(x)
    out[..., :d_half] = x1 * cos - x2 * sin
    out[..., d_half:] = x2 * cos + x1 * sin
    return out.to(dtype)


def eager_attention(mask: torch.Tensor, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, n_heads: int) -> torch.Tensor:
    """``q [B, Lq, H, D]``, ``k, v [B, Lk, KVH, D]``, bool ``mask [B, Lq, Lk]`` -> ``[B, Lq, H*D]`` (X :504-549)."""
    batch, length, kv_heads, head_dim = k.shape
    groups = n_heads // kv_heads
    k = k[:, :, :, None, :].expand(batch, length, kv_heads, groups, head_dim).reshape(batch, length, n_heads, head_dim)
    v = v[:, :, :, None, :].expand(batch, length, kv_heads, groups, head_dim).reshape(batch, length, n_heads, head_dim)
    q = q.to(torch.float32).transpose(1, 2)
    k = k.to(torch.float32).transpose(1, 2)
    weights = torch.matmul(q, k.transpose(2, 3))
    weights *= head_dim ** -0.5
    weights = torch.where(mask[:, None, :, :], weights, torch.finfo(torch.float32).min)
    probs = F.softmax(weights, dim=-1).to(v.dtype)
    out = torch.matmul(probs, v.permute(0, 2, 1, 3)).permute(0, 2, 1, 3)
    return out.reshape(batch, -1, n_heads * head_dim)


@dataclass
class PrefixCache:
    """The prefix pass's result: per layer the keys (after RoPE) and values ``[B, P, KVH, D]``, the pad mask,
    and (when asked for) every layer's input and the last layer's output ``hidden[l]``."""

    keys: list[torch.Tensor]
    values: list[torch.Tensor]
    pad_masks: torch.Tensor
    hidden: list[torch.Tensor] = field(default_factory=list)


def reference_position_ids(side: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """The vision tower's position ids for a full ``side x side`` patch grid, as transformers 4.57 computes them.

    LeRobot pins transformers < 5, whose ``SmolVLMVisionEmbeddings`` (modeling_smolvlm.py, 4.57.6)
    buckets ``arange(n, dtype=pixel dtype) / n * (1 - 1e-6)`` against ``arange(1/side, 1, 1/side)``.
    In float32 every coordinate but 0 lands one bucket low, so the rows and columns of positions
    read ``0, 0, 1, ..., side - 2``; in bfloat16 ``1 - 1e-6`` rounds to 1 and they read
    ``0, 1, ..., side - 1``. transformers 5 always gives the latter; here the reference's rule holds,
    for the dtype the tower runs in (the fixture, float32 on CPU, shows the shifted ids).
    """
    boundaries = torch.arange(1 / side, 1.0, 1 / side, device=device)
    indices = torch.arange(side, device=device, dtype=dtype)
    coords = indices / torch.tensor(side, device=device) * (1 - 1e-6)
    bucket = torch.bucketize(coords, boundaries, right=True)
    return (bucket[:, None] * side + bucket[None, :]).flatten()


def scale_image_embedding(emb: torch.Tensor) -> torch.Tensor:
    """Image tokens x sqrt(D), the factor a tensor in the embedding's dtype (M :658)."""
    return emb * torch.tensor(emb.shape[-1] ** 0.5, dtype=emb.dtype, device=emb.device)


def scale_language_embedding(emb: torch.Tensor) -> torch.Tensor:
    """Language tokens x sqrt(D), the factor a Python float (M :684)."""
    return emb * math.sqrt(emb.shape[-1])


def cross_attention_positions(positions: torch.Tensor) -> torch.Tensor:
    """Query positions of a cross-attention expert layer: restarted at 0 (X :365-367)."""
    return positions - positions.min(dim=1, keepdim=True).values


class ReferenceVisionEmbeddings(SmolVLMVisionEmbeddings):
    """``SmolVLMVisionEmbeddings`` with transformers 4.57's position ids (``reference_position_ids``),
    for full images (SmolVLA passes no patch mask); same parameters and names."""

    def forward(self, pixel_values: torch.Tensor, patch_attention_mask: torch.Tensor | None = None) -> torch.Tensor:
        if patch_attention_mask is not None and not bool(patch_attention_mask.all()):
            raise ValueError("SmolVLA's vision tower runs on full images only")
        embeddings = self.patch_embedding(pixel_values).flatten(2).transpose(1, 2)
        side = pixel_values.shape[-1] // self.patch_size
        if pixel_values.shape[-2] != pixel_values.shape[-1] or side != self.num_patches_per_side:
            raise ValueError(f"SmolVLA's vision tower takes {self.image_size} x {self.image_size} images, "
                             f"got {tuple(pixel_values.shape[-2:])}")
        ids = reference_position_ids(side, pixel_values.dtype, pixel_values.device)
        return embeddings + self.position_embedding(ids)[None]


class VLMHolder(nn.Module):
    """``vlm``: holds the SmolVLM model under LeRobot's name ``vlm.model`` (its ``lm_head`` is not built)."""

    def __init__(self, config) -> None:
        super().__init__()
        self.model = SmolVLMModel(config)
        self.model.vision_model.embeddings = ReferenceVisionEmbeddings(config.vision_config)


class SmolVLMWithExpert(nn.Module):
    """The VLM and the action expert (X :61-180), without any forward of their own layers."""

    def __init__(self, cfg: SmolVLAConfig, vlm_config) -> None:
        super().__init__()
        self.vlm = VLMHolder(vlm_config)
        text = vlm_config.text_config
        expert = copy.deepcopy(text)
        expert.hidden_size = int(text.hidden_size * cfg.expert_width_multiplier)
        expert.intermediate_size = get_intermediate_size(expert.hidden_size)
        expert.num_hidden_layers = cfg.num_expert_layers if cfg.num_expert_layers > 0 else text.num_hidden_layers
        self.lm_expert = AutoModel.from_config(expert)
        for index, layer in enumerate(self.lm_expert.layers):
            if cfg.is_cross_attention_layer(index):
                width_in = text.num_key_value_heads * text.head_dim
                width_out = expert.num_key_value_heads * expert.head_dim
                layer.self_attn.k_proj = nn.Linear(width_in, width_out, bias=expert.attention_bias)
                layer.self_attn.v_proj = nn.Linear(width_in, width_out, bias=expert.attention_bias)
        self.lm_expert.embed_tokens = None
        self.expert_hidden_size = expert.hidden_size

    @property
    def text_model(self) -> nn.Module:
        return self.vlm.model.text_model


class SmolVLA(nn.Module):
    """LeRobot's ``VLAFlowMatching`` for inference (the checkpoint's ``model.*``)."""

    def __init__(self, cfg: SmolVLAConfig, vlm_config) -> None:
        super().__init__()
        self.config = cfg
        self.vlm_config = vlm_config
        self.vlm_with_expert = SmolVLMWithExpert(cfg, vlm_config)
        text_hidden = vlm_config.text_config.hidden_size
        width = self.vlm_with_expert.expert_hidden_size
        self.state_proj = nn.Linear(cfg.max_state_dim, text_hidden)
        self.action_in_proj = nn.Linear(cfg.max_action_dim, width)
        self.action_out_proj = nn.Linear(width, cfg.max_action_dim)
        self.action_time_mlp_in = nn.Linear(width * 2, width)
        self.action_time_mlp_out = nn.Linear(width, width)
        text = vlm_config.text_config
        self.n_heads, self.head_dim = text.num_attention_heads, text.head_dim
        n_vlm, n_expert = text.num_hidden_layers, len(self.vlm_with_expert.lm_expert.layers)
        self._every = n_vlm // n_expert

    # Inputs.

    @property
    def dtype(self) -> torch.dtype:
        return self.state_proj.weight.dtype

    @property
    def tokens_per_image(self) -> int:
        v = self.vlm_config.vision_config
        return (v.image_size // v.patch_size) ** 2 // self.vlm_config.scale_factor ** 2

    def prepare_images(self, images: list[torch.Tensor]) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Camera images ``[B, 3, H, W]`` in [0, 1] (config order) -> model images in [-1, 1] and masks (M :403-443)."""
        size = self.config.resize_imgs_with_padding
        out, masks = [], []
        for img in images:
            if size is not None:
                img = resize_with_pad(img, *size, pad_value=0)
            out.append(img * 2.0 - 1.0)
            masks.append(torch.ones(img.shape[0], dtype=torch.bool, device=img.device))
        for _ in range(self.config.empty_cameras):
            out.append(torch.ones_like(out[-1]) * -1)
            masks.append(torch.zeros_like(masks[-1]))
        return out, masks

    def vision_features(self, image: torch.Tensor) -> torch.Tensor:
        """The vision tower's last hidden state ``[B, patches, d]`` (after the post-LayerNorm)."""
        vision = self.vlm_with_expert.vlm.model.vision_model
        return vision(pixel_values=image.to(dtype=vision.embeddings.patch_embedding.weight.dtype)).last_hidden_state

    def embed_image(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(connector tokens [B, 64, D], vision features [B, 1024, d])`` of one camera (X :179-192)."""
        features = self.vision_features(image)
        return self.vlm_with_expert.vlm.model.connector(features), features

    def embed_prefix(self, images: list[torch.Tensor], img_masks: list[torch.Tensor], lang_tokens: torch.Tensor,
                     lang_masks: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list]:
        """``[images x sqrt(D), language x sqrt(D), state_proj(state)]`` with pad masks and block markers (M :625-717).

        Returns also each camera's vision features (IVRA's affinity source)."""
        embs, pads, markers, features = [], [], [], []
        for img, mask in zip(images, img_masks):
            emb, feats = self.embed_image(img)
            emb = scale_image_embedding(emb)
            embs.append(emb)
            pads.append(mask[:, None].expand(emb.shape[0], emb.shape[1]))
            markers += [0] * emb.shape[1]
            features.append(feats)
        lang = self.vlm_with_expert.text_model.embed_tokens(lang_tokens)
        embs.append(scale_language_embedding(lang))
        pads.append(lang_masks)
        markers += [0] * lang.shape[1]
        state_emb = self.state_proj(state.to(self.state_proj.weight.dtype))
        state_emb = state_emb[:, None, :] if state_emb.dim() == 2 else state_emb
        embs.append(state_emb)
        pads.append(torch.ones(state_emb.shape[:2], dtype=torch.bool, device=state_emb.device))
        markers += [1] * state_emb.shape[1]
        embs_t = torch.cat(embs, dim=1)
        pad = torch.cat(pads, dim=1)
        att = torch.tensor(markers, dtype=torch.bool, device=pad.device)[None, :].expand(embs_t.shape[0], -1)
        return embs_t, pad, att, features

    # The prefix pass.

    def prefix_pass(self, embs: torch.Tensor, pad_masks: torch.Tensor, att_markers: torch.Tensor,
                    hook: PrefixHook | None = None, keep_hidden: bool = False) -> PrefixCache:
        """Every VLM layer over the prefix, filling the KV cache (X :403-498 with ``fill_kv_cache``)."""
        mask = make_att_2d_masks(pad_masks, att_markers)
        positions = position_ids(pad_masks)
        cache = PrefixCache([], [], pad_masks)
        at = hook or (lambda layer, point, h: h)
        h = embs
        for index, layer in enumerate(self.vlm_with_expert.text_model.layers):
            h = at(index, "P0", h)
            if keep_hidden:
                cache.hidden.append(h)
            x = at(index, "P1", layer.input_layernorm(h))
            x = x.to(dtype=layer.self_attn.q_proj.weight.dtype)
            shape = (*x.shape[:-1], -1, self.head_dim)
            q = apply_rope(layer.self_attn.q_proj(x).view(shape), positions)
            k = apply_rope(layer.self_attn.k_proj(x).view(shape), positions)
            v = layer.self_attn.v_proj(x).view(shape)
            cache.keys.append(k)
            cache.values.append(v)
            att = eager_attention(mask, q, k, v, self.n_heads).to(layer.self_attn.o_proj.weight.dtype)
            a = at(index, "P2", layer.self_attn.o_proj(att))
            h = at(index, "P3", a + h)
            y = at(index, "P4", layer.post_attention_layernorm(h))
            h = at(index, "output", layer.mlp(y) + h)
        if keep_hidden:
            cache.hidden.append(h)
        return cache

    # The flow.

    def embed_suffix(self, x_t: torch.Tensor, time: torch.Tensor) -> torch.Tensor:
        """Action tokens: ``mlp_out(silu(mlp_in([action_in_proj(x), time embedding])))`` (M :719-760)."""
        action = self.action_in_proj(x_t.to(self.action_in_proj.weight.dtype))
        emb = sinusoidal_time_embedding(time, action.shape[-1], self.config.min_period, self.config.max_period)
        emb = emb.type(action.dtype)[:, None, :].expand_as(action)
        return self.action_time_mlp_out(F.silu(self.action_time_mlp_in(torch.cat([action, emb], dim=2))))

    def _expert_layer(self, index: int) -> nn.Module | None:
        """The expert layer paired with VLM layer ``index`` (X :384-398); None where the expert skips it."""
        if self._every > 1 and index % self._every:
            return None
        return self.vlm_with_expert.lm_expert.layers[index // self._every]

    def expert_pass(self, suffix: torch.Tensor, cache: PrefixCache, keep_hidden: list | None = None) -> torch.Tensor:
        """The expert over the action tokens with the prefix's KV cache: the final-normed output (X :250-387)."""
        batch, chunk = suffix.shape[:2]
        prefix_len = cache.pad_masks.shape[1]
        suffix_pad = torch.ones(batch, chunk, dtype=torch.bool, device=suffix.device)
        suffix_mask = make_att_2d_masks(suffix_pad, torch.ones_like(suffix_pad))  # causal among actions
        prefix_mask = cache.pad_masks[:, None, :].expand(batch, chunk, prefix_len)
        full_mask = torch.cat([prefix_mask, suffix_mask], dim=2)
        positions = cache.pad_masks.sum(dim=-1)[:, None] + torch.cumsum(suffix_pad, dim=1) - 1
        h = suffix
        for index in range(len(self.vlm_with_expert.text_model.layers)):
            layer = self._expert_layer(index)
            if layer is None:
                continue
            if keep_hidden is not None:
                keep_hidden.append(h)
            x = layer.input_layernorm(h).to(dtype=layer.self_attn.q_proj.weight.dtype)
            shape = (*x.shape[:-1], -1, self.head_dim)
            q = layer.self_attn.q_proj(x).view(shape)
            if self.config.is_cross_attention_layer(index):
                keys, values = cache.keys[index], cache.values[index]
                w = layer.self_attn.k_proj.weight.dtype
                k = layer.self_attn.k_proj(keys.to(w).view(*keys.shape[:2], -1)).view(*keys.shape[:2], -1, self.head_dim)
                v = layer.self_attn.v_proj(values.to(w).view(*values.shape[:2], -1)).view(*values.shape[:2], -1, self.head_dim)
                q = apply_rope(q, cross_attention_positions(positions))
                mask = full_mask[:, :, :prefix_len]
            else:
                q = apply_rope(q, positions)
                k = torch.cat([cache.keys[index], apply_rope(layer.self_attn.k_proj(x).view(shape), positions)], dim=1)
                v = torch.cat([cache.values[index], layer.self_attn.v_proj(x).view(shape)], dim=1)
                mask = full_mask
            att = eager_attention(mask, q, k, v, self.n_heads).to(layer.self_attn.o_proj.weight.dtype)
            h = layer.self_attn.o_proj(att) + h
            h = layer.mlp(layer.post_attention_layernorm(h)) + h
        if keep_hidden is not None:
            keep_hidden.append(h)
        return self.vlm_with_expert.lm_expert.norm(h)

    def velocity(self, x_t: torch.Tensor, time: torch.Tensor, cache: PrefixCache) -> torch.Tensor:
        """One denoising step's velocity ``[B, chunk, max_action_dim]`` (M :871-903)."""
        out = self.expert_pass(self.embed_suffix(x_t, time), cache)
        return self.action_out_proj(out[:, -self.config.chunk_size:].to(torch.float32))

    def sample_from_prefix(self, embs: torch.Tensor, pad: torch.Tensor, att: torch.Tensor, noise: torch.Tensor,
                           hook: PrefixHook | None = None, steps: int | None = None) -> torch.Tensor:
        """The prefix pass (with ``hook``), then ``steps`` Euler steps from ``noise``: the normalised padded chunk."""
        cache = self.prefix_pass(embs, pad, att, hook=hook)
        return euler_sample(lambda x, t: self.velocity(x, t, cache), noise, steps or self.config.num_steps)

    def sample_actions(self, images: list[torch.Tensor], lang_tokens: torch.Tensor, lang_masks: torch.Tensor,
                       state: torch.Tensor, noise: torch.Tensor, hook: PrefixHook | None = None) -> torch.Tensor:
        """Camera images in [0, 1], tokens, the normalised padded state ``[B, max_state_dim]`` and noise
        ``[B, chunk, max_action_dim]`` -> the normalised padded chunk at t = 0 (M :800-869)."""
        model_images, masks = self.prepare_images(images)
        embs, pad, att, _ = self.embed_prefix(model_images, masks, lang_tokens, lang_masks, state)
        return self.sample_from_prefix(embs, pad, att, noise, hook=hook)
