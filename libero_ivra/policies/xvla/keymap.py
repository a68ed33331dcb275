"""X-VLA checkpoint keys -> this package's module names.

LeRobot's layout (``XVLAPolicy.save_pretrained``; xvla_tiny README): every key under ``model.``;
Florence-2 in remote-code naming under ``model.vlm.`` (florence2/keymap.py's rules), the token
embedding stored only as ``...encoder.embed_tokens.weight`` (``from_pretrained`` copies it to
``shared``, modeling_xvla.py:484-490: here it is the encoder's one table), the LM bias kept after
``lm_head`` is deleted (never read), and the soft-prompted transformer under ``model.transformer.``
with the same names as here.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field

import torch

from libero_ivra.errors import UserError
from libero_ivra.policies.florence2 import keymap as florence2_keymap

PREFIX = "model."
RULES: list[tuple[str, str]] = [*florence2_keymap.RULES, ("transformer.{rest}", "transformer.{rest}")]
_FORWARD, _BACKWARD = florence2_keymap.compile_rules(RULES)
_IGNORED = re.compile("|".join(f"(?:{p})" for p in florence2_keymap.IGNORED))


@dataclass
class Remapped:
    """Native tensors, and the checkpoint keys ignored on purpose or not understood."""

    tensors: dict[str, torch.Tensor] = field(default_factory=dict)
    ignored: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)


def remap(state_dict: Mapping[str, torch.Tensor], where: str) -> Remapped:
    """LeRobot-layout tensors under native names (``image_projection`` transposed into a Linear weight)."""
    out = Remapped()
    stripped = {k.removeprefix(PREFIX): k for k in state_dict}
    for key, original in stripped.items():
        if not original.startswith(PREFIX):
            out.unexpected.append(original)
            continue
        canonical = florence2_keymap.ALIASES.get(key)
        if canonical is not None and canonical in stripped:
            if not torch.equal(state_dict[original], state_dict[stripped[canonical]]):
                raise UserError(f"{where}: {original} and {stripped[canonical]} should be the same tied token "
                                "embedding but differ; the file is inconsistent")
            continue
        if _IGNORED.fullmatch(key):
            out.ignored.append(original)
            continue
        target = florence2_keymap.apply_rules(_FORWARD, key)
        if target is None:
            out.unexpected.append(original)
            continue
        value = state_dict[original]
        out.tensors[target] = value.t().contiguous() if key in florence2_keymap.TRANSPOSED else value
    return out


def to_lerobot(native: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Native tensors under LeRobot's names (the inverse of ``remap``; the embedding stored once, as the
    encoder's, the way ``save_pretrained`` writes it)."""
    out = {}
    for key, value in native.items():
        name = florence2_keymap.apply_rules(_BACKWARD, key)
        if name is None:
            raise KeyError(f"no LeRobot name for {key!r}")
        if name == "vlm.language_model.model.shared.weight":
            name = "vlm.language_model.model.encoder.embed_tokens.weight"
        out[PREFIX + name] = value.t().contiguous() if name in florence2_keymap.TRANSPOSED else value
    return out


def released_name(native: str) -> str:
    """The LeRobot name of a native key (for messages)."""
    name = florence2_keymap.apply_rules(_BACKWARD, native)
    return PREFIX + (name if name is not None else native)
