"""The README's results at a glance, rebuilt from the committed per-episode results: one table
of each MPA row (and the references a reader compares it with) minus its base policy, paired
over scenes, per base and split. ``python -m bench.results_report --rebuild`` writes it into
README.md between the two markers below; ``tests/test_committed.py`` checks that the README's
table is the one the committed CSV gives, so the headline cannot drift from the data.

    python -m bench.results_headline --check   # exit 1 if the README's table is stale
"""

from __future__ import annotations

from pathlib import Path

import typer

REPO = Path(__file__).resolve().parents[1]
START = "<!-- results-headline: rebuilt by `python -m bench.results_report --rebuild`; do not edit -->"
END = "<!-- results-headline end -->"
HEADLINE_BASES = ("ltf", "vad")  # the bases of issue 17's closed-loop target
TARGET_GAIN = 15.0  # the target: at least this much above the base, the interval above 0
TARGET_SPLITS = ("unseen", "safety_critical")  # where the target is set


def headline_rows(selection: dict) -> list[tuple[str, str]]:
    """(label, MPA options or agent name) of the table's columns after the base's own score;
    ``{base}`` in a name is the base policy."""
    from mpa.registry import DEFAULT_THIRD_ROW, PAPER_THIRD_ROW

    paper, chosen = selection["paper_chosen"], selection["chosen"]
    return [
        ("paper's configuration", f"mpa:{{base}}{paper}"),
        ("validated variant", f"mpa:{{base}}{chosen}"),
        ("paper's, third row (post-hoc)", f"mpa:{{base}}{paper}{PAPER_THIRD_ROW}"),
        ("validated, third row (post-hoc)", f"mpa:{{base}}{chosen}{DEFAULT_THIRD_ROW}"),
        ("bc-safe-anchored", "bc-safe-anchored"),
        ("oracle over MPA's candidates", "oracle-ahead:mpa:{base}+route=0.25"),
    ]


def headline_differences(rows: list[dict], selection: dict, weights) -> list[dict]:
    """Per base (``HEADLINE_BASES``) and split the base drove: {"base", "split", "own" (the
    base's summary entry), "rows": [(label, agent, paired difference to the base)]}; each
    difference is ``mpa.evaluation.tables.paired_difference`` over the scenes both drove."""
    from mpa.evaluation.tables import SPLIT_TITLES, paired_difference, row_name, summarize
    from mpa.method.options import paper_weights

    summary = summarize(rows)
    out = []
    for base in HEADLINE_BASES:
        for split in SPLIT_TITLES:
            own = summary.get(base, {}).get(split)
            if not own:
                continue
            found = []
            for label, pattern in headline_rows(selection):
                name = pattern.format(base=base)
                agent = row_name(paper_weights(name, weights)) if name.startswith("mpa:") else name
                found.append((label, agent, paired_difference(rows, agent, base, split)))
            out.append({"base": base, "split": split, "own": own, "rows": found})
    return out


def meets_target(agent: str, split: str, d: dict) -> bool:
    """Issue 17's closed-loop target, for an MPA row: at least +15 over its base on a split of
    the target, the interval above 0."""
    return agent.startswith("mpa:") and split in TARGET_SPLITS and d["mean"] >= TARGET_GAIN and d["low"] > 0


def _cell(agent: str, split: str, d: dict, full: int) -> str:
    if not d["scenes"]:
        return "-"
    text = f"{d['mean']:+.1f} [{d['low']:+.1f}, {d['high']:+.1f}]"
    if meets_target(agent, split, d):
        text = f"**{text}**"
    return text + (f" ({d['scenes']}/{full})" if d["scenes"] < full else "")


def headline_table(rows: list[dict], selection: dict, weights) -> str:
    """Markdown: per base and split, the base's HDScore (mean over scenes [95 % interval]) and
    each of ``headline_rows`` minus the base, paired over the scenes both drove (all training
    seeds pooled per scene); a cell on fewer scenes than the base drove says how many; an MPA
    row's cell is bold where issue 17's target is met (``meets_target``)."""
    from mpa.evaluation.tables import SPLIT_TITLES

    lines = [
        "| base | split | base HDScore | " + " | ".join(label for label, _ in headline_rows(selection)) + " |",
        "|---|---|---|" + "---|" * len(headline_rows(selection)),
    ]
    for entry in headline_differences(rows, selection, weights):
        split, own = entry["split"], entry["own"]
        m = own["hdscore"]
        cells = [f"{m['mean']:.1f} [{m['ci'][0]:.1f}, {m['ci'][1]:.1f}]"]
        cells += [_cell(agent, split, d, own["scenes"]) for _, agent, d in entry["rows"]]
        lines.append(f"| {entry['base']} | {SPLIT_TITLES[split]} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def headline_figure(rows: list[dict], selection: dict, weights, path: Path) -> Path:
    """The table as a PNG: one panel per base and split, a bar per row (its difference to the
    base with the 95 % interval), the target's +15 line on the target's splits, partial rows
    faded with their n/N, rows that meet the target outlined. Written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mpa.evaluation.tables import SPLIT_TITLES
    from mpa.storage.atomic import atomic_path

    entries = headline_differences(rows, selection, weights)
    bases = [b for b in HEADLINE_BASES if any(e["base"] == b for e in entries)]
    splits = [s for s in SPLIT_TITLES if any(e["split"] == s for e in entries)]
    labels = [label for label, _ in headline_rows(selection)]
    colours = ["#c44e52", "#4c72b0", "#dd8452", "#55a868", "#7f7f7f", "#bbbbbb"]
    fig, axes = plt.subplots(len(bases), len(splits), figsize=(4.2 * len(splits), 0.45 * len(labels) * len(bases) + 1.6),
                             sharex=True, squeeze=False)  # fmt: skip
    for entry in entries:
        ax = axes[bases.index(entry["base"])][splits.index(entry["split"])]
        full = entry["own"]["scenes"]
        for i, (label, agent, d) in enumerate(entry["rows"]):
            if not d["scenes"]:
                continue
            partial = d["scenes"] < full
            ax.barh(i, d["mean"], color=colours[i % len(colours)], alpha=0.35 if partial else 1.0,
                    edgecolor="black" if meets_target(agent, entry["split"], d) else "none", linewidth=1.5)  # fmt: skip
            if d["low"] == d["low"]:
                ax.errorbar(d["mean"], i, xerr=[[d["mean"] - d["low"]], [d["high"] - d["mean"]]], color="black",
                            capsize=3, linewidth=1)  # fmt: skip
            ax.text(max(d["high"], d["mean"]) + 1.5, i, f"{d['mean']:+.1f}" + (f" ({d['scenes']}/{full})" if partial else ""),
                    va="center", fontsize=8)  # fmt: skip
        ax.axvline(0, color="black", linewidth=0.8)
        if entry["split"] in TARGET_SPLITS:
            ax.axvline(TARGET_GAIN, color="black", linestyle="--", linewidth=0.8)
        ax.set_yticks(range(len(labels)), labels if splits.index(entry["split"]) == 0 else [""] * len(labels))
        ax.invert_yaxis()
        ax.set_title(f"{entry['base']}: {SPLIT_TITLES[entry['split']].split(' (')[0]} (base {entry['own']['hdscore']['mean']:.1f})",
                     fontsize=10)  # fmt: skip
        ax.grid(axis="x", alpha=0.3)
    fig.supxlabel("HDScore minus the base policy's, paired over scenes, with the 95 % interval", fontsize=10)
    fig.suptitle("Each row minus its base policy; dashed: issue 17's +15 target; outlined: target met; faded: partial",
                 fontsize=10)  # fmt: skip
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return path


def committed_inputs(results: Path = REPO / "docs" / "results") -> tuple[list[dict], dict, list]:
    """(the rows of ``results/main.csv``, the run's frozen selection, its principle weights)."""
    from mpa.evaluation.committed import read_committed
    from mpa.storage.jsonfile import read_json

    run = results / "run"
    cfg = read_json(run / "reproduce.json", "reproduce configuration", kind=dict)
    selection = read_json(run / "selection.json", "selection", kind=dict)
    return read_committed(results / "main.csv"), selection, cfg["weights"]


def committed_headline(results: Path = REPO / "docs" / "results") -> str:
    """The table from ``results/main.csv`` and the run's frozen selection and weights."""
    return headline_table(*committed_inputs(results))


def _block_span(text: str, where: str) -> tuple[int, int]:
    """Where the table between the markers starts and ends in ``text``; a ValueError naming
    ``where`` when the markers are missing or out of order."""
    start, end = text.find(START), text.find(END)
    if start < 0 or end < start:
        raise ValueError(f"{where}: the results-headline markers are missing or out of order")
    return start + len(START), end


def replace_block(text: str, table: str, where: str = "README.md") -> str:
    """``text`` with the part between the markers replaced by ``table``."""
    start, end = _block_span(text, where)
    return text[:start] + "\n\n" + table + "\n" + text[end:]


def current_block(text: str, where: str = "README.md") -> str:
    """The table between the markers of ``text`` (as ``replace_block`` writes it)."""
    start, end = _block_span(text, where)
    return text[start:end].strip() + "\n"


def write_readme(
    readme: Path = REPO / "README.md",
    results: Path = REPO / "docs" / "results",
    figure: Path = REPO / "docs" / "figures" / "results_headline.png",
) -> Path:
    """README.md's table and its figure (``figure``) from the committed results, read once."""
    from mpa.storage.atomic import write_text

    rows, selection, weights = committed_inputs(results)
    write_text(readme, replace_block(readme.read_text(), headline_table(rows, selection, weights), readme.name))
    headline_figure(rows, selection, weights, figure)
    return readme


def main(
    check: bool = typer.Option(False, help="exit 1 if README.md's table is not the committed results' one"),
    seed: int = typer.Option(0, help="unused: the numbers come from the committed CSV (kept for the CLI rule)"),
) -> None:
    readme = REPO / "README.md"
    if check:
        stale = current_block(readme.read_text()) != committed_headline()
        print("README.md's results table is " + ("stale" if stale else "current"))
        raise typer.Exit(1 if stale else 0)
    print(f"wrote {write_readme(readme).relative_to(REPO)}")


if __name__ == "__main__":
    typer.run(main)
