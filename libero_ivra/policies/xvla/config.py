"""X-VLA's configuration as LeRobot saves it (``config.json`` of type ``xvla``), torch-free.

``XVLAConfig`` (``lerobot@v0.4.4:src/lerobot/policies/xvla/configuration_xvla.py:51-143``) on the
fields LeRobot's VLA configs share (``policies.lerobot.config``): the soft-prompted transformer's
sizes, the sampler, the views and the Florence-2 architecture under ``florence_config``
(remote-code spelling, read into native names by ``florence2.sizes``). Values a checkpoint omits
take LeRobot's code defaults (xvla.md 5). What inference cannot honour is refused with one line.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from libero_ivra.errors import UserError
from libero_ivra.policies.florence2.sizes import FLORENCE2_LARGE_TEXT, native_vision
from libero_ivra.policies.lerobot.config import MAX_COUNT, LeRobotConfig, limited

POLICY_TYPE = "xvla"
#: ee6d (``action_hub.py:113-172``): per arm xyz, rot6d, gripper; two arms.
ACTION_DIM = 20
#: Gripper dims of the ee6d layout (zeroed in x_t and proprio, sigmoid on the output).
GRIPPER_DIMS = (9, 19)
#: BART's text-side sizes X-VLA reads from ``florence_config.text_config`` (the rest are BART-large's).
TEXT_KEYS = (*FLORENCE2_LARGE_TEXT, "vocab_size", "max_position_embeddings", "pad_token_id", "bos_token_id",
             "eos_token_id")
AGENT_VIEW_KEY = "observation.images.image"
STATE_KEY = "observation.state"
DTYPES = ("float32", "bfloat16")


@dataclass(frozen=True, kw_only=True)
class XVLAConfig(LeRobotConfig):
    """The fields of LeRobot's ``XVLAConfig`` that inference reads, beyond the common ones."""

    vision: dict[str, Any] = field(default_factory=dict)  # native Florence2VisionConfig kwargs (florence_config)
    text: dict[str, Any] = field(default_factory=dict)  # BartConfig kwargs of the encoder (florence_config)
    visual_features: int = 0  # VISUAL input features in config.json, LeRobot's empty camera slots included
    chunk_size: int = limited(32, at_least=1, at_most=1000)
    n_action_steps: int = limited(32, at_least=1, at_most=1000)
    max_action_dim: int = limited(ACTION_DIM, at_least=1, at_most=MAX_COUNT)
    tokenizer_max_length: int = limited(64, at_least=1, at_most=MAX_COUNT)
    tokenizer_name: str = "facebook/bart-large"
    num_denoising_steps: int = limited(10, at_least=1, at_most=MAX_COUNT)
    hidden_size: int = limited(1024, at_least=1, at_most=MAX_COUNT)
    depth: int = limited(24, at_least=0, at_most=MAX_COUNT)
    num_heads: int = limited(16, at_least=1, at_most=MAX_COUNT)
    mlp_ratio: float = limited(4.0, above=0, at_most=MAX_COUNT)
    num_domains: int = limited(30, at_least=1, at_most=MAX_COUNT)
    len_soft_prompts: int = limited(32, at_least=0, at_most=MAX_COUNT)
    dim_time: int = limited(32, at_least=1, at_most=MAX_COUNT)
    max_len_seq: int = limited(512, at_least=1, at_most=100_000)
    use_hetero_proj: bool = False
    use_proprio: bool = True
    action_mode: str = "ee6d"
    num_image_views: int | None = limited(None, at_least=1, at_most=MAX_COUNT)
    resize_imgs_with_padding: tuple[int, int] | None = limited(None, at_least=1, at_most=MAX_COUNT)
    dtype: str = "float32"

    @property
    def projection_dim(self) -> int:
        return int(self.vision["projection_dim"])

    @property
    def proprio_dim(self) -> int:
        return self.max_state_dim if self.use_proprio else 0

    @property
    def total_views(self) -> int:
        """Views the model sees: the cameras, padded with empty ones up to ``num_image_views`` as
        ``validate_features`` sets it (``max(num_image_views, visual features + empty_cameras)``, the
        visual features of config.json counting the empty slots it lists) and ``_prepare_images``
        pads (modeling_xvla.py:500-518)."""
        wanted = self.visual_features + self.empty_cameras
        views = wanted if self.num_image_views is None else max(self.num_image_views, wanted)
        return max(views, len(self.image_keys))

    def problems(self) -> list[str]:
        problems = super().problems()
        if self.action_mode.lower() != "ee6d":
            problems.append(f"action_mode {self.action_mode!r}: only 'ee6d' (the LIBERO release) is implemented")
        if self.dtype not in DTYPES:
            problems.append(f"dtype {self.dtype!r} must be one of {', '.join(DTYPES)}")
        if self.hidden_size % self.num_heads:
            problems.append(f"hidden_size {self.hidden_size} is no multiple of num_heads {self.num_heads}")
        if self.max_action_dim != ACTION_DIM:
            problems.append(f"max_action_dim {self.max_action_dim}: the ee6d action space has {ACTION_DIM} dims")
        return problems


def florence_sizes(raw: Mapping[str, Any], source: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """Native vision and text sizes from ``florence_config`` (LeRobot needs no Florence-2 repo)."""
    florence = raw.get("florence_config")
    if not isinstance(florence, Mapping) or not isinstance(florence.get("vision_config"), Mapping) \
            or not isinstance(florence.get("text_config"), Mapping):
        raise UserError(f"{source}: no florence_config with vision_config and text_config")
    try:
        vision = native_vision(florence["vision_config"], florence.get("projection_dim"))
    except (KeyError, TypeError, ValueError) as e:
        raise UserError(f"{source}: florence_config.vision_config lacks or misstates {e}") from None
    t = florence["text_config"]
    text = {**FLORENCE2_LARGE_TEXT, **{k: t[k] for k in TEXT_KEYS if k in t}}
    text.setdefault("vocab_size", florence.get("vocab_size", 51289))
    return vision, text


def xvla_config(raw: Mapping[str, Any], source: str) -> XVLAConfig:
    """``XVLAConfig`` from a parsed ``config.json``; anything inference cannot honour is one line."""
    vision, text = florence_sizes(raw, source)
    features = raw.get("input_features") or {}
    visual = sum(1 for f in features.values() if isinstance(f, Mapping) and f.get("type") == "VISUAL") \
        if isinstance(features, Mapping) else 0
    return XVLAConfig.from_dict(raw, source, vision=vision, text=text, visual_features=visual)
