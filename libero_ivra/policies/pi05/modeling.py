"""π0.5 (LeRobot's ``pi05``) on transformers' native SigLIP, PaliGemma and Gemma modules.

Module names follow LeRobot's ``PI05Policy`` state dict (``model.paligemma_with_expert...``), so a
released ``model.safetensors`` loads by name. transformers' modules supply the parameters
(SigLIP vision model, PaliGemma projector, Gemma decoder layers, rotary tables); the forward is
written out here because π0.5 runs them differently from stock PaliGemma, as the patched
transformers its checkpoints were trained with does (pi05.md 4; openpi ``transformers_replace``):

- image features are **not** divided by √width (stock PaliGemma divides); text embeddings are
  multiplied by √width in the embedding dtype by a Python float (``modeling_pi05.py:659``), not by
  Gemma's own ``embed_scale`` buffer (rounded to the weight dtype first);
- the Gemma RMSNorm is ``x·rsqrt(mean(x²)+1e-6)·(1+w)`` with the statistics in float32 (transformers'
  ``GemmaRMSNorm`` computes exactly that; it is used as is for the VLM);
- the action expert's norms are adaRMS (``AdaRMSNorm``): ``dense(cond)`` → scale, shift, gate;
  ``norm·(1+scale)+shift``, and each residual adds ``y·gate``; its q/o project to 8·256 = 2048,
  not to its width 1024 (transformers' ``GemmaAttention`` with ``head_dim`` 256 does that);
- positions are ``cumsum(pad_mask)-1``; the masks are additive ``0 / -2.3819763e38`` and the
  attention is eager with the softmax in float32;
- one prefix pass (images, then 200 text tokens) fills a per-layer K/V cache; every flow step
  runs only the expert over the 50 action tokens, its keys and values concatenated after the
  cache (never written into it).
"""

from __future__ import annotations

import contextlib
import math

import torch
import torch.nn.functional as F
from torch import nn
from transformers import GemmaConfig, PaliGemmaConfig, SiglipVisionConfig
from transformers.models.gemma.modeling_gemma import (
    GemmaDecoderLayer,
    GemmaRotaryEmbedding,
    apply_rotary_pos_emb,
    eager_attention_forward,
)
from transformers.models.paligemma.modeling_paligemma import PaliGemmaForConditionalGeneration
from transformers.models.siglip.modeling_siglip import SiglipVisionModel

from libero_ivra.ivra import IVRAInjector, affinity_weights
from libero_ivra.policies.lerobot.masks import make_att_2d_masks, position_ids
from libero_ivra.policies.lerobot.sampling import euler_sample, sinusoidal_time_embedding
from libero_ivra.policies.pi05.config import GemmaShape, Pi05Config, Pi05Shape

#: ``lerobot/utils/constants.py:79`` (OPENPI_ATTENTION_MASK_VALUE).
MASK_VALUE = -2.3819763e38
RMS_EPS = 1e-6
#: Parameter-name fragments LeRobot keeps in float32 when the model runs in bfloat16
#: (``modeling_pi05.py:390-410``): SigLIP's patch and position embeddings and every Gemma norm
#: (the expert's adaRMS ``dense`` included, its name containing the norm's).
FLOAT32_PARAMS = (
    "vision_tower.vision_model.embeddings.patch_embedding",
    "vision_tower.vision_model.embeddings.position_embedding",
    "input_layernorm",
    "post_attention_layernorm",
    "model.norm",
)

def gemma_config(shape: GemmaShape, vocab: int) -> GemmaConfig:
    config = GemmaConfig(
        vocab_size=vocab, hidden_size=shape.width, intermediate_size=shape.mlp_dim,
        num_hidden_layers=shape.depth, num_attention_heads=shape.num_heads,
        num_key_value_heads=shape.num_kv_heads, head_dim=shape.head_dim,
        hidden_act="gelu_pytorch_tanh", hidden_activation="gelu_pytorch_tanh", rms_norm_eps=RMS_EPS,
        max_position_embeddings=8192,
    )
    config._attn_implementation = "eager"
    return config


def paligemma_config(shape: Pi05Shape) -> PaliGemmaConfig:
    v = shape.vision
    vision = SiglipVisionConfig(
        hidden_size=v.hidden, intermediate_size=v.mlp, num_hidden_layers=v.layers, num_attention_heads=v.heads,
        patch_size=v.patch, image_size=v.image, vision_use_head=False, layer_norm_eps=1e-6,
    )
    vision._attn_implementation = "eager"
    config = PaliGemmaConfig(
        vision_config=vision, text_config=gemma_config(shape.vlm, shape.vocab).to_dict(),
        projection_dim=shape.vlm.width, vocab_size=shape.vocab, image_token_index=shape.vocab,
        tie_word_embeddings=True,
    )
    config.text_config._attn_implementation = "eager"
    config.vision_config._attn_implementation = "eager"
    return config


class AdaRMSNorm(nn.Module):
    """Gemma RMSNorm conditioned on the flow time (patched ``GemmaRMSNorm`` with ``cond_dim``).

    Returns the normalised input and the residual gate. Statistics, scale and shift in float32;
    outputs in the input's dtype.
    """

    def __init__(self, dim: int, cond_dim: int, eps: float = RMS_EPS):
        super().__init__()
        self.eps = eps
        self.dense = nn.Linear(cond_dim, 3 * dim, bias=True)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        var = x.float().square().mean(-1, keepdim=True)
        normed = x * torch.rsqrt(var + self.eps)
        modulation = self.dense(cond.to(self.dense.weight.dtype))
        if x.dim() == 3:
            modulation = modulation.unsqueeze(1)
        scale, shift, gate = modulation.chunk(3, dim=-1)
        out = normed * (1 + scale.float()) + shift.float()
        return out.to(x.dtype), gate.to(x.dtype)


class ExpertModel(nn.Module):
    """The Gemma-300M action expert: Gemma decoder layers with adaRMS norms, no token embedding."""

    def __init__(self, config: GemmaConfig):
        super().__init__()
        self.layers = nn.ModuleList(GemmaDecoderLayer(config, i) for i in range(config.num_hidden_layers))
        for layer in self.layers:
            layer.input_layernorm = AdaRMSNorm(config.hidden_size, config.hidden_size)
            layer.post_attention_layernorm = AdaRMSNorm(config.hidden_size, config.hidden_size)
        self.norm = AdaRMSNorm(config.hidden_size, config.hidden_size)
        self.rotary_emb = GemmaRotaryEmbedding(config)


class ExpertLM(nn.Module):
    """``gemma_expert``: the expert and the LM head LeRobot builds and saves but never uses."""

    def __init__(self, config: GemmaConfig):
        super().__init__()
        self.model = ExpertModel(config)
        self.lm_head = nn.Linear(config.hidden_size, config.vocab_size, bias=False)


class SiglipTower(nn.Module):
    """``vision_tower``: transformers 5's flat ``SiglipVisionModel`` under the ``vision_model`` name that
    the checkpoints (saved with transformers 4.53) use."""

    def __init__(self, config: SiglipVisionConfig):
        super().__init__()
        self.vision_model = SiglipVisionModel(config)

    def forward(self, pixel_values: torch.Tensor):
        return self.vision_model(pixel_values)


class PaliGemmaWithExpert(nn.Module):
    def __init__(self, shape: Pi05Shape):
        super().__init__()
        config = paligemma_config(shape)
        self.paligemma = PaliGemmaForConditionalGeneration(config)
        self.paligemma.model.vision_tower = SiglipTower(config.vision_config)
        self.gemma_expert = ExpertLM(gemma_config(shape.expert, shape.vocab))


class PrefixCache:
    """The prefix pass's per-layer rotated keys and values, and the prefix pad mask.

    It is the ``cache`` transformers' ``GemmaAttention`` writes into during the prefix pass
    (``update`` keeps this pass's K/V and returns them, as a fresh ``DynamicCache`` does); the
    expert then reads it layer by layer and never writes into it.
    """

    def __init__(self, pad_mask: torch.Tensor):
        self.keys: list[torch.Tensor] = []
        self.values: list[torch.Tensor] = []
        self.pad_mask = pad_mask  # [B, P] bool

    def update(self, keys: torch.Tensor, values: torch.Tensor, layer_idx: int, *args, **kwargs):
        if layer_idx != len(self.keys):
            raise RuntimeError(f"prefix layers must run in order: got layer {layer_idx} after {len(self.keys)}")
        self.keys.append(keys)
        self.values.append(values)
        return keys, values

    def blind(self) -> PrefixCache:
        """The same K/V with every prefix token masked (tests of what the prefix contributes)."""
        other = PrefixCache(torch.zeros_like(self.pad_mask))
        other.keys, other.values = self.keys, self.values
        return other


def attention_mask_4d(allowed: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Boolean ``[B, Q, K]`` -> additive ``[B, 1, Q, K]`` (0 where allowed, MASK_VALUE elsewhere)."""
    return torch.where(allowed[:, None], torch.tensor(0.0, dtype=dtype), torch.tensor(MASK_VALUE, dtype=dtype))


def _attend(attn: nn.Module, hidden: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor, mask: torch.Tensor,
            past: tuple[torch.Tensor, torch.Tensor]):
    """The expert's Gemma self-attention, its keys and values after the prefix's: -> o_proj output."""
    b, n, _ = hidden.shape
    split = (b, n, -1, attn.head_dim)
    q = attn.q_proj(hidden).view(split).transpose(1, 2)
    k = attn.k_proj(hidden).view(split).transpose(1, 2)
    v = attn.v_proj(hidden).view(split).transpose(1, 2)
    q, k = apply_rotary_pos_emb(q, k, cos, sin)
    k = torch.cat([past[0], k], dim=2)
    v = torch.cat([past[1], v], dim=2)
    out, _ = eager_attention_forward(attn, q, k, v, mask, scaling=attn.scaling)
    out = out.reshape(b, n, -1)
    if out.dtype != attn.o_proj.weight.dtype:
        out = out.to(attn.o_proj.weight.dtype)
    return attn.o_proj(out)


class PI05Core(nn.Module):
    """``PI05Pytorch``: the VLM with its expert and the four projections of the flow head."""

    def __init__(self, config: Pi05Config):
        super().__init__()
        self.config = config
        shape = config.shape
        self.paligemma_with_expert = PaliGemmaWithExpert(shape)
        self.action_in_proj = nn.Linear(config.max_action_dim, shape.expert.width)
        self.action_out_proj = nn.Linear(shape.expert.width, config.max_action_dim)
        self.time_mlp_in = nn.Linear(shape.expert.width, shape.expert.width)
        self.time_mlp_out = nn.Linear(shape.expert.width, shape.expert.width)

    # -- parts --------------------------------------------------------------------------
    @property
    def vlm(self):
        return self.paligemma_with_expert.paligemma.model

    @property
    def expert(self) -> ExpertModel:
        return self.paligemma_with_expert.gemma_expert.model

    @property
    def compute_dtype(self) -> torch.dtype:
        return self.vlm.language_model.layers[0].self_attn.q_proj.weight.dtype

    def vision_features(self, images: torch.Tensor) -> torch.Tensor:
        """SigLIP last hidden state (after its post-layernorm) ``[B, 256, hidden]``, in float32."""
        tower = self.vlm.vision_tower
        return tower(images.to(tower.vision_model.embeddings.patch_embedding.weight.dtype)).last_hidden_state

    def embed_prefix(self, images: torch.Tensor, image_masks: torch.Tensor, tokens: torch.Tensor,
                     token_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """images ``[B, S, 3, H, W]`` (slots, empty ones -1), image_masks ``[B, S]``, tokens/token_mask ``[B, T]``
        -> (prefix embeddings ``[B, S·256+T, D]``, pad mask, SigLIP features ``[B, S, 256, hidden]``).
        Image features are the projector's output as is (no ÷√width); text embeddings ×√width."""
        b, s = images.shape[:2]
        features = self.vision_features(images.flatten(0, 1))
        projector = self.vlm.multi_modal_projector
        image_embs = projector(features.to(projector.linear.weight.dtype))
        n = image_embs.shape[1]
        embed = self.vlm.language_model.embed_tokens
        text = F.embedding(tokens, embed.weight)
        text = text * math.sqrt(text.shape[-1])
        dtype = text.dtype
        embs = torch.cat([image_embs.to(dtype).view(b, s * n, -1), text], dim=1)
        pad = torch.cat([image_masks[:, :, None].expand(b, s, n).reshape(b, s * n), token_mask.bool()], dim=1)
        return embs, pad, features.view(b, s, n, -1)

    def prefix_pass(self, embs: torch.Tensor, pad_mask: torch.Tensor, hidden_out: list | None = None) -> PrefixCache:
        """Every VLM layer once over the prefix (bidirectional among valid tokens) -> K/V cache.

        The layers run as transformers' ``GemmaDecoderLayer`` modules (so ``ivra.IVRAInjector``'s
        hooks on ``language_model.layers`` apply here, and only here: the flow steps never call
        them). ``hidden_out`` collects each layer's output and, last, the final norm's (unused by π0.5).
        """
        lm = self.vlm.language_model
        allowed = make_att_2d_masks(pad_mask, torch.zeros_like(pad_mask))
        mask = attention_mask_4d(allowed).to(embs.device)
        positions = position_ids(pad_mask)
        x = embs.to(self.compute_dtype)
        cos, sin = lm.rotary_emb(x, positions)
        cache = PrefixCache(pad_mask)
        for layer in lm.layers:
            x = layer(x, attention_mask=mask, position_ids=positions, cache=cache, position_embeddings=(cos, sin))
            if hidden_out is not None:
                hidden_out.append(x)
        if hidden_out is not None:
            hidden_out.append(lm.norm(x))
        return cache

    def ivra_context(self, ivra: IVRAInjector | None, features: torch.Tensor, image_masks: torch.Tensor):
        """IVRA on the visual tokens of the present cameras during the prefix pass (``ivra_spans``)."""
        if ivra is None or not ivra.config.enabled:
            return contextlib.nullcontext()
        starts, views = ivra_spans(image_masks, self.config.shape.tokens_per_image)
        weights = affinity_weights(features[:, views], clip_negative=ivra.config.clip_negative)
        return ivra.visual_tokens(starts, weights)

    def time_condition(self, t: torch.Tensor) -> torch.Tensor:
        """adaRMS condition silu(time_mlp_out(silu(time_mlp_in(sinusoid(t))))) ``[B, width]``."""
        # Float64 (LeRobot: get_safe_dtype(float64, device); float64 on CPU, the fixture's path), then t's dtype.
        emb = sinusoidal_time_embedding(t, self.action_in_proj.out_features, self.config.min_period,
                                        self.config.max_period).to(t.dtype)
        emb = emb.to(self.time_mlp_in.weight.dtype)
        return F.silu(self.time_mlp_out(F.silu(self.time_mlp_in(emb))))

    def velocity(self, x_t: torch.Tensor, t: torch.Tensor, cache: PrefixCache,
                 cond_out: list | None = None) -> torch.Tensor:
        """One expert-only pass over the action chunk ``x_t [B, 50, 32]`` at time ``t [B]`` -> v (float32).
        The chunk sees every valid prefix token and all of itself (markers ``[1, 0, ..., 0]``)."""
        expert = self.expert
        b, n = x_t.shape[:2]
        cond = self.time_condition(t)
        if cond_out is not None:
            cond_out.append(cond)
        x = self.action_in_proj(x_t.to(self.action_in_proj.weight.dtype)).to(self.compute_dtype)
        suffix_pad = torch.ones(b, n, dtype=torch.bool, device=x.device)
        att = torch.zeros(b, n, dtype=torch.long, device=x.device)
        att[:, 0] = 1
        own = make_att_2d_masks(suffix_pad, att)
        prefix = cache.pad_mask[:, None, :].expand(b, n, cache.pad_mask.shape[1])
        mask = attention_mask_4d(torch.cat([prefix, own], dim=2)).to(x.device)
        positions = cache.pad_mask.long().sum(-1, keepdim=True) + position_ids(suffix_pad)
        cos, sin = expert.rotary_emb(x, positions)
        for i, layer in enumerate(expert.layers):
            h, gate = layer.input_layernorm(x, cond)
            attn_out = _attend(layer.self_attn, h, cos, sin, mask, past=(cache.keys[i], cache.values[i]))
            x = x + attn_out * gate
            h, gate = layer.post_attention_layernorm(x, cond)
            x = x + layer.mlp(h.to(layer.mlp.up_proj.weight.dtype)) * gate
        out, _ = expert.norm(x, cond)
        out = out[:, -self.config.chunk_size:].to(torch.float32)
        return self.action_out_proj(out.to(self.action_out_proj.weight.dtype)).float()

    def sample_actions(self, images, image_masks, tokens, token_mask, noise: torch.Tensor,
                       steps: int | None = None, trace: dict | None = None,
                       ivra: IVRAInjector | None = None) -> torch.Tensor:
        """Euler flow from t = 1 (noise ``[B, 50, 32]``) to 0 in ``num_inference_steps`` expert passes.
        t_k is the float32 of the Python value 1 + k·dt (dt = -1/N), x <- x + dt·v. Returns the
        padded normalised chunk ``[B, 50, 32]`` in float32."""
        steps = self.config.num_inference_steps if steps is None else steps
        embs, pad, features = self.embed_prefix(images, image_masks, tokens, token_mask)
        hidden = [] if trace is not None else None
        with self.ivra_context(ivra, features, image_masks):
            cache = self.prefix_pass(embs, pad, hidden_out=hidden)
        if trace is not None:
            trace.update(siglip=features, prefix_embs=embs, prefix_pad_mask=pad, prefix_hidden=hidden,
                         v=[], time_cond=[])

        def field(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            v = self.velocity(x, t, cache, cond_out=trace["time_cond"] if trace is not None else None)
            if trace is not None:
                trace["v"].append(v)
            return v

        return euler_sample(field, noise.float().to(embs.device), steps)


def ivra_spans(image_masks: torch.Tensor, tokens_per_image: int) -> tuple[torch.Tensor, list[int]]:
    """The image slots IVRA mixes and where their tokens start: ``([B, V] starts, slot indices)``.

    Slot s occupies prefix rows ``[256 s, 256 (s + 1))``. Only slots whose mask is True in every
    sample are mixed (the present cameras; LeRobot puts the empty ones after them), so empty
    cameras, text, state and action tokens are untouched.
    """
    views = [s for s in range(image_masks.shape[1]) if bool(image_masks[:, s].all())]
    starts = torch.tensor([s * tokens_per_image for s in views], dtype=torch.long)
    return starts[None].expand(image_masks.shape[0], -1), views


class PI05Model(nn.Module):
    """The top of LeRobot's ``PI05Policy`` state dict: everything lives under ``model.``."""

    def __init__(self, config: Pi05Config):
        super().__init__()
        self.model = PI05Core(config)


def tie_embeddings(model: PI05Model) -> None:
    """The VLM's token embedding is the LM head's weight (LeRobot saves only ``lm_head.weight``)."""
    pg = model.model.paligemma_with_expert.paligemma
    pg.model.language_model.embed_tokens.weight = pg.lm_head.weight


def untie_embeddings(model: PI05Model) -> None:
    pg = model.model.paligemma_with_expert.paligemma
    emb = pg.model.language_model.embed_tokens
    emb.weight = nn.Parameter(torch.empty_like(emb.weight, device="meta"), requires_grad=False)
