"""docs/results.md from a `mpa benchmark` folder: the hand-written reading of the numbers
(docs/results_intro.md), then the benchmark's report with its figures copied to docs/figures.

    python -m bench.results_report --benchmark out/benchmark [--seed 0]
    python -m bench.results_report --replot   # only the main / ablation figures, from docs/results.md's tables
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import typer

REPO = Path(__file__).resolve().parents[1]


SPLIT_OF_HEADING = (("in-domain", "in_domain"), ("unseen", "unseen"), ("safety", "safety_critical"))


def tables_from_markdown(text: str, start: str, end: str) -> dict:
    """{agent: {split: {"hdscore": {"mean", "std"}}}} from the report's tables between the
    headings ``start`` and ``end`` (a ``### split`` heading, then ``| agent | ... | HDScore |``
    rows of ``mean ± std``): the published numbers, read back."""
    seg = text[text.index(start) : text.index(end)]
    out: dict = {}
    split = None
    for line in seg.splitlines():
        if line.startswith("### "):
            split = next((s for key, s in SPLIT_OF_HEADING if key in line.lower()), None)
        m = re.match(r"\| ([^|]+) \| (.+) \|$", line)
        if m and split and "±" in line:
            mean, std = (float(v) for v in m.group(2).split("|")[-1].split("±"))
            out.setdefault(m.group(1).strip(), {})[split] = {"hdscore": {"mean": mean, "std": std}}
    return out


def replot(results: Path = REPO / "docs" / "results.md") -> None:
    """docs/figures/benchmark_{main,ablations}.png again from the tables in docs/results.md
    (the benchmark folder they came from is not kept: only its small results are committed)."""
    from mpa.evaluation.figures import metric_bars

    text = results.read_text()
    figures = REPO / "docs" / "figures"
    for name, start, end in (
        ("main", "## Main tables", "## Ablations"),
        ("ablations", "## Ablations", "## Inference samples K"),
    ):
        table = tables_from_markdown(text, start, end)
        metric_bars(table, list(table), figures / f"benchmark_{name}.png")
        print(f"wrote docs/figures/benchmark_{name}.png ({len(table)} agents)")


def main(
    benchmark: Path = typer.Option(Path("out/benchmark"), help="a `mpa benchmark` folder"),
    seed: int = typer.Option(0, help="unused: the numbers come from the benchmark folder (kept for the CLI rule)"),
    intro: Path = typer.Option(REPO / "docs" / "results_intro.md", help="hand-written text placed first"),
    replot_only: bool = typer.Option(False, "--replot", help="only redraw the main / ablation figures"),
) -> None:
    if replot_only:
        replot()
        return
    report = (benchmark / "report.md").read_text()
    figures = REPO / "docs" / "figures"

    def move(m: re.Match) -> str:
        src = benchmark / m.group(2)
        name = "benchmark_" + m.group(2).replace("/", "_").replace("_hdscore", "").replace("_study", "")
        if src.is_file():
            shutil.copy(src, figures / name)
        return f"![{m.group(1)}](figures/{name})"

    report = re.sub(r"!\[([^\]]*)\]\(([^)]+\.png)\)", move, report)
    report = report.replace("# MPA benchmark report", "# Benchmark report (`mpa benchmark`)", 1)
    lines = [intro.read_text().rstrip(), "", report] if intro.is_file() else [report]
    (REPO / "docs" / "results.md").write_text("\n".join(lines))
    print("wrote docs/results.md")


if __name__ == "__main__":
    typer.run(main)
