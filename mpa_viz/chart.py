"""The principle breakdown as an image: stacked weighted terms w_i * Q_i per candidate, each
total marked. Drawn server-side with matplotlib (Agg) because a plotly figure re-laid-out by the
browser at every step cost about 0.6 s in software WebGL (bench_viz), more than the rest of a
step together; an image costs the browser a decode."""

from __future__ import annotations

import textwrap
from dataclasses import dataclass

import numpy as np

from mpa.sim.rewards import PRINCIPLE_NAMES

# what one unit of each principle's Q is: the discounted sum over the look-ahead of its reward
PRINCIPLE_UNITS = {"route": "m progress", "dist": "m off route", "collision": "colliding steps", "speed": "m/s over"}
PRINCIPLE_COLORS = {"route": "#4c78a8", "dist": "#72b7b2", "collision": "#e45756", "speed": "#b279a2"}
SIZE = (440, 300)  # [px] width, height (shown about this size in the wide panel)


@dataclass(frozen=True)
class Bar:
    """One candidate's column: label, raw Q (4,) and weighted terms w * Q (4,) in
    PRINCIPLE_NAMES order, and its total (the sum of the terms)."""

    label: str
    q: np.ndarray
    terms: np.ndarray
    total: float
    comfortable: bool | None = None  # HUGSIM's comfort checks of the plan (None: unknown)


def breakdown_figure(bars: list[Bar], size: tuple[int, int] = SIZE):
    """The matplotlib Figure of :func:`breakdown_image` (no pyplot: no shared state). Its layout
    is constrained: the legend sits below the candidates' labels however many lines they wrap to."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(size[0] / 100, size[1] / 100), dpi=100, layout="constrained")
    ax = fig.add_subplot()
    x = np.arange(len(bars))
    up, down = np.zeros(len(bars)), np.zeros(len(bars))
    for i, name in enumerate(PRINCIPLE_NAMES):
        v = np.array([b.terms[i] for b in bars], float)
        bottom = np.where(v >= 0, up, down)
        ax.bar(x, v, 0.6, bottom=bottom, color=PRINCIPLE_COLORS[name], label=f"{name} [{PRINCIPLE_UNITS[name]}]")
        up, down = up + np.maximum(v, 0), down + np.minimum(v, 0)
    bad = np.array([b.comfortable is False for b in bars], bool)
    totals = np.array([b.total for b in bars], float)
    ax.scatter(x[~bad], totals[~bad], marker="D", s=36, color="black", zorder=3, label="total")
    if bad.any():
        ax.scatter(
            x[bad],
            totals[bad],
            marker="D",
            s=36,
            facecolor="white",
            edgecolor="black",
            zorder=3,
            label="total, uncomfortable plan",
        )
    ax.axhline(0.0, color="0.3", lw=0.8)
    # long labels ("executed = base plan #0", "best #12 (oracle Q)") wrap rather than overlap
    ax.set_xticks(x, [textwrap.fill(b.label, 14, break_long_words=False) for b in bars], fontsize=9)
    ax.set_ylabel("weighted score w * Q", fontsize=9)
    ax.tick_params(axis="y", labelsize=9)
    fig.legend(fontsize=8, ncol=2, loc="outside lower center", frameon=False)
    return fig


def breakdown_image(bars: list[Bar], size: tuple[int, int] = SIZE) -> np.ndarray:
    """(H, W, 3) uint8: the bars' terms stacked (positive up, negative down from 0), a black
    diamond at each total (hollow where the plan fails HUGSIM's comfort checks), the weighted
    score on the y axis and a legend with units."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(breakdown_figure(bars, size))
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def breakdown_table(bars: list[Bar]) -> str:
    """The numbers behind the image, as markdown: a row per principle (with the unit of its Q)
    and a column per candidate, each cell Q and w * Q; the last row the totals."""
    head = "| principle [unit of Q] | " + " | ".join(b.label for b in bars) + " |"
    rule = "|---" * (len(bars) + 1) + "|"
    rows = [
        f"| {n} [{PRINCIPLE_UNITS[n]}] | " + " | ".join(f"{b.q[i]:.2f} / {b.terms[i]:.2f}" for b in bars) + " |"
        for i, n in enumerate(PRINCIPLE_NAMES)
    ]
    total = "| total w * Q | " + " | ".join(f"**{b.total:.2f}**" for b in bars) + " |"
    lines = ["Cells: Q / w * Q.", "", head, rule, *rows, total]
    if any(b.comfortable is not None for b in bars):
        comfort = {True: "pass", False: "fail", None: "-"}
        lines.append("| HUGSIM comfort of the plan | " + " | ".join(comfort[b.comfortable] for b in bars) + " |")
    return "\n".join(lines)
