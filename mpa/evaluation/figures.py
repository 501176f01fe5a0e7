"""Result figures: a metric per agent, one panel per split, with its 95 % interval over scenes
(the std over seeds where there is no interval).

Agents are told apart by family before name: each base policy has a hue, its MPA agent the
dark shade of that hue beside it (the comparison the tables are about); the trained baselines
are greys and the privileged oracle is hatched."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mpa.registry import BASE_POLICIES, MPA_PREFIX, ORACLE_PREFIXES

BASE_HUES = {"ltf": ("#9ecae1", "#08519c"), "vad": ("#fdae6b", "#a63603"), "ad-mlp": ("#a1d99b", "#006d2c")}
OTHER_HUES = ("#c6dbef", "#2171b5")  # a base without a hue of its own
BASELINE_GREYS = ("#bdbdbd", "#969696", "#737373", "#525252")
LEGEND_ROW = 4  # legend entries per row when the legend is one group's
PARTIAL_ALPHA = 0.35  # the bars of rows on fewer scenes than the split's fullest
SPLIT_TITLES = {
    "validation": "validation",
    "in_domain": "in-domain",
    "unseen": "unseen town",
    "safety_critical": "safety-critical",
}


def family(agent: str) -> tuple[str, str]:
    """(family, base): "base", "mpa", "oracle" or "baseline", and the base policy it builds on
    ("" for a baseline)."""
    if agent in BASE_POLICIES:
        return "base", agent
    if agent.startswith(MPA_PREFIX):
        return "mpa", agent[len(MPA_PREFIX) :].split("+")[0]
    if agent.startswith(ORACLE_PREFIXES):  # around a base policy, or around an MPA agent (its candidates)
        inner = agent.split(":", 1)[1]
        return "oracle", family(inner)[1] or inner.split("+")[0]
    return "baseline", ""


def order_agents(agents: list[str]) -> list[str]:
    """Each base next to its MPA agent(s), then the baselines, then the oracle (stable within)."""
    rank = {"base": 0, "mpa": 1, "baseline": 2, "oracle": 3}
    bases = [b for b in BASE_POLICIES] + sorted({family(a)[1] for a in agents} - set(BASE_POLICIES) - {""})

    def key(a: str) -> tuple:
        fam, base = family(a)
        group = bases.index(base) if fam in ("base", "mpa") and base in bases else len(bases) + rank[fam]
        return (group, rank[fam], agents.index(a))

    return sorted(agents, key=key)


def agent_style(agent: str, baseline_index: int = 0) -> dict:
    """matplotlib bar keywords: colour by family and base, hatching for the oracle."""
    fam, base = family(agent)
    light, dark = BASE_HUES.get(base, OTHER_HUES)
    if fam == "base":
        return {"color": light, "edgecolor": dark}
    if fam == "mpa":  # the default agent dark; a variant (``mpa:ltf+no-q``) a mid shade, edged dark
        return {"color": dark if "+" not in agent else _blend(light, dark), "edgecolor": dark}
    if fam == "oracle":
        return {"color": "white", "edgecolor": "black", "hatch": "///"}
    return {"color": BASELINE_GREYS[baseline_index % len(BASELINE_GREYS)], "edgecolor": "#252525"}


def _blend(a: str, b: str) -> str:
    """The hex colour halfway between two hex colours."""
    x, y = (np.array([int(c[i : i + 2], 16) for i in (1, 3, 5)]) for c in (a, b))
    return "#" + "".join(f"{int(v):02x}" for v in (x + y) // 2)


def _legend_entries(members: list[str], styles: dict) -> list[tuple[str, dict]]:
    """(label, style) per distinct style: agents sharing one (an MPA agent's variants) are one
    entry, so a figure of 24 ablation rows keeps a short legend (the ticks name every bar)."""
    out: dict[tuple, tuple[str, dict, int]] = {}
    for a in members:
        key = tuple(sorted(styles[a].items()))
        first, style, n = out.get(key, (a, styles[a], 0))
        out[key] = (first, style, n + 1)
    return [
        (first if n == 1 else f"{first.split('+')[0]}+... ({n} variants)", style) for first, style, n in out.values()
    ]


def _patch(style: dict) -> dict:
    """A legend patch's keywords from a bar style (``color`` is the face colour)."""
    out = {k: v for k, v in style.items() if k != "color"}
    out["facecolor"] = style["color"]
    return out


def metric_bars(summary: dict, agents: list[str], path: Path, metric: str = "hdscore", title: str = "") -> Path:
    """One panel per split, side by side: a horizontal bar per agent (the mean over scenes) with
    its 95 % interval over scenes (the std over seeds where there is none) and its value at the
    end, the agents named once on the left; a legend grouped into base policies, MPA, baselines
    and reference above the panels. Written atomically as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    from mpa.storage.atomic import atomic_path

    agents = order_agents([a for a in agents if a in summary])
    splits = sorted(
        {s for a in agents for s in summary[a]},
        key=lambda s: (list(SPLIT_TITLES).index(s) if s in SPLIT_TITLES else 9, s),
    )
    baselines = [a for a in agents if family(a)[0] == "baseline"]
    styles = {a: agent_style(a, baselines.index(a) if a in baselines else 0) for a in agents}
    groups = [
        ("base policies", [a for a in agents if family(a)[0] == "base"]),
        ("MPA", [a for a in agents if family(a)[0] == "mpa"]),
        ("baselines", baselines),
        ("reference", [a for a in agents if family(a)[0] == "oracle"]),
    ]
    columns = []  # one legend column per group: its name, then its agents
    for name, members in groups:
        if members:
            columns.append(
                [Patch(facecolor="none", edgecolor="none", label=f"{name}:")]
                + [Patch(label=label, **_patch(style)) for label, style in _legend_entries(members, styles)]
            )
    rows = max((len(c) for c in columns), default=0)
    blank = Patch(facecolor="none", edgecolor="none", label="")
    handles = [h for c in columns for h in c + [blank] * (rows - len(c))]
    ncol = max(len(columns), 1)
    if len(columns) == 1:  # one group (a validation figure): its entries in rows of at most four
        handles, ncol = columns[0], min(len(columns[0]), LEGEND_ROW)
    n = max(len(splits), 1)
    # horizontal bars, the agents' names once on the left (read across the splits' panels): a
    # column of 30 vertical bars per split was 40 inches wide with its names under each panel
    fig, axes = plt.subplots(
        1,
        n,
        # at least as wide as the legend's columns (about 2.4 inches each)
        figsize=(max(3.2 * n + 3.6, 2.4 * ncol), 0.24 * len(agents) + 1.9),
        sharey=True,
        squeeze=False,
        layout="constrained",
    )
    axes = axes[0]
    label = "HDScore" if metric == "hdscore" else metric.upper()
    y = np.arange(len(agents))
    partial_drawn = False
    for ax, split in zip(axes, splits):
        # a row on fewer scenes than the split's fullest row is not comparable with the others
        full = max((int(summary[a][split].get("scenes", 0)) for a in agents if split in summary[a]), default=0)
        for i, a in enumerate(agents):
            e = summary[a].get(split)
            if e is None:
                continue
            mean = float(e[metric]["mean"])
            low, high = e[metric].get("ci", (np.nan, np.nan))
            if not np.isfinite(low):  # no interval over scenes (one scene): the std over seeds
                low, high = mean - float(e[metric]["std"]), mean + float(e[metric]["std"])
            xerr = [[max(mean - low, 0.0)], [max(high - mean, 0.0)]]
            scenes = int(e.get("scenes", full))
            partial = scenes < full
            partial_drawn |= partial
            ax.barh(
                i,
                mean,
                0.75,
                xerr=xerr,
                capsize=2,
                error_kw={"lw": 0.8, "alpha": PARTIAL_ALPHA if partial else 1.0},
                linewidth=0.8,
                alpha=PARTIAL_ALPHA if partial else None,
                **styles[a],
            )
            value = f"{mean:.0f} ({scenes}/{full})" if partial else f"{mean:.0f}"
            ax.text(min(high, 100) + 1.5, i, value, ha="left", va="center", fontsize=7)
        ax.set_title(SPLIT_TITLES.get(split, split.replace("_", " ")), fontsize=10)
        ax.set_yticks(y, agents, fontsize=7)
        ax.set_ylim(len(agents) - 0.5, -0.5)  # the first agent on top
        ax.set_xlim(0, 112)
        ax.tick_params(axis="x", labelsize=8)
        ax.grid(axis="x", alpha=0.3)
        ax.set_axisbelow(True)
    with_ci = any(np.isfinite(summary[a][s][metric].get("ci", (np.nan,))[0]) for a in agents for s in summary[a])
    spread = "95 % CI over scenes" if with_ci else "± std over seeds"
    for ax in axes:
        ax.set_xlabel(f"{label} (x100): mean, {spread}", fontsize=8)
    fig.legend(handles=handles, loc="outside upper center", ncol=ncol, fontsize=7, frameon=False)
    if partial_drawn:
        note = "faded, (n/N): a row on n of the N scenes of the split's fullest row (not comparable with it)"
        title = f"{title}; {note}" if title else note
    if title:
        fig.supxlabel(title, fontsize=9)
    with atomic_path(Path(path)) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return Path(path)
