"""Explicit key map from FLOWER's released state-dict names to this package's module tree.

The canonical names are ``FLOWERVLA.state_dict()`` names (naming ``module``; flower.md 2.1,
fixture README "State-dict names"): Florence-2 remote-code naming under ``vlm.`` and FLOWER's
head at the top level. Two other spellings occur and are normalised first (an ``agent.``
prefix is stripped too):
- ``hub``, the mbreuss/flower_libero_* files: ``vlm.language_encoder.*`` for
  ``vlm.language_model.model.encoder.*``, ``vlm.language_shared.weight`` for
  ``vlm.language_model.model.shared.weight`` and ``vlm.language_final_logits_bias``;
- ``legacy``, which FLOWER's own ``_load_pretrained_weights`` also accepts:
  ``vlm.language_encoder.*`` with ``mlp.c_fc1/c_fc2/c_proj`` for ``mlp.fc1/fc2/proj``, and the
  shared embedding stored only as the encoder's ``embed_tokens``.
The shared embedding may be stored twice (``shared`` and the encoder's ``embed_tokens``); the
two copies must be equal.

The Florence-2 renames (DaViT, projector, encoder, the tied embedding) are florence2/keymap.py's,
shared with X-VLA. The same table, read backwards, writes tiny checkpoints in any of the three
namings (tiny.py).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field

import torch

from libero_ivra.errors import UserError
from libero_ivra.policies.florence2 import keymap as florence2_keymap

NAMINGS = ("module", "hub", "legacy")

#: (released template, native template): Florence-2's (florence2/keymap.py), then FLOWER's head.
RULES: list[tuple[str, str]] = [
    *florence2_keymap.RULES,
    ("dit.{i}.{rest}", "head.blocks.{i}.{rest}"),
    ("cond_norm.weight", "head.cond_norm.weight"),
    ("cond_linear.weight", "head.cond_linear.weight"),
    ("t_embedder.mlp.{j}.{p}", "head.t_embedder.mlp.{j}.{p}"),
    ("frequency_embedder.mlp.{j}.{p}", "head.frequency_embedder.mlp.{j}.{p}"),
    ("adaln.eef_delta.modCX.1.weight", "head.global_adaln.linear.weight"),
    ("action_encoders.eef_delta.{fc}.{p}", "head.action_encoder.{fc}.{p}"),
    ("action_decoders.eef_delta.{p}", "head.action_decoder.{p}"),
]

#: Released tensors that must be transposed into the native layout (and back).
TRANSPOSED = florence2_keymap.TRANSPOSED

#: Released keys stored twice: the alias is dropped when its canonical key is present.
ALIASES = florence2_keymap.ALIASES

#: Released keys that the LIBERO forward never reads (flower.md 2.1, fixture README): the LM
#: bias kept after ``lm_head`` is deleted, the other two action types (LIBERO is ``eef_delta``),
#: the unused action-space embedder, and a ``prompt_embeds`` that the released model would not
#: restore either (it is a plain attribute; see ``FLOWER.flow_embedding``).
IGNORED = [
    *florence2_keymap.IGNORED,
    r"(adaln|action_encoders|action_decoders|proprio_encoders)\.(joint_single|bimanual_nav)(\..+)?",
    r"action_space_embedder\..+",
    r"prompt_embeds",
]
_IGNORED = re.compile("|".join(f"(?:{p})" for p in IGNORED))

_ENCODER = ("vlm.language_model.model.encoder.", "vlm.language_encoder.")
#: (``module`` spelling, the naming's spelling) substring pairs per naming.
SPELLINGS: dict[str, list[tuple[str, str]]] = {
    "module": [],
    "hub": [
        _ENCODER,
        ("vlm.language_model.model.shared.", "vlm.language_shared."),
        ("vlm.language_model.final_logits_bias", "vlm.language_final_logits_bias"),
    ],
    "legacy": [_ENCODER, (".mlp.fc1.", ".mlp.c_fc1."), (".mlp.fc2.", ".mlp.c_fc2."), (".mlp.proj.", ".mlp.c_proj.")],
}
_NORMALISE = sorted({pair for pairs in SPELLINGS.values() for pair in pairs})
_FORWARD, _BACKWARD = florence2_keymap.compile_rules(RULES)
_apply = florence2_keymap.apply_rules


def normalise_released(key: str) -> str:
    """Strip ``agent.`` and rewrite the ``hub`` and ``legacy`` spellings to the ``module`` naming."""
    key = key.removeprefix("agent.")
    for canonical, other in _NORMALISE:
        key = key.replace(other, canonical)
    return key


def spell(name: str, naming: str) -> str:
    """A ``module``-naming key in another naming's spelling."""
    for canonical, other in SPELLINGS[naming]:
        name = name.replace(canonical, other)
    return name


def native_name(released: str) -> str | None:
    """The native name of a (normalised) released key, or None when no rule applies."""
    return _apply(_FORWARD, released)


def released_name(native: str, naming: str = "module") -> str:
    """The released name of a native key, in the given naming's spelling."""
    if naming not in NAMINGS:
        raise ValueError(f"naming must be one of {NAMINGS}, got {naming!r}")
    name = _apply(_BACKWARD, native)
    if name is None:
        raise KeyError(f"no released name for {native!r}")
    return spell(name, naming)


def is_ignored(released: str) -> bool:
    return _IGNORED.fullmatch(released) is not None


@dataclass
class Remapped:
    """Result of mapping a released state dict: native tensors and what did not map."""

    tensors: dict[str, torch.Tensor] = field(default_factory=dict)
    ignored: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)


def remap(state_dict: Mapping[str, torch.Tensor]) -> Remapped:
    """Map released keys (any spelling) to native names; transpose where the layouts differ.

    A tensor stored twice (see ``ALIASES``) must hold the same values in both copies; a
    mismatch is a ``UserError`` naming both keys as the file spells them.
    """
    spelled = {normalise_released(k): k for k in state_dict}
    if len(spelled) != len(state_dict):
        raise UserError("FLOWER checkpoint stores the same tensor under two spellings of one name")
    normalised = {k: state_dict[original] for k, original in spelled.items()}
    out = Remapped()
    for key, value in normalised.items():
        canonical = ALIASES.get(key)
        if canonical is not None and canonical in normalised:
            if not torch.equal(value, normalised[canonical]):
                raise UserError(f"FLOWER checkpoint: {spelled[canonical]} and {spelled[key]} should be the same "
                                "shared embedding but differ; the file is inconsistent")
            continue
        if is_ignored(key):
            out.ignored.append(spelled[key])
            continue
        target = native_name(key)
        if target is None:
            out.unexpected.append(spelled[key])
            continue
        out.tensors[target] = value.t().contiguous() if key in TRANSPOSED else value
    return out


def to_released(native: Mapping[str, torch.Tensor], naming: str = "module") -> dict[str, torch.Tensor]:
    """Write native tensors under released names in the given naming (the inverse of ``remap``).

    ``module`` and ``hub`` store both copies of the shared embedding, ``legacy`` only the
    encoder's.
    """
    out: dict[str, torch.Tensor] = {}
    for key, value in native.items():
        name = released_name(key)
        aliases = [alias for alias, canonical in ALIASES.items() if canonical == name]
        if aliases and naming == "legacy":
            out[spell(aliases[0], naming)] = value
            continue
        out[spell(name, naming)] = value.t().contiguous() if name in TRANSPOSED else value
        for alias in aliases:
            out[spell(alias, naming)] = value
    return out
