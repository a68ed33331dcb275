"""IVRA's settings: which layers, where in the layer, how strongly, from which affinity features."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

POSITIONS = ("P0", "P1", "P2", "P3", "P4", "output")
#: Which tokens of each image IVRA mixes: ``patches`` (the image's patch tokens only) or
#: ``released`` (FLOWER's released IVRA overlay: ``[v*N, (v+1)*N)`` with N patches per view,
#: i.e. each view's pooled token included and the spans shifted; only FLOWER has that layout).
SPANS = ("patches", "released")


@dataclass(frozen=True)
class IVRAConfig:
    """IVRA settings; part of the run spec and its hash.

    enabled: apply IVRA at all.
    layers: language-model layer indices (one, or several consecutive ones).
    position: where inside the layer the mix is applied (see POSITIONS).
    lam: mixing weight lambda in [0, 1].
    source: which vision-encoder features build the affinity (model specific, e.g. "dino:-2").
    clip_negative: clip negative cosines to 0 before normalising rows (the paper); the
        released FLOWER code does not clip.
    spans: which tokens of each image are mixed (see SPANS).
    """

    enabled: bool = False
    layers: tuple[int, ...] = field(default=(20,))
    position: str = "P0"
    lam: float = 0.3
    source: str = ""
    clip_negative: bool = True
    spans: str = "patches"

    def __post_init__(self) -> None:
        object.__setattr__(self, "layers", tuple(int(x) for x in self.layers))
        if self.position not in POSITIONS:
            raise ValueError(f"IVRA position must be one of {', '.join(POSITIONS)}, got {self.position!r}")
        if self.spans not in SPANS:
            raise ValueError(f"IVRA spans must be one of {', '.join(SPANS)}, got {self.spans!r}")
        if not 0.0 <= float(self.lam) <= 1.0:
            raise ValueError(f"IVRA lambda must lie in [0, 1], got {self.lam}")
        if not self.layers:
            raise ValueError("IVRA needs at least one layer")
        ordered = sorted(self.layers)
        if any(b - a != 1 for a, b in zip(ordered, ordered[1:])):
            raise ValueError(f"IVRA layers must be consecutive, got {list(self.layers)}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["layers"] = list(self.layers)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "IVRAConfig":
        known = {k: d[k] for k in ("enabled", "layers", "position", "lam", "source", "clip_negative", "spans") if k in d}
        unknown = set(d) - set(known)
        if unknown:
            raise ValueError(f"unknown IVRA settings: {', '.join(sorted(unknown))}")
        return cls(**known)
