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


def _cell(rows: list[dict], agent: str, base: str, split: str, full: int) -> str:
    from mpa.evaluation.tables import paired_difference

    d = paired_difference(rows, agent, base, split)
    if not d["scenes"]:
        return "-"
    text = f"{d['mean']:+.1f} [{d['low']:+.1f}, {d['high']:+.1f}]"
    if agent.startswith("mpa:") and split in TARGET_SPLITS and d["mean"] >= TARGET_GAIN and d["low"] > 0:
        text = f"**{text}**"
    return text + (f" ({d['scenes']}/{full})" if d["scenes"] < full else "")


def headline_table(rows: list[dict], selection: dict, weights) -> str:
    """Markdown: per base (``HEADLINE_BASES``) and split, the base's HDScore (mean over scenes
    [95 % interval]) and each of ``headline_rows`` minus the base, paired over the scenes both
    drove (all training seeds pooled per scene); a cell on fewer scenes than the base drove
    says how many; an MPA row's cell is bold where issue 17's target is met (at least +15, the
    interval above 0, on unseen or safety-critical scenes)."""
    from mpa.evaluation.tables import SPLIT_TITLES, row_name, summarize
    from mpa.method.options import paper_weights

    summary = summarize(rows)
    columns = headline_rows(selection)
    lines = [
        "| base | split | base HDScore | " + " | ".join(label for label, _ in columns) + " |",
        "|---|---|---|" + "---|" * len(columns),
    ]
    for base in HEADLINE_BASES:
        for split, title in SPLIT_TITLES.items():
            own = summary.get(base, {}).get(split)
            if not own:
                continue
            m = own["hdscore"]
            cells = [f"{m['mean']:.1f} [{m['ci'][0]:.1f}, {m['ci'][1]:.1f}]"]
            for _, pattern in columns:
                name = pattern.format(base=base)
                agent = row_name(paper_weights(name, weights)) if name.startswith("mpa:") else name
                cells.append(_cell(rows, agent, base, split, own["scenes"]))
            lines.append(f"| {base} | {title} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def committed_headline(results: Path = REPO / "docs" / "results") -> str:
    """The table from ``results/main.csv`` and the run's frozen selection and weights."""
    from mpa.evaluation.committed import read_committed
    from mpa.storage.jsonfile import read_json

    run = results / "run"
    cfg = read_json(run / "reproduce.json", "reproduce configuration", kind=dict)
    selection = read_json(run / "selection.json", "selection", kind=dict)
    return headline_table(read_committed(results / "main.csv"), selection, cfg["weights"])


def replace_block(text: str, table: str, where: str = "README.md") -> str:
    """``text`` with the part between the markers replaced by ``table``; a ValueError naming
    ``where`` when the markers are missing or out of order."""
    start, end = text.find(START), text.find(END)
    if start < 0 or end < start:
        raise ValueError(f"{where}: the results-headline markers are missing or out of order")
    return text[: start + len(START)] + "\n\n" + table + "\n" + text[end:]


def current_block(text: str, where: str = "README.md") -> str:
    """The table between the markers of ``text`` (as ``replace_block`` writes it)."""
    start, end = text.find(START), text.find(END)
    if start < 0 or end < start:
        raise ValueError(f"{where}: the results-headline markers are missing or out of order")
    return text[start + len(START) : end].strip() + "\n"


def write_readme(readme: Path = REPO / "README.md", results: Path = REPO / "docs" / "results") -> Path:
    from mpa.storage.atomic import write_text

    write_text(readme, replace_block(readme.read_text(), committed_headline(results), readme.name))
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
