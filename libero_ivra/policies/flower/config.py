"""FLOWER configuration: the Hydra ``model`` section, the Florence-2 sizes and the image transforms.

A released checkpoint folder holds ``model.safetensors`` and a Hydra config (``config.yaml``, or a
``config.json`` that is YAML text). The Hydra config names the VLM (``vlm_path``) but not its sizes;
those come from a ``florence2_config.json`` next to the weights when there is one (tiny checkpoints,
the golden fixture) and otherwise from the published Florence-2-large sizes (flower.md 1.1). Sizes
that the weights themselves fix (vocabulary rows after the ``<Flow>`` resize, the encoder position
table, the number of layers) are always read from the weights.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from libero_ivra.errors import UserError
from libero_ivra.policies.florence2.sizes import FLORENCE2_LARGE_TEXT, FLORENCE2_LARGE_VISION, native_vision

#: ``generate_policy_prompt(..., robot_name="Franka Panda", action_space="Delta End-Effector",
#: num_arms="1", prompt_style="minimal")`` (FVC flower/models/utils.py); note the two spaces.
PROMPT_TEMPLATE = "Agent Type: 1-arm Franka Panda, Action Space: Delta End-Effector,  Task Instruction: {instruction}"
#: ``_get_text_embeddings``: ``truncation=True, max_length=77``.
PROMPT_MAX_TOKENS = 77

#: LIBERO val transforms of FVC conf/datamodule/transforms/libero_transforms.yaml: Resize(112), /255,
#: CLIP normalisation. Used when a checkpoint config has no ``datamodule.transforms.val``.
REFERENCE_IMAGE_SIZE = 112
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)

KNOWN_VLMS = {"microsoft/Florence-2-large": (FLORENCE2_LARGE_VISION, FLORENCE2_LARGE_TEXT)}

#: Head flags this implementation reproduces (FVC conf/model/flower.yaml); other values are refused.
REQUIRED_FLAGS = {
    "use_cross_attn": True,
    "action_type_adaln": True,
    "use_adaln_cond": False,
    "use_readout_token": False,
    "use_proprio": False,
    "use_rope": True,
}


@dataclass(frozen=True)
class ImageTransform:
    """One camera's val transform: uint8 resize (antialiased), /255, normalise."""

    size: int = REFERENCE_IMAGE_SIZE
    mean: tuple[float, float, float] = CLIP_MEAN
    std: tuple[float, float, float] = CLIP_STD


@dataclass(frozen=True)
class FlowerConfig:
    """Everything needed to build the FLOWER module tree.

    vision: ``Florence2VisionConfig`` keyword arguments (native names).
    text: ``BartConfig`` keyword arguments for the encoder (decoder sizes are irrelevant).
    The head fields follow FVC ``FLOWERVLA.__init__``; ``lora_dim`` is FlowBlock's fixed adaLN
    down-projection width and ``frequency`` the constant control frequency fed to the
    frequency embedder (``encode_observations``: ``ones * 3``).
    """

    vision: dict[str, Any]
    text: dict[str, Any]
    dit_dim: int = 1024
    n_heads: int = 16
    n_layers: int = 18
    act_window_size: int = 10
    action_dim: int = 7
    sampling_steps: int = 4
    rope_theta: float = 32.0
    query_seq_len: int = 100
    use_second_view: bool = True
    lora_dim: int = 256
    frequency: float = 3.0
    transform: ImageTransform = field(default_factory=ImageTransform)

    @property
    def context_dim(self) -> int:
        return int(self.text["d_model"])

    @property
    def num_views(self) -> int:
        return 2 if self.use_second_view else 1

    @property
    def mlp_hidden(self) -> int:
        """SwiGLU width: ``find_multiple(int(2 * 4 * dim / 3), 256)`` (FVC SwiGlu)."""
        n = int(2 * 4 * self.dit_dim / 3)
        return int(math.ceil(n / 256) * 256)

    def grid(self) -> int:
        """DaViT output side g for the configured input size (strides and paddings of the convs)."""
        side = self.transform.size
        for k, s, p in zip(self.vision["patch_size"], self.vision["patch_stride"], self.vision["patch_padding"]):
            side = (side + 2 * p - k) // s + 1
        return side


def read_hydra_config(path: Path) -> dict[str, Any]:
    """Parse a Hydra config; ``config.json`` files of released repos are YAML text, so YAML it is."""
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as e:
        raise UserError(f"FLOWER config {path} is not valid YAML/JSON: {str(e).splitlines()[0]}") from None
    if not isinstance(data, dict):
        raise UserError(f"FLOWER config {path} is not a mapping")
    return data


_INTERPOLATION = re.compile(r"\$\{([^${}]*)\}")
_ABSOLUTE_KEY = re.compile(r"[A-Za-z_][\w-]*(\.[A-Za-z_][\w-]*)*")


def resolve_interpolations(root: Mapping[str, Any], value: Any, key: str, _seen: tuple[str, ...] = ()) -> Any:
    """Resolve Hydra/OmegaConf ``${a.b}`` references to other keys of the same config.

    A value that is exactly one reference takes the referenced value (with its type); a
    reference inside a longer string is substituted as text. Resolvers (``${oc.env:X}``,
    ``${now:...}``), relative references and references to missing keys cannot be resolved
    without Hydra and are refused with the key that holds them.
    """
    if isinstance(value, list):
        return [resolve_interpolations(root, v, key, _seen) for v in value]
    if isinstance(value, dict):
        return {k: resolve_interpolations(root, v, f"{key}.{k}", _seen) for k, v in value.items()}
    if not isinstance(value, str) or "${" not in value:
        return value

    def lookup(ref: str) -> Any:
        if not _ABSOLUTE_KEY.fullmatch(ref) or ref in _seen:
            raise UserError(f"FLOWER config: {key} = {value!r} uses a Hydra interpolation that cannot be resolved here; "
                            "write the value itself into the config")
        node: Any = root
        for part in ref.split("."):
            if not isinstance(node, Mapping) or part not in node:
                raise UserError(f"FLOWER config: {key} = {value!r} refers to {ref!r}, which the config does not define")
            node = node[part]
        return resolve_interpolations(root, node, ref, (*_seen, ref))

    whole = _INTERPOLATION.fullmatch(value)
    if whole:
        return lookup(whole.group(1))
    if "${" in _INTERPOLATION.sub("", value):
        raise UserError(f"FLOWER config: {key} = {value!r} uses a Hydra interpolation that cannot be resolved here; "
                        "write the value itself into the config")
    return _INTERPOLATION.sub(lambda m: str(lookup(m.group(1))), value)


def image_transform(hydra: Mapping[str, Any]) -> tuple[ImageTransform, bool]:
    """The val transform from ``datamodule.transforms.val``; returns (transform, found).

    Both cameras (``rgb_static``, ``rgb_gripper``) must agree: they share one vision pass.
    Falls back to the FVC LIBERO reference (Resize 112, CLIP mean/std) when the section is absent.
    """
    val = ((hydra.get("datamodule") or {}).get("transforms") or {}).get("val") or {}
    found = {}
    for camera in ("rgb_static", "rgb_gripper"):
        steps = resolve_interpolations(hydra, val.get(camera), f"datamodule.transforms.val.{camera}")
        if not steps:
            continue
        size, mean, std = REFERENCE_IMAGE_SIZE, CLIP_MEAN, CLIP_STD
        for step in steps:
            target = str(step.get("_target_", ""))
            if target.endswith("Resize"):
                raw = step["size"]
                size = int(raw[0] if isinstance(raw, (list, tuple)) else raw)
            elif target.endswith("Normalize"):
                mean = tuple(float(x) for x in step["mean"])
                std = tuple(float(x) for x in step["std"])
        found[camera] = ImageTransform(size, mean, std)
    if not found:
        return ImageTransform(), False
    transforms = set(found.values())
    if len(transforms) > 1:
        raise UserError("FLOWER config: rgb_static and rgb_gripper val transforms differ; one vision pass needs one size")
    return transforms.pop(), True


def florence_sizes(folder: Path, vlm_path: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """Vision and text sizes: ``florence2_config.json`` in the folder, else the known VLM table."""
    path = folder / "florence2_config.json"
    if path.is_file():
        raw = json.loads(path.read_text(encoding="utf-8"))
        v, t = raw["vision_config"], raw["text_config"]
        vision = native_vision(v, raw.get("projection_dim"))
        text = {k: t[k] for k in FLORENCE2_LARGE_TEXT if k in t}
        return vision, text
    if vlm_path in KNOWN_VLMS:
        vision, text = KNOWN_VLMS[vlm_path]
        return dict(vision), dict(text)
    raise UserError(
        f"FLOWER checkpoint {folder} uses VLM {vlm_path!r} with unknown sizes; put its florence2_config.json next to the weights"
    )


def flower_config(folder: Path, hydra: Mapping[str, Any], shapes: Mapping[str, tuple[int, ...]]) -> tuple[FlowerConfig, bool]:
    """Build the config from the Hydra ``model`` section and the (native-named) weight shapes.

    Returns (config, transform_found). ``shapes`` must be keyed by native names (see keymap.py).
    """
    section = hydra.get("model", hydra)
    prefix = "model." if "model" in hydra else ""

    def get(key: str, default: Any, kind: Any = None) -> Any:
        value = resolve_interpolations(hydra, section.get(key, default), prefix + key)
        try:
            return value if kind is None else kind(value)
        except (TypeError, ValueError):
            raise UserError(f"FLOWER config: {prefix + key} = {value!r} is not a valid {kind.__name__}") from None

    for flag, want in REQUIRED_FLAGS.items():
        if flag in section and bool(get(flag, want)) != want:
            raise UserError(f"FLOWER config sets {flag}={get(flag, want)}; only {flag}={want} (the released LIBERO setup) is supported")
    vision, text = florence_sizes(folder, str(get("vlm_path", "microsoft/Florence-2-large")))
    try:
        rows, _ = shapes["vlm.encoder.embed_tokens.weight"]
        positions, _ = shapes["vlm.encoder.embed_positions.weight"]
    except KeyError as e:
        raise UserError(f"FLOWER checkpoint {folder} lacks the weight {e.args[0]}") from None
    layers = {k.split(".")[3] for k in shapes if k.startswith("vlm.encoder.layers.")}
    text.update(
        vocab_size=rows,
        max_position_embeddings=positions - 2,  # BartLearnedPositionalEmbedding keeps an offset of 2
        encoder_layers=len(layers),
        pad_token_id=1,
        bos_token_id=0,
        eos_token_id=2,
    )
    transform, found = image_transform(hydra)
    cfg = FlowerConfig(
        vision=vision,
        text=text,
        dit_dim=get("dit_dim", 1024, int),
        n_heads=get("n_heads", 16, int),
        n_layers=get("n_layers", 18, int),
        act_window_size=get("act_window_size", 10, int),
        action_dim=get("action_dim", 7, int),
        sampling_steps=get("num_sampling_steps", 4, int),
        rope_theta=get("rope_theta", 32.0, float),
        query_seq_len=get("query_seq_len", 100, int),
        use_second_view=get("use_second_view", True, bool),
        transform=transform,
    )
    if cfg.action_dim != 7:
        raise UserError(f"FLOWER config has action_dim={cfg.action_dim}; LIBERO needs 7 (eef_delta)")
    return cfg, found
