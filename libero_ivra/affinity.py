"""Affinity maps: what IVRA sees and what it does (the paper's Figure 1, for any frame).

Four panels per reference point: the input frame with the point; the vision-encoder
affinity of the patch under the point (IVRA's hint); the affinity among the language
model's visual tokens at the IVRA layer without IVRA; the same with IVRA. Each map is the
cosine similarity of every patch to the reference patch, upsampled onto the image and
overlaid, on one colour scale shared by all panels.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

PANEL_TITLES = (
    "input frame",
    "vision-encoder affinity (IVRA hint)",
    "LLM visual tokens, IVRA off",
    "LLM visual tokens, IVRA on",
)


@dataclass(frozen=True)
class AffinityView:
    """Everything needed to draw one camera view's maps.

    image: the frame as the policy sees it (H x W x 3 uint8); grid: patches per side (row-major).
    encoder: ``[g*g, d]`` encoder patch features; llm_off / llm_on: ``[g*g, D]`` visual tokens at
    the IVRA layer without and with IVRA.
    """

    name: str
    image: np.ndarray
    grid: int
    encoder: np.ndarray
    llm_off: np.ndarray
    llm_on: np.ndarray


def cosine_to_reference(features: np.ndarray, index: int) -> np.ndarray:
    """Cosine similarity of every row of ``features [N, d]`` to row ``index``, in float64."""
    f = np.asarray(features, dtype=np.float64)
    unit = f / np.maximum(np.linalg.norm(f, axis=-1, keepdims=True), 1e-12)
    return unit @ unit[index]


def patch_index(point: tuple[float, float], image_size: tuple[int, int], grid: int) -> int:
    """Row-major index of the patch under pixel ``point = (x, y)`` of an image ``(width, height)``."""
    x, y = point
    w, h = image_size
    if not (0 <= x < w and 0 <= y < h):
        raise ValueError(f"point ({x}, {y}) lies outside the {w}x{h} image")
    col = min(int(x * grid / w), grid - 1)
    row = min(int(y * grid / h), grid - 1)
    return row * grid + col


def grid_points(image_size: tuple[int, int], n: int = 3) -> list[tuple[float, float]]:
    """An n x n lattice of points at the centres of equal cells (for contact sheets)."""
    w, h = image_size
    return [((c + 0.5) * w / n, (r + 0.5) * h / n) for r in range(n) for c in range(n)]


def maps_for_point(view: AffinityView, point: tuple[float, float]) -> list[np.ndarray]:
    """The three ``g x g`` cosine maps (encoder, LLM off, LLM on) for the patch under ``point``."""
    h, w = view.image.shape[:2]
    index = patch_index(point, (w, h), view.grid)
    return [cosine_to_reference(f, index).reshape(view.grid, view.grid) for f in (view.encoder, view.llm_off, view.llm_on)]


def draw_figure(views: Sequence[AffinityView], points: Sequence[tuple[float, float]], out: Path,
                title: str = "", dpi: int = 100, panel_inches: float = 3.2) -> Path:
    """One row of four panels per (view, point); one shared colour scale; saved as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [(v, p) for v in views for p in points]
    maps = [maps_for_point(v, p) for v, p in rows]
    vmin = min(float(m.min()) for ms in maps for m in ms)
    fig, axes = plt.subplots(len(rows), 4, figsize=(4 * panel_inches, len(rows) * panel_inches + 0.6), dpi=dpi,
                             squeeze=False, layout="constrained")
    mappable = None
    for r, ((view, point), row_maps) in enumerate(zip(rows, maps)):
        h, w = view.image.shape[:2]
        for c in range(4):
            ax = axes[r][c]
            ax.set_xticks([])
            ax.set_yticks([])
            if c == 0:
                ax.imshow(view.image)
            else:
                ax.imshow(view.image.mean(axis=-1), cmap="gray", vmin=0, vmax=255)
                mappable = ax.imshow(row_maps[c - 1], cmap="magma", vmin=vmin, vmax=1.0, alpha=0.7,
                                     extent=(0, w, h, 0), interpolation="bilinear")
            ax.plot([point[0]], [point[1]], marker="+", color="cyan", markersize=14, markeredgewidth=2)
            if r == 0:
                ax.set_title(PANEL_TITLES[c], fontsize=10)
            if c == 0:
                ax.set_ylabel(f"{view.name}  ({point[0]:.0f}, {point[1]:.0f})", fontsize=9)
    fig.colorbar(mappable, ax=axes, shrink=0.8, label="cosine similarity to the reference patch")
    if title:
        fig.suptitle(title, fontsize=11)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out


@contextmanager
def capture_block(layers, index: int, at_input: bool) -> Iterator[list]:
    """Record the hidden states ``[B, L, D]`` entering (``at_input``) or leaving ``layers[index]``.

    Registered after any IVRA hooks on the same layer, so with IVRA on it records the mixed
    tokens. Every call is recorded; the first one is the prefill.
    """
    layer = layers[index]
    captured: list = []
    if at_input:
        def hook(_m, args, kwargs):
            captured.append((args[0] if args else kwargs["hidden_states"]).detach().float().cpu())

        handle = layer.register_forward_pre_hook(hook, with_kwargs=True)
    else:
        def hook(_m, _args, output):
            captured.append((output[0] if isinstance(output, tuple) else output).detach().float().cpu())

        handle = layer.register_forward_hook(hook)
    try:
        yield captured
    finally:
        handle.remove()


def ivra_layer(config, n_layers: int) -> tuple[int, bool]:
    """The layer whose tokens a figure shows and whether at its input: the first IVRA layer's
    input for P0, else the last IVRA layer's output (after every mixed position)."""
    if config.position == "P0":
        return config.layers[0] % n_layers, True
    return config.layers[-1] % n_layers, False


def observation_at(policy, protocol, key, step: int) -> tuple[dict, str]:
    """The frames a policy sees at policy step ``step`` of episode ``key`` (the policy drives the
    first ``step`` steps, with whatever IVRA setting it was built with), and the instruction.

    The simulator runs in a worker process, as in a run: EGL never shares a process with the model.
    """
    from libero_ivra.run.single import SingleEpisode

    with SingleEpisode(protocol) as episode:
        started = episode.start(key)
        frames, instruction = started.frames, started.instruction
        policy.reset(0, key.seed())
        for _ in range(step):
            frames = episode.step(policy.act([0], [frames], [instruction])[0]).frames
    return frames, instruction
