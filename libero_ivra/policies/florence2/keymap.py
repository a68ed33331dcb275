"""Florence-2's remote-code state-dict names (``vlm.*``, as FLOWER's and LeRobot X-VLA's files hold
them) and the native module names of ``encoder.Florence2Encoder`` (``vlm.*`` too).

DaViT renames follow transformers' ``convert_florence2_original_pytorch_to_hf.py``
(``convs.i.proj`` -> ``convs.i.conv``, ``conv1.fn.dw`` -> ``conv1``, ``window_attn.norm`` ->
``norm1``, ``*.fn.qkv`` -> ``*.qkv``, ``ffn.norm`` -> ``norm2``, ``ffn.fn.net.fc1`` -> ``ffn.fc1``);
``image_projection`` is a plain ``[in, out]`` matrix used as ``x @ W`` and is transposed into
the projector's Linear. A model's key map adds its own rules to these (flower/keymap.py,
xvla/keymap.py) and uses ``compile_rules`` / ``apply_rules`` both ways.
"""

from __future__ import annotations

import re

_V = "vlm.vision_tower.blocks.{s}.{b}"
_P = "vlm.multi_modal_projector"


def _davit_rules() -> list[tuple[str, str]]:
    rules = [
        ("vlm.vision_tower.convs.{i}.proj.{p}", "vlm.vision_tower.convs.{i}.conv.{p}"),
        ("vlm.vision_tower.convs.{i}.norm.{p}", "vlm.vision_tower.convs.{i}.norm.{p}"),
    ]
    for block, attn in (("spatial_block", "window_attn"), ("channel_block", "channel_attn")):
        r, n = f"{_V}.{block}", f"{_V}.{block}"
        rules += [
            (f"{r}.conv1.fn.dw.{{p}}", f"{n}.conv1.{{p}}"),
            (f"{r}.{attn}.norm.{{p}}", f"{n}.norm1.{{p}}"),
            (f"{r}.{attn}.fn.{{lin}}.{{p}}", f"{n}.{attn}.{{lin}}.{{p}}"),
            (f"{r}.conv2.fn.dw.{{p}}", f"{n}.conv2.{{p}}"),
            (f"{r}.ffn.norm.{{p}}", f"{n}.norm2.{{p}}"),
            (f"{r}.ffn.fn.net.{{fc}}.{{p}}", f"{n}.ffn.{{fc}}.{{p}}"),
        ]
    return rules


#: (remote-code template, native template); ``{x}`` matches one dotted component, ``{rest}`` the tail.
RULES: list[tuple[str, str]] = [
    *_davit_rules(),
    ("vlm.image_projection", f"{_P}.image_projection.weight"),
    ("vlm.image_proj_norm.{p}", f"{_P}.image_proj_norm.{{p}}"),
    ("vlm.image_pos_embed.{table}.weight", f"{_P}.image_position_embed.{{table}}.weight"),
    ("vlm.visual_temporal_embed.pos_idx_to_embed", f"{_P}.visual_temporal_embed.pos_idx_to_embed"),
    ("vlm.language_model.model.shared.weight", "vlm.encoder.embed_tokens.weight"),
    ("vlm.language_model.model.encoder.{rest}", "vlm.encoder.{rest}"),
]

#: Remote-code tensors that must be transposed into the native layout (and back).
TRANSPOSED = {"vlm.image_projection"}

#: Keys stored twice: the alias is dropped when its canonical key is present (the tied token embedding).
ALIASES = {"vlm.language_model.model.encoder.embed_tokens.weight": "vlm.language_model.model.shared.weight"}

#: Remote-code keys the encoder path never reads: the LM bias kept after ``lm_head`` is deleted,
#: the decoder and LM head, DaViT's classification ``norms`` / ``head``.
IGNORED = [
    r"vlm\.language_model\.final_logits_bias",
    r"vlm\.language_model\.(model\.decoder|lm_head)\..+",
    r"vlm\.vision_tower\.(norms|head)\..+",
]

Rules = list[tuple[re.Pattern[str], str]]


def _pattern(template: str) -> re.Pattern[str]:
    out, pos = [], 0
    for m in re.finditer(r"\{(\w+)\}", template):
        out.append(re.escape(template[pos : m.start()]))
        out.append(f"(?P<{m.group(1)}>.+)" if m.group(1) == "rest" else f"(?P<{m.group(1)}>[^.]+)")
        pos = m.end()
    out.append(re.escape(template[pos:]))
    return re.compile("".join(out) + r"\Z")


def compile_rules(rules: list[tuple[str, str]]) -> tuple[Rules, Rules]:
    """(forward, backward) matchers of (remote-code, native) template pairs."""
    return [(_pattern(r), n) for r, n in rules], [(_pattern(n), r) for r, n in rules]


def apply_rules(rules: Rules, key: str) -> str | None:
    """The first rule's rewrite of ``key``, or None when none applies."""
    for pattern, target in rules:
        m = pattern.match(key)
        if m:
            return target.format(**m.groupdict())
    return None
