"""X-VLA's configuration as LeRobot saves it (``config.json`` of type ``xvla``), torch-free.

``XVLAConfig`` (``lerobot@v0.4.4:src/lerobot/policies/xvla/configuration_xvla.py:51-143``): the
soft-prompted transformer's sizes, the sampler, the views and the Florence-2 architecture under
``florence_config`` (remote-code spelling, read into native names by ``florence2.sizes``). Values a
checkpoint omits take LeRobot's code defaults (xvla.md 5). Settings this implementation does not
reproduce are refused with one line.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from libero_ivra.errors import UserError
from libero_ivra.policies.florence2.sizes import FLORENCE2_LARGE_TEXT, native_vision

#: ee6d (``action_hub.py:113-172``): per arm xyz, rot6d, gripper; two arms.
ACTION_DIM = 20
#: Gripper dims of the ee6d layout (zeroed in x_t and proprio, sigmoid on the output).
GRIPPER_DIMS = (9, 19)
#: BART's text-side sizes X-VLA reads from ``florence_config.text_config`` (the rest are BART-large's).
TEXT_KEYS = (*FLORENCE2_LARGE_TEXT, "vocab_size", "max_position_embeddings", "pad_token_id", "bos_token_id",
             "eos_token_id")
AGENT_VIEW_KEY = "observation.images.image"
EMPTY_CAMERA_PREFIX = "observation.images.empty_camera_"
STATE_KEY = "observation.state"


@dataclass(frozen=True)
class XVLAConfig:
    """What inference reads of an X-VLA ``config.json``."""

    vision: dict[str, Any]  # native Florence2VisionConfig kwargs
    text: dict[str, Any]  # BartConfig kwargs of the encoder
    image_keys: tuple[str, ...]  # VISUAL input features in config order, LeRobot's empty cameras included
    state_dim: int  # the STATE input feature's width (20 on LIBERO)
    chunk_size: int = 32
    n_action_steps: int = 32
    num_denoising_steps: int = 10
    hidden_size: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_domains: int = 30
    len_soft_prompts: int = 32
    dim_time: int = 32
    max_len_seq: int = 512
    use_hetero_proj: bool = False
    max_state_dim: int = 32
    use_proprio: bool = True
    num_image_views: int | None = None
    empty_cameras: int = 0
    resize_imgs_with_padding: tuple[int, int] | None = None
    dtype: str = "float32"

    @property
    def projection_dim(self) -> int:
        return int(self.vision["projection_dim"])

    @property
    def proprio_dim(self) -> int:
        return self.max_state_dim if self.use_proprio else 0

    @property
    def camera_keys(self) -> tuple[str, ...]:
        """The VISUAL features a batch holds, in config order (view 0 goes through the encoder); the
        ``empty_camera_i`` features ``validate_features`` adds never do."""
        return tuple(k for k in self.image_keys if not k.startswith(EMPTY_CAMERA_PREFIX))

    @property
    def total_views(self) -> int:
        """Views the model sees: the cameras, padded with empty ones up to ``num_image_views`` as
        ``validate_features`` sets it (``max(num_image_views, visual features + empty_cameras)``, the
        visual features of config.json counting the empty cameras it lists) and ``_prepare_images``
        pads (modeling_xvla.py:500-518)."""
        wanted = len(self.image_keys) + self.empty_cameras
        views = wanted if self.num_image_views is None else max(self.num_image_views, wanted)
        return max(views, len(self.camera_keys))


_REQUIRED = {"action_mode": "ee6d"}


def _int(raw: Mapping[str, Any], key: str, default: int) -> int:
    value = raw.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int):
        raise UserError(f"X-VLA config.json: {key} must be an integer, got {value!r}")
    return value


def xvla_config(raw: Mapping[str, Any], where: str) -> XVLAConfig:
    """``XVLAConfig`` from a parsed ``config.json``; anything inference cannot honour is one line."""
    for key, want in _REQUIRED.items():
        if str(raw.get(key, want)).lower() != want:
            raise UserError(f"{where}: {key} = {raw.get(key)!r}; only {key} = {want!r} (the LIBERO release) is supported")
    florence = raw.get("florence_config")
    if not isinstance(florence, Mapping) or "vision_config" not in florence or "text_config" not in florence:
        raise UserError(f"{where}: config.json has no florence_config with vision_config and text_config")
    try:
        vision = native_vision(florence["vision_config"], florence.get("projection_dim"))
    except (KeyError, TypeError, ValueError) as e:
        raise UserError(f"{where}: florence_config.vision_config lacks or misstates {e}") from None
    t = florence["text_config"]
    text = {**FLORENCE2_LARGE_TEXT, **{k: t[k] for k in TEXT_KEYS if k in t}}
    text.setdefault("vocab_size", florence.get("vocab_size", 51289))
    features = raw.get("input_features") or {}
    image_keys = tuple(k for k, f in features.items() if f.get("type") == "VISUAL")
    if not any(not k.startswith(EMPTY_CAMERA_PREFIX) for k in image_keys):
        raise UserError(f"{where}: config.json input_features name no camera (VISUAL feature)")
    state = features.get(STATE_KEY)
    resize = raw.get("resize_imgs_with_padding")
    cfg = XVLAConfig(
        vision=vision,
        text=text,
        image_keys=image_keys,
        state_dim=int(state["shape"][0]) if state else 0,
        chunk_size=_int(raw, "chunk_size", 32),
        n_action_steps=_int(raw, "n_action_steps", 32),
        num_denoising_steps=_int(raw, "num_denoising_steps", 10),
        hidden_size=_int(raw, "hidden_size", 1024),
        depth=_int(raw, "depth", 24),
        num_heads=_int(raw, "num_heads", 16),
        mlp_ratio=float(raw.get("mlp_ratio", 4.0)),
        num_domains=_int(raw, "num_domains", 30),
        len_soft_prompts=_int(raw, "len_soft_prompts", 32),
        dim_time=_int(raw, "dim_time", 32),
        max_len_seq=_int(raw, "max_len_seq", 512),
        use_hetero_proj=bool(raw.get("use_hetero_proj", False)),
        max_state_dim=_int(raw, "max_state_dim", 32),
        use_proprio=bool(raw.get("use_proprio", True)),
        num_image_views=raw.get("num_image_views"),
        empty_cameras=_int(raw, "empty_cameras", 0),
        resize_imgs_with_padding=tuple(resize) if resize else None,
        dtype=str(raw.get("dtype", "float32")),
    )
    if cfg.n_action_steps > cfg.chunk_size:
        raise UserError(f"{where}: n_action_steps {cfg.n_action_steps} exceeds chunk_size {cfg.chunk_size}")
    if cfg.state_dim > cfg.max_state_dim:
        raise UserError(f"{where}: the state has {cfg.state_dim} dims, more than max_state_dim {cfg.max_state_dim}")
    if cfg.dtype not in ("float32", "bfloat16"):
        raise UserError(f"{where}: dtype {cfg.dtype!r}; X-VLA runs in float32 or bfloat16")
    return cfg
