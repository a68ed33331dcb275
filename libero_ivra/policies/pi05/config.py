"""π0.5 checkpoint configuration: LeRobot's ``config.json`` and the network shape, without torch.

A LeRobot π0.5 checkpoint names its sizes only by variant (``paligemma_variant: gemma_2b``,
``action_expert_variant: gemma_300m``); the sizes are LeRobot's ``get_gemma_config`` table
(pi05.md 4, ``modeling_pi05.py:304-325``) and PaliGemma's default SigLIP so400m/14 with
intermediate 4304 (``:363-367``). A checkpoint built at another size (the tiny test
checkpoints) states its shape in ``libero_ivra_shape.json`` next to the weights: the one
file of a π0.5 folder that LeRobot does not write. The loader checks every tensor's shape
against the shape used, so a wrong shape file is one line, not a silent mismatch.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from libero_ivra.errors import UserError

CONFIG_FILE = "config.json"
SHAPE_FILE = "libero_ivra_shape.json"
#: LeRobot's LIBERO input keys (env processor output); image slots follow config order.
STATE_KEY = "observation.state"
IMAGE_PREFIX = "observation.images."


@dataclass(frozen=True)
class GemmaShape:
    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    num_kv_heads: int
    head_dim: int


@dataclass(frozen=True)
class SiglipShape:
    hidden: int = 1152
    layers: int = 27
    heads: int = 16
    mlp: int = 4304
    patch: int = 14
    image: int = 224


#: ``modeling_pi05.get_gemma_config`` (lerobot@v0.4.4 :304-325).
GEMMA_VARIANTS = {
    "gemma_2b": GemmaShape(width=2048, depth=18, mlp_dim=16_384, num_heads=8, num_kv_heads=1, head_dim=256),
    "gemma_300m": GemmaShape(width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256),
}
VOCAB_SIZE = 257_152


@dataclass(frozen=True)
class Pi05Shape:
    """Every size of the network: the VLM Gemma, the action expert, SigLIP, the vocabulary."""

    vlm: GemmaShape
    expert: GemmaShape
    vision: SiglipShape = field(default_factory=SiglipShape)
    vocab: int = VOCAB_SIZE

    @property
    def tokens_per_image(self) -> int:
        return (self.vision.image // self.vision.patch) ** 2

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=1)

    @classmethod
    def from_dict(cls, data: dict) -> Pi05Shape:
        return cls(vlm=GemmaShape(**data["vlm"]), expert=GemmaShape(**data["expert"]),
                   vision=SiglipShape(**data["vision"]), vocab=int(data["vocab"]))


@dataclass(frozen=True)
class Pi05Config:
    """The fields of LeRobot's ``PI05Config`` that inference reads (configuration_pi05.py)."""

    shape: Pi05Shape
    image_keys: tuple[str, ...]  # present cameras, config order (observation.images.*)
    empty_cameras: int
    state_dim: int
    action_dim: int
    chunk_size: int = 50
    n_action_steps: int = 50
    max_state_dim: int = 32
    max_action_dim: int = 32
    num_inference_steps: int = 10
    min_period: float = 4e-3
    max_period: float = 4.0
    image_resolution: tuple[int, int] = (224, 224)
    tokenizer_max_length: int = 200
    state_norm: str = "QUANTILES"
    action_norm: str = "QUANTILES"
    dtype: str = "float32"

    @property
    def n_image_slots(self) -> int:
        return len(self.image_keys) + self.empty_cameras

    @property
    def prefix_len(self) -> int:
        return self.n_image_slots * self.shape.tokens_per_image + self.tokenizer_max_length


def read_config(folder: Path) -> Pi05Config:
    """``config.json`` (and ``libero_ivra_shape.json`` when present) of a π0.5 checkpoint folder."""
    path = Path(folder) / CONFIG_FILE
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"π0.5 checkpoint {folder} has no {CONFIG_FILE}") from None
    except (OSError, ValueError) as error:
        raise UserError(f"π0.5 checkpoint config {path} is unreadable: {error}") from None
    if raw.get("type") != "pi05":
        raise UserError(f"{path} is a LeRobot {raw.get('type')!r} checkpoint, not 'pi05'") from None
    shape = _shape(folder, raw)
    inputs = raw.get("input_features") or {}
    # Empty-camera slots are written into input_features by LeRobot's config (``empty_camera_i``,
    # configuration_pi05.py:118-126); they are the `empty_cameras` slots, placed after the present ones.
    images = tuple(k for k, v in inputs.items() if v.get("type") == "VISUAL" and not _is_empty_camera(k))
    state = inputs.get(STATE_KEY)
    action = (raw.get("output_features") or {}).get("action")
    if state is None or action is None or not images:
        raise UserError(f"{path} lacks {STATE_KEY}, an image input or the action output")
    mapping = raw.get("normalization_mapping") or {}
    res = tuple(raw.get("image_resolution", (224, 224)))
    if res != (shape.vision.image, shape.vision.image):
        raise UserError(f"{path}: image_resolution {list(res)} differs from SigLIP's {shape.vision.image}")
    return Pi05Config(
        shape=shape, image_keys=images, empty_cameras=int(raw.get("empty_cameras", 0)),
        state_dim=int(state["shape"][0]), action_dim=int(action["shape"][0]),
        chunk_size=int(raw.get("chunk_size", 50)), n_action_steps=int(raw.get("n_action_steps", 50)),
        max_state_dim=int(raw.get("max_state_dim", 32)), max_action_dim=int(raw.get("max_action_dim", 32)),
        num_inference_steps=int(raw.get("num_inference_steps", 10)),
        min_period=float(raw.get("min_period", 4e-3)), max_period=float(raw.get("max_period", 4.0)),
        image_resolution=res, tokenizer_max_length=int(raw.get("tokenizer_max_length", 200)),
        state_norm=str(mapping.get("STATE", "QUANTILES")), action_norm=str(mapping.get("ACTION", "QUANTILES")),
        dtype=str(raw.get("dtype", "float32")),
    )


def _is_empty_camera(key: str) -> bool:
    return key.startswith(IMAGE_PREFIX + "empty_camera_")


def _shape(folder: Path, raw: dict) -> Pi05Shape:
    side = Path(folder) / SHAPE_FILE
    if side.is_file():
        try:
            return Pi05Shape.from_dict(json.loads(side.read_text()))
        except (ValueError, KeyError, TypeError) as error:
            raise UserError(f"{side} is not a π0.5 shape file: {error}") from None
    try:
        vlm = GEMMA_VARIANTS[raw.get("paligemma_variant", "gemma_2b")]
        expert = GEMMA_VARIANTS[raw.get("action_expert_variant", "gemma_300m")]
    except KeyError as error:
        raise UserError(f"{folder}/{CONFIG_FILE}: unknown Gemma variant {error}") from None
    return Pi05Shape(vlm=vlm, expert=expert)
