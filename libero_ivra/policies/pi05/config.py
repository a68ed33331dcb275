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
from libero_ivra.policies.lerobot.config import MAX_COUNT, LeRobotConfig, limited

CONFIG_FILE = "config.json"
SHAPE_FILE = "libero_ivra_shape.json"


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


@dataclass(frozen=True, kw_only=True)
class Pi05Config(LeRobotConfig):
    """The fields of LeRobot's ``PI05Config`` that inference reads (configuration_pi05.py), beyond the
    common ones; ``image_keys`` are the present cameras and the ``empty_cameras`` slots follow them
    (configuration_pi05.py:118-126)."""

    shape: Pi05Shape
    tokenizer_max_length: int = limited(200, at_least=1, at_most=MAX_COUNT)
    num_inference_steps: int = limited(10, at_least=1, at_most=MAX_COUNT)
    image_resolution: tuple[int, int] = limited((224, 224), at_least=1, at_most=MAX_COUNT)
    state_norm: str = "QUANTILES"
    action_norm: str = "QUANTILES"
    dtype: str = "float32"

    @property
    def prefix_len(self) -> int:
        return self.n_image_slots * self.shape.tokens_per_image + self.tokenizer_max_length

    def problems(self) -> list[str]:
        problems = super().problems()
        side = self.shape.vision.image
        if self.image_resolution != (side, side):
            problems.append(f"image_resolution {list(self.image_resolution)} differs from SigLIP's {side}")
        return problems


def read_config(folder: Path) -> Pi05Config:
    """``config.json`` (and ``libero_ivra_shape.json`` when present) of a π0.5 checkpoint folder."""
    path = Path(folder) / CONFIG_FILE
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"π0.5 checkpoint {folder} has no {CONFIG_FILE}") from None
    except (OSError, ValueError) as error:
        raise UserError(f"π0.5 checkpoint config {path} is unreadable: {error}") from None
    if not isinstance(raw, dict) or raw.get("type") != "pi05":
        found = raw.get("type") if isinstance(raw, dict) else None
        raise UserError(f"{path} is a LeRobot {found!r} checkpoint, not 'pi05'") from None
    mapping = raw.get("normalization_mapping") or {}
    return Pi05Config.from_dict(raw, str(path), shape=_shape(folder, raw),
                                state_norm=str(mapping.get("STATE", "QUANTILES")),
                                action_norm=str(mapping.get("ACTION", "QUANTILES")))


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
