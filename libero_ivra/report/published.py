"""Published LIBERO success rates (percent) for reference columns: published, not measured here.

They are full-protocol numbers (all tasks, 50 trials per task, standard step limits) from the
OpenVLA, FLOWER and OpenVLA-OFT papers and the IVRA paper; a run on fewer tasks, trials or steps
is not comparable to them. OpenVLA-OFT: the per-suite checkpoints, paper Table I (arXiv
2502.19645; average 97.1, moojink/openvla-oft LIBERO.md); the combined checkpoint's per-suite
numbers were not read (its published average is 96.8), so ``oft_combined`` shows none. No IVRA
result on OpenVLA-OFT is published. SmolVLA: the SmolVLA paper's 0.45 B LIBERO numbers as quoted
in huggingface/lerobot#3287 (average 87.3); users reproduce them lower (63/93/81/56 on lerobot 0.5.1,
lerobot#3264); no IVRA result on SmolVLA is published. π0.5: LeRobot's docs for
lerobot/pi05_libero_finetuned at n_action_steps 10 (libero.mdx:160-172; average 97.5); openpi's own
pi05_libero reports 98.8/98.2/98.0/92.4; no IVRA result on π0.5 is published. X-VLA: the X-VLA
paper's X-VLA-0.9B figures (arXiv 2510.10274; average 98.1), paper figures of the authors' release;
allenai's vla-eval reproduced 97.8/98.6/98.0/95.2 (``REPRODUCED``); LeRobot's docs report 93 % for
lerobot/xvla-libero without a per-suite split; no IVRA result on X-VLA is published.
"""

from __future__ import annotations

PUBLISHED_NOTE = "published, not measured here"

_SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")

_TABLE: dict[tuple[str, bool], tuple[float, ...]] = {
    ("openvla", False): (84.7, 88.4, 79.2, 53.7),
    ("openvla", True): (85.5, 89.6, 81.2, 54.2),
    ("flower", False): (97.2, 99.3, 96.9, 94.5, 93.4),
    ("flower", True): (97.3, 99.9, 97.6, 94.9, 96.0),
    ("oft", False): (97.6, 98.4, 97.9, 94.5),
    ("oft_combined", False): (),
    ("smolvla", False): (90.0, 96.0, 92.0, 71.0),
    ("pi05", False): (97.0, 99.0, 98.0, 96.0),
    ("xvla", False): (98.2, 98.6, 97.8, 97.6),  # paper figures (X-VLA-0.9B)
}
#: Third-party reproductions beside the published figures, with who measured them.
REPRODUCED: dict[str, tuple[str, tuple[float, ...]]] = {
    "xvla": ("allenai vla-eval", (97.8, 98.6, 98.0, 95.2)),
}


def published_rate(model: str, model_kind: str, ivra: bool, benchmark: str) -> float | None:
    """The published success rate in percent, or None when there is none for this combination.

    A preset listed by name (another checkpoint of the same kind) takes precedence over its kind."""
    values = _TABLE[(model, ivra)] if (model, ivra) in _TABLE else _TABLE.get((model_kind, ivra))
    if values is None or benchmark not in _SUITES:
        return None
    index = _SUITES.index(benchmark)
    return values[index] if index < len(values) else None
