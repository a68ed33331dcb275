"""Report figures (matplotlib, Agg), returned as PNG data URIs to embed in a single HTML page."""

from __future__ import annotations

import base64
import io
from dataclasses import dataclass

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402 - after choosing the backend
from matplotlib.patches import Rectangle  # noqa: E402

from libero_ivra.report.history import Series  # noqa: E402
from libero_ivra.report.published import PUBLISHED_NOTE  # noqa: E402

COLOR_A, COLOR_B = "#7f8c9a", "#d9622b"
PUBLISHED_GREY = "#9a9a9a"  # published diamonds beside runs that depart from the full protocol


@dataclass(frozen=True)
class SuccessGroup:
    """One group of bars: A and B success (fractions) with their intervals, and published percent."""

    name: str
    rate_a: float
    ci_a: tuple[float, float]
    rate_b: float
    ci_b: tuple[float, float]
    published_a: float | None = None
    published_b: float | None = None
    published_comparable: bool = True  # False: the runs depart from the full protocol (grey diamonds)


def _data_uri(fig: plt.Figure) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _whiskers(rate: float, ci: tuple[float, float]) -> tuple[list[float], list[float]]:
    # A rate of 0 or 1 sits on its interval's end, where float rounding can leave a whisker of -1e-15.
    return [max(0.0, 100 * (rate - ci[0]))], [max(0.0, 100 * (ci[1] - rate))]


def success_plot(groups: list[SuccessGroup], label_a: str, label_b: str, title: str) -> str:
    """Grouped bars of A and B success per group with Wilson 95% whiskers; published values as markers."""
    fig, ax = plt.subplots(figsize=(max(4.5, 1.5 * len(groups) + 2), 3.6))
    width = 0.36
    shown: set[str] = set()  # legend entries already drawn
    for i, g in enumerate(groups):
        lo, hi = _whiskers(g.rate_a, g.ci_a)
        ax.bar(i - width / 2, 100 * g.rate_a, width, color=COLOR_A, yerr=[lo, hi], capsize=4,
               label=label_a if i == 0 else None)
        lo, hi = _whiskers(g.rate_b, g.ci_b)
        ax.bar(i + width / 2, 100 * g.rate_b, width, color=COLOR_B, yerr=[lo, hi], capsize=4,
               label=label_b if i == 0 else None)
        for x, pub in ((i - width / 2, g.published_a), (i + width / 2, g.published_b)):
            if pub is not None:
                grey = not g.published_comparable
                note = f"{PUBLISHED_NOTE} (full protocol; not comparable here)" if grey else PUBLISHED_NOTE
                ax.plot(x, pub, marker="D", color=PUBLISHED_GREY if grey else "black", markerfacecolor="white",
                        linestyle="none", alpha=0.6 if grey else 1.0, label=None if note in shown else note)
                shown.add(note)
    ax.set_xticks(range(len(groups)), [g.name for g in groups])
    ax.set_ylim(0, 105)
    ax.set_ylabel("success (%)")
    ax.set_title(title, fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=3)
    return _data_uri(fig)


def rate_plot(items: list[tuple[str, float, tuple[float, float]]], published: float | None, comparable: bool,
              title: str) -> str:
    """Bars of one run's success (fractions) per item with Wilson 95% whiskers; the published rate (percent)
    as a dashed line, grey beside a run that departs from the full protocol."""
    fig, ax = plt.subplots(figsize=(max(4.5, 0.5 * len(items) + 2), 3.4))
    for i, (_, rate, interval) in enumerate(items):
        lo, hi = _whiskers(rate, interval)
        ax.bar(i, 100 * rate, 0.6, color=COLOR_B, yerr=[lo, hi], capsize=3)
    if published is not None:
        note = PUBLISHED_NOTE if comparable else f"{PUBLISHED_NOTE} (full protocol; not comparable here)"
        ax.axhline(published, color="black" if comparable else PUBLISHED_GREY, linestyle="--", linewidth=1,
                   alpha=1.0 if comparable else 0.6, label=note)
        ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.15))
    ax.set_xticks(range(len(items)), [name for name, _, _ in items], fontsize=8)
    ax.set_ylim(0, 105)
    ax.set_ylabel("success (%)")
    ax.set_title(title, fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    return _data_uri(fig)


def delta_plot(items: list[tuple[str, float, tuple[float, float]]], label_a: str, label_b: str) -> str:
    """Horizontal bars of ``B - A`` per task (points), in the given order, with paired 95% whiskers."""
    fig, ax = plt.subplots(figsize=(6.5, max(1.6, 0.32 * len(items) + 1.0)))
    ys = list(range(len(items)))[::-1]
    for y, (_, d, (lo, hi)) in zip(ys, items):
        ax.barh(y, 100 * d, color=COLOR_B if d > 0 else COLOR_A if d < 0 else "#bbbbbb",
                xerr=[[100 * (d - lo)], [100 * (hi - d)]], capsize=3, height=0.6)
    ax.axvline(0, color="black", linewidth=0.8)
    ax.set_yticks(ys, [name for name, _, _ in items], fontsize=8)
    ax.set_xlim(-105, 105)
    ax.set_xlabel(f"success of {label_b} minus {label_a} (points)", fontsize=9)
    ax.grid(axis="x", alpha=0.3)
    return _data_uri(fig)


def history_plot(nights: list[str], series: list[Series]) -> str:
    """Success per configuration and night with Wilson 95% whiskers; accepted baselines ringed."""
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(nights) + 3), 4))
    offset = 0.25 / max(1, len(series))
    for k, s in enumerate(series):
        xs = [p.night + (k - (len(series) - 1) / 2) * offset for p in s.points]
        ys = [100 * p.rate for p in s.points]
        err = [[100 * (p.rate - p.ci[0]) for p in s.points], [100 * (p.ci[1] - p.rate) for p in s.points]]
        line = ax.errorbar(xs, ys, yerr=err, marker="o", capsize=3, label=s.label)
        base = [(x, y) for x, y, p in zip(xs, ys, s.points) if p.baseline]
        if base:
            ax.plot(*zip(*base), marker="o", markersize=13, markerfacecolor="none", linestyle="none",
                    color=line[0].get_color())
    ax.set_xticks(range(len(nights)), nights, rotation=30, ha="right", fontsize=8)
    ax.set_xlim(-0.5, len(nights) - 0.5)
    ax.set_ylim(0, 105)
    ax.set_ylabel("success (%)")
    ax.set_title("success per configuration across nights (ringed: accepted baseline)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return _data_uri(fig)


@dataclass(frozen=True)
class HeatCell:
    """One heatmap cell: the paired delta and its interval (fractions), the raw and Holm p-values."""

    delta: float
    ci: tuple[float, float]
    p_value: float
    p_holm: float
    best: bool = False


def heatmap(rows: list[str], columns: list[str], cells: dict[tuple[str, str], HeatCell], title: str,
            row_label: str, column_label: str) -> str:
    """Paired delta per cell (points) on a diverging scale centred on 0, annotated with the interval and
    the p-values; the best cell is outlined. Cells missing from ``cells`` stay blank."""
    values = np.full((len(rows), len(columns)), np.nan)
    for (r, c), cell in cells.items():
        values[rows.index(r), columns.index(c)] = 100 * cell.delta
    finite = np.abs(values[np.isfinite(values)])
    scale = max(1.0, float(finite.max()) if finite.size else 1.0)
    fig, ax = plt.subplots(figsize=(max(4.5, 1.9 * len(columns) + 2.2), max(2.2, 0.95 * len(rows) + 1.4)))
    image = ax.imshow(values, cmap="RdBu", vmin=-scale, vmax=scale, aspect="auto")
    for (r, c), cell in cells.items():
        i, j = rows.index(r), columns.index(c)
        dark = abs(100 * cell.delta) > 0.6 * scale
        ax.text(j, i, f"{'best ' if cell.best else ''}{100 * cell.delta:+.1f}\n"
                      f"[{100 * cell.ci[0]:+.1f}, {100 * cell.ci[1]:+.1f}]\np {cell.p_value:.2g}, Holm {cell.p_holm:.2g}",
                ha="center", va="center", fontsize=7.5, color="white" if dark else "black")
        if cell.best:
            ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, edgecolor="black", linewidth=3))
    ax.set_xticks(range(len(columns)), columns, fontsize=8)
    ax.set_yticks(range(len(rows)), rows, fontsize=8)
    ax.set_xlabel(column_label, fontsize=9)
    ax.set_ylabel(row_label, fontsize=9)
    ax.set_title(title, fontsize=10)
    fig.colorbar(image, ax=ax, label="delta (points)", shrink=0.85)
    return _data_uri(fig)
