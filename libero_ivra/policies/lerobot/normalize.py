"""LeRobot's normalisation with its exact arithmetic (``lerobot@v0.4.4:src/lerobot/processor/
normalize_processor.py:294-385``).

Per feature type (``VISUAL``, ``STATE``, ``ACTION``) a mode from the checkpoint's ``norm_map``:

- ``IDENTITY``: unchanged.
- ``MEAN_STD``: ``(x - mean) / (std + eps)``; inverse ``x * std + mean`` (no eps). No clipping.
- ``MIN_MAX``: ``2 (x - min) / d - 1``, inverse ``(x + 1) / 2 * d + min``, ``d = max - min`` with 0 -> eps.
- ``QUANTILES``: ``2 (x - q01) / d - 1``, inverse ``(x + 1) * d / 2 + q01``, ``d = q99 - q01`` with 0 -> eps.
- ``QUANTILE10``: as QUANTILES with q10 / q90.

The statistics are cast to the input's dtype and device before the arithmetic, as LeRobot does
(:318-321). Fidelity note: LeRobot leaves a feature unchanged when its statistics are absent
(:308); here a feature whose mode needs statistics and lacks them is an error at load. LeRobot
checks no statistic's values either; ``check_statistics`` refuses at load what would make every
action wrong (a non-finite value, a wrong length, a negative std, ``min > max``, a std of 0 in
every dimension) and names the dimensions a std of 0 makes constant (``/ (0 + eps)``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch

MODES = ("IDENTITY", "MEAN_STD", "MIN_MAX", "QUANTILES", "QUANTILE10")
#: The statistics each mode reads.
NEEDED = {"IDENTITY": (), "MEAN_STD": ("mean", "std"), "MIN_MAX": ("min", "max"), "QUANTILES": ("q01", "q99"),
          "QUANTILE10": ("q10", "q90")}
DEFAULT_EPS = 1e-8
#: The pairs that must be ordered, per mode.
BOUNDS = {"MIN_MAX": ("min", "max"), "QUANTILES": ("q01", "q99"), "QUANTILE10": ("q10", "q90")}


@dataclass(frozen=True)
class Feature:
    """One normalised feature: its LeRobot key (``observation.state``), type and mode."""

    key: str
    type: str  # VISUAL, STATE, ACTION, ...
    mode: str  # one of MODES


class Normalizer:
    """The (un)normaliser of one pipeline step: ``features`` by key and their statistics.

    ``stats[key][name]`` holds float32 tensors (``mean``, ``std``, ``q01``, ...).
    """

    def __init__(self, features: Mapping[str, Feature], stats: Mapping[str, Mapping[str, torch.Tensor]],
                 eps: float = DEFAULT_EPS) -> None:
        for f in features.values():
            if f.mode not in MODES:
                raise ValueError(f"unknown normalisation mode {f.mode!r} for {f.key} (known: {', '.join(MODES)})")
            lacking = [s for s in NEEDED[f.mode] if s not in stats.get(f.key, {})]
            if lacking:
                raise ValueError(f"{f.mode} normalisation of {f.key} needs the statistics {', '.join(lacking)}")
        self.features = dict(features)
        self.stats = {k: dict(v) for k, v in stats.items()}
        self.eps = float(eps)

    def mode(self, key: str) -> str:
        return self.features[key].mode if key in self.features else "IDENTITY"

    def _stat(self, key: str, name: str, like: torch.Tensor) -> torch.Tensor:
        return self.stats[key][name].to(device=like.device, dtype=like.dtype)

    def _denominator(self, key: str, low: str, high: str, x: torch.Tensor) -> torch.Tensor:
        d = self._stat(key, high, x) - self._stat(key, low, x)
        return torch.where(d == 0, torch.tensor(self.eps, device=x.device, dtype=x.dtype), d)

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        """``x`` of feature ``key`` in the model's space."""
        mode = self.mode(key)
        if mode == "IDENTITY":
            return x
        if mode == "MEAN_STD":
            return (x - self._stat(key, "mean", x)) / (self._stat(key, "std", x) + self.eps)
        low, high = BOUNDS[mode]
        return 2.0 * (x - self._stat(key, low, x)) / self._denominator(key, low, high, x) - 1.0

    def unnormalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        """``x`` of feature ``key`` back from the model's space."""
        mode = self.mode(key)
        if mode == "IDENTITY":
            return x
        if mode == "MEAN_STD":
            return x * self._stat(key, "std", x) + self._stat(key, "mean", x)
        if mode == "MIN_MAX":
            return (x + 1) / 2 * self._denominator(key, "min", "max", x) + self._stat(key, "min", x)
        low, high = BOUNDS[mode]
        return (x + 1.0) * self._denominator(key, low, high, x) / 2.0 + self._stat(key, low, x)


def check_statistics(normalizer: Normalizer, widths: Mapping[str, int]) -> list[str]:
    """Raise ``ValueError`` naming the first statistic that would make a normalised feature wrong;
    return a note per feature whose std is 0 in some dimensions (they become constants).

    ``widths[key]`` is the feature's length (its ``shape``); every statistic its mode reads must have it.
    """
    notes = []
    for f in normalizer.features.values():
        stats = {name: normalizer.stats[f.key][name].reshape(-1) for name in NEEDED[f.mode]}
        for name, values in stats.items():
            width = widths.get(f.key)
            if width is not None and values.numel() != width:
                raise ValueError(f"{f.key}.{name} has {values.numel()} values, the feature {width}")
            bad = (~torch.isfinite(values)).nonzero()
            if len(bad):
                i = int(bad[0])
                raise ValueError(f"{f.key}.{name}[{i}] must be a finite number, got {values[i].item()}")
        if f.mode == "MEAN_STD":
            std = stats["std"]
            if (std < 0).any():
                i = int((std < 0).nonzero()[0])
                raise ValueError(f"{f.key}.std[{i}] is {std[i].item():g}: a std cannot be negative")
            zero = (std == 0).nonzero().reshape(-1).tolist()
            if len(zero) == std.numel():
                raise ValueError(f"{f.key}.std is 0 in every dimension: every {f.key} would be its mean")
            if zero:
                notes.append(f"{f.key}.std is 0 in dimension(s) {', '.join(map(str, zero))}: LeRobot divides by "
                             f"std + {normalizer.eps:g}, so those dimensions are constant")
        elif f.mode in BOUNDS:
            low, high = BOUNDS[f.mode]
            wrong = (stats[low] > stats[high]).nonzero().reshape(-1).tolist()
            if wrong:
                i = wrong[0]
                raise ValueError(f"{f.key}.{low}[{i}] {stats[low][i].item():g} exceeds {high}[{i}] "
                                 f"{stats[high][i].item():g}")
    return notes
