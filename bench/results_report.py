"""docs/results.md from a `mpa benchmark` folder: the hand-written reading of the numbers
(docs/results_intro.md), then the benchmark's report with its figures copied to docs/figures.

    python -m bench.results_report --benchmark out/benchmark [--seed 0]
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import typer

REPO = Path(__file__).resolve().parents[1]


def main(
    benchmark: Path = typer.Option(Path("out/benchmark"), help="a `mpa benchmark` folder"),
    seed: int = typer.Option(0, help="unused: the numbers come from the benchmark folder (kept for the CLI rule)"),
    intro: Path = typer.Option(REPO / "docs" / "results_intro.md", help="hand-written text placed first"),
) -> None:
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
