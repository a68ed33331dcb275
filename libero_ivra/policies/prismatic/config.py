"""Prismatic checkpoint configuration: the fields of the released ``config.json`` we use.

OpenVLA and OpenVLA-OFT checkpoints are both written by ``OpenVLAConfig`` (openvla/openvla and
moojink/openvla-oft ``prismatic/extern/hf/configuration_prismatic.py``) under transformers
4.40.1. Its nested ``text_config`` omits every field equal to the transformers 4.40.1
``LlamaConfig`` default, so those defaults are filled in here explicitly rather than taken from
the installed transformers (whose defaults may differ).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from transformers import LlamaConfig

from libero_ivra.errors import UserError

#: The fused DINOv2 + SigLIP backbone of OpenVLA-7B (``VISION_BACKBONE_TO_TIMM_ID``).
DINOSIGLIP_TIMM_IDS = ("vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224")
#: The only projector OpenVLA-7B uses: fc1 -> GELU -> fc2 -> GELU -> fc3.
FUSED_ARCH_SPECIFIER = "no-align+fused-gelu-mlp"

#: transformers 4.40.1 ``LlamaConfig.__init__`` defaults (configuration_llama.py at v4.40.1).
LLAMA_4_40_1_DEFAULTS: dict[str, Any] = {
    "vocab_size": 32000,
    "hidden_size": 4096,
    "intermediate_size": 11008,
    "num_hidden_layers": 32,
    "num_attention_heads": 32,
    "num_key_value_heads": None,  # None means: equal to num_attention_heads
    "hidden_act": "silu",
    "max_position_embeddings": 2048,
    "initializer_range": 0.02,
    "rms_norm_eps": 1e-6,
    "pad_token_id": None,
    "bos_token_id": 1,
    "eos_token_id": 2,
    "tie_word_embeddings": False,
    "rope_theta": 10000.0,
    "rope_scaling": None,
    "attention_bias": False,
    "attention_dropout": 0.0,
}
#: Fields added after 4.40.1 that a hand-written text_config may carry; passed through when present.
_LATER_LLAMA_FIELDS = ("mlp_bias", "head_dim")


#: The text_config fields that size the model: positive integers (``num_key_value_heads`` may be null).
_SIZE_FIELDS = ("vocab_size", "hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads",
                "num_key_value_heads", "max_position_embeddings", "head_dim")


def _positive_int(value: Any, name: str, source: str, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        kind = "a positive integer" if minimum == 1 else f"an integer of at least {minimum}"
        raise UserError(f"{source}: {name} must be {kind}, got {value!r}")
    return value


def _check_text_config(text_config: dict[str, Any], source: str) -> None:
    """The sizes are integers (a string or 1.5 would fail deep inside the model's construction)."""
    for name in _SIZE_FIELDS:
        value = text_config.get(name)
        if value is not None:
            _positive_int(value, f"text_config.{name}", source)
    for name in ("rms_norm_eps", "rope_theta"):
        value = text_config.get(name)
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))):
            raise UserError(f"{source}: text_config.{name} must be a number, got {value!r}")


def text_config_effective(text_config: dict[str, Any]) -> dict[str, Any]:
    """The 4.40.1 Llama settings a checkpoint's ``text_config`` stands for (defaults filled in)."""
    effective = dict(LLAMA_4_40_1_DEFAULTS)
    effective.update({k: v for k, v in text_config.items() if k in LLAMA_4_40_1_DEFAULTS or k in _LATER_LLAMA_FIELDS})
    if effective["num_key_value_heads"] is None:
        effective["num_key_value_heads"] = effective["num_attention_heads"]
    return effective


def llama_config(text_config: dict[str, Any], attn_implementation: str) -> LlamaConfig:
    """A transformers ``LlamaConfig`` equivalent to the checkpoint's 4.40.1 ``text_config``."""
    kwargs = text_config_effective(text_config)
    if kwargs.pop("rope_scaling") is not None:
        raise UserError("OpenVLA text_config sets rope_scaling, which the released checkpoints never do; not supported")
    kwargs["rope_parameters"] = {"rope_type": "default", "rope_theta": float(kwargs.pop("rope_theta"))}
    return LlamaConfig(**kwargs, attn_implementation=attn_implementation)


@dataclass(frozen=True)
class OpenVLAConfig:
    """What the model needs from ``config.json``.

    timm_overrides: optional ``{timm id: create_model kwargs}`` for shrunk test checkpoints
        (``embed_dim``, ``depth``, ``num_heads``...). Released checkpoints never carry it.
    pad_to_multiple_of: the text vocab is padded by this much; the action de-tokenizer works
        with ``text vocab - pad_to_multiple_of`` (32064 - 64 = 32000 for OpenVLA-7B).
    """

    timm_model_ids: tuple[str, str]
    image_sizes: tuple[int, int]
    text_config: dict[str, Any]
    norm_stats: dict[str, Any]
    timm_overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    pad_to_multiple_of: int = 64
    n_action_bins: int = 256
    pad_token_id: int = 32000

    @property
    def text_vocab_size(self) -> int:
        return int(text_config_effective(self.text_config)["vocab_size"])

    @property
    def action_vocab_size(self) -> int:
        """``OpenVLAForActionPrediction.vocab_size``: the vocab the action bins count down from."""
        return self.text_vocab_size - self.pad_to_multiple_of

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "config.json") -> "OpenVLAConfig":
        if not isinstance(d, dict):
            raise UserError(f"{source} must hold a JSON object, got {type(d).__name__}")
        if not d.get("use_fused_vision_backbone", False):
            raise UserError(f"{source}: only the fused DINOv2+SigLIP OpenVLA backbone is supported")
        if d.get("arch_specifier") != FUSED_ARCH_SPECIFIER:
            raise UserError(f"{source}: arch_specifier {d.get('arch_specifier')!r} is not {FUSED_ARCH_SPECIFIER!r}")
        try:
            ids = tuple(d["timm_model_ids"])
            sizes = tuple(int(s) for s in d["image_sizes"])
            text_config = dict(d["text_config"])
        except KeyError as e:
            raise UserError(f"{source} lacks the field {e.args[0]!r}") from None
        except (TypeError, ValueError):
            raise UserError(f"{source}: timm_model_ids, image_sizes and text_config must be two names, two integers "
                            f"and an object, got {d.get('timm_model_ids')!r}, {d.get('image_sizes')!r}") from None
        if len(ids) != 2 or len(sizes) != 2:
            raise UserError(f"{source}: expected two timm_model_ids and two image_sizes, got {list(ids)} and {list(sizes)}")
        if any(a is not None for a in d.get("timm_override_act_layers") or []):
            raise UserError(f"{source}: timm_override_act_layers other than null are not supported")
        _check_text_config(text_config, source)
        norm_stats, overrides = d.get("norm_stats") or {}, d.get("timm_overrides") or {}
        if not isinstance(norm_stats, dict) or not isinstance(overrides, dict) \
                or not all(isinstance(v, dict) for v in overrides.values()):
            raise UserError(f"{source}: norm_stats and timm_overrides must be objects")
        return cls(
            timm_model_ids=ids,  # type: ignore[arg-type]
            image_sizes=sizes,  # type: ignore[arg-type]
            text_config=text_config,
            norm_stats=dict(norm_stats),
            timm_overrides={k: dict(v) for k, v in overrides.items()},
            pad_to_multiple_of=_positive_int(d.get("pad_to_multiple_of", 64), "pad_to_multiple_of", source),
            n_action_bins=_positive_int(d.get("n_action_bins", 256), "n_action_bins", source),
            pad_token_id=_positive_int(d.get("pad_token_id", 32000), "pad_token_id", source, minimum=0),
        )
