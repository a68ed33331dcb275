"""The fields every LeRobot VLA config shares, and their reading from ``config.json``, once.

LeRobot writes a policy's config with draccus (``lerobot@v0.4.4:src/lerobot/configs/policies.py``
``PreTrainedConfig``): the features (``input_features`` / ``output_features``, each ``{"type",
"shape"}``) and the fields its VLA configs repeat (``chunk_size``, ``n_action_steps``, the padded
``max_state_dim`` / ``max_action_dim``, ``empty_cameras``, the flow-matching time embedding's
``min_period`` / ``max_period``, ``tokenizer_max_length``). A kind's config (SmolVLA, π0.5, X-VLA)
subclasses ``LeRobotConfig``, adds its own fields with LeRobot's defaults, and is read by
``from_dict``: every dataclass field named in the file is read with its declared type (an int is a
JSON integer, a float a finite number, a tuple a list of the right length), then ``problems()``
(which a kind extends) is checked. Either is one ``UserError`` line. No torch here: a config is data.
"""

from __future__ import annotations

import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Any, Self

from libero_ivra.errors import UserError

STATE_KEY = "observation.state"
ACTION_KEY = "action"
IMAGE_PREFIX = "observation.images."
#: Keys LeRobot adds to ``input_features`` for ``empty_cameras`` (configuration_pi05.py:118-126,
#: configuration_smolvla.py:120-127); they are the empty slots, not cameras to render.
EMPTY_CAMERA_PREFIX = IMAGE_PREFIX + "empty_camera_"
#: Fields taken from the features, never read by name.
FEATURE_FIELDS = ("image_keys", "state_dim", "action_dim")
#: Our bound on ``chunk_size`` (LeRobot sets none): a chunk longer than LIBERO's longest episode
#: (520 steps, libero_10) is never executed, and ``chunk_size = 1e9`` would allocate 128 GB of noise.
MAX_CHUNK = 1000
#: Our bound on step counts and token lengths, far above any released checkpoint's (10 steps, 200 tokens).
MAX_COUNT = 10_000


def limited(default: Any, *, at_least: float | None = None, above: float | None = None,
            at_most: float | None = None) -> Any:
    """A dataclass field whose value (or each value of a tuple) must lie in the given range."""
    return field(default=default, metadata={"at_least": at_least, "above": above, "at_most": at_most})


@dataclass(frozen=True, kw_only=True)
class LeRobotConfig:
    """The fields of LeRobot's VLA configs that every kind's inference reads."""

    image_keys: tuple[str, ...]  # the present cameras (VISUAL inputs but the empty slots), config order
    state_dim: int
    action_dim: int
    empty_cameras: int = limited(0, at_least=0, at_most=MAX_COUNT)
    chunk_size: int = limited(50, at_least=1, at_most=MAX_CHUNK)
    n_action_steps: int = limited(50, at_least=1, at_most=MAX_CHUNK)
    max_state_dim: int = limited(32, at_least=1, at_most=MAX_COUNT)
    max_action_dim: int = limited(32, at_least=1, at_most=MAX_COUNT)
    min_period: float = limited(4e-3, above=0)
    max_period: float = limited(4.0, above=0)
    tokenizer_max_length: int = limited(48, at_least=1, at_most=MAX_COUNT)

    @property
    def n_image_slots(self) -> int:
        return len(self.image_keys) + self.empty_cameras

    @classmethod
    def from_dict(cls, raw: Mapping[str, Any], source: str, **given: Any) -> Self:
        """The config of a LeRobot ``config.json`` (``raw``): the features, every field it names, and
        ``given`` (fields a kind derives itself); ``source`` names the file in errors."""
        hints = typing.get_type_hints(cls)
        values = {f.name: read_value(raw[f.name], hints[f.name], f"{source}: {f.name}")
                  for f in fields(cls) if f.name in raw and f.name not in given and f.name not in FEATURE_FIELDS}
        return cls(**read_features(raw, source), **values, **given).checked(source)

    def with_settings(self, settings: Mapping[str, Any], source: str) -> Self:
        """This config with some fields set by the user (a preset's ``[model]`` table), read and checked
        as the file's own: a 0 is refused, never replaced by the checkpoint's value."""
        hints = typing.get_type_hints(type(self))
        values = {name: read_value(value, hints[name], f"{source}: {name}") for name, value in settings.items()}
        return replace(self, **values).checked(source)

    def checked(self, source: str) -> Self:
        problems = self.problems()
        if problems:
            raise UserError(f"{source}: {'; '.join(problems)}")
        return self

    def problems(self) -> list[str]:
        """What makes this config unusable, each a short phrase (a kind extends the list)."""
        problems = [problem for f in fields(self) if (problem := _out_of_range(f, getattr(self, f.name)))]
        if self.state_dim < 1 or self.action_dim < 1:
            problems.append("the state and action features need a width of at least 1")
        if self.max_period <= self.min_period:
            problems.append(f"max_period {self.max_period} must exceed min_period {self.min_period}")
        if not 1 <= self.n_action_steps <= self.chunk_size:
            problems.append(f"n_action_steps {self.n_action_steps} must lie in 1..chunk_size {self.chunk_size}")
        if self.state_dim > self.max_state_dim or self.action_dim > self.max_action_dim:
            problems.append("state or action wider than max_state_dim / max_action_dim")
        return problems


def read_features(raw: Mapping[str, Any], source: str) -> dict[str, Any]:
    """``image_keys``, ``state_dim`` and ``action_dim`` from LeRobot's ``input_features`` / ``output_features``."""
    inputs, outputs = raw.get("input_features") or {}, raw.get("output_features") or {}
    if not isinstance(inputs, Mapping) or not isinstance(outputs, Mapping):
        raise UserError(f"{source}: input_features and output_features must be JSON objects")
    images = tuple(k for k, f in inputs.items() if _type(f) == "VISUAL" and not k.startswith(EMPTY_CAMERA_PREFIX))
    state, action = inputs.get(STATE_KEY), outputs.get(ACTION_KEY)
    if _type(state) != "STATE" or _type(action) != "ACTION" or not images:
        raise UserError(f"{source}: needs a VISUAL input, a STATE input {STATE_KEY!r} and an ACTION output {ACTION_KEY!r}")
    return {"image_keys": images, "state_dim": _width(state, STATE_KEY, source),
            "action_dim": _width(action, ACTION_KEY, source)}


def read_value(value: Any, hint: Any, where: str) -> Any:
    """``value`` read from JSON as the type ``hint`` (int, float, bool, str, tuples of them, optional)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        (hint,) = [a for a in args if a is not type(None)]
        return read_value(value, hint, where)
    if origin is tuple:
        many = len(args) == 2 and args[1] is Ellipsis
        if not isinstance(value, list | tuple) or (not many and len(value) != len(args)):
            raise UserError(f"{where} is {value!r}, not a list of {'some' if many else len(args)} values")
        item_hints = [args[0]] * len(value) if many else list(args)
        return tuple(read_value(v, h, f"{where}[{i}]") for i, (v, h) in enumerate(zip(value, item_hints)))
    if hint is float and isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value):
        return float(value)
    if hint in (int, str, bool) and isinstance(value, hint) and (hint is bool or not isinstance(value, bool)):
        return value
    raise UserError(f"{where} is {value!r}, not {_NAMES.get(hint, hint)}")


_NAMES = {int: "an integer", float: "a finite number", bool: "true or false", str: "a string"}


def _out_of_range(f: Any, value: Any) -> str | None:
    """A phrase naming the field when its value (or a value of its tuple) lies outside its range."""
    limits = {k: v for k, v in f.metadata.items() if k in ("at_least", "above", "at_most") and v is not None}
    if not limits:
        return None
    values = value if isinstance(value, tuple) else (value,)
    for v in values:
        if v is None:
            continue
        if (v < limits.get("at_least", v) or v > limits.get("at_most", v)
                or ("above" in limits and v <= limits["above"])):
            low = f"> {limits['above']}" if "above" in limits else f">= {limits.get('at_least')}"
            high = f" and <= {limits['at_most']}" if "at_most" in limits else ""
            return f"{f.name} {value!r} must be {low}{high}"
    return None


def _type(feature: Any) -> Any:
    return feature.get("type") if isinstance(feature, Mapping) else None


def _width(feature: Mapping[str, Any], key: str, source: str) -> int:
    shape = feature.get("shape")
    if not isinstance(shape, list) or len(shape) != 1:
        raise UserError(f"{source}: feature {key!r} has shape {shape!r}, not [width]")
    return read_value(shape[0], int, f"{source}: feature {key!r} width")
