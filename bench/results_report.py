"""docs/results.md from `mpa eval` results folders: the tables (mean +- std over seeds), the
HDScore figure, and the commands that produced them.

    python -m bench.results_report --main out/results_safety --main out/results_unseen \
        [--ablations out/results_ablations] [--seed 0]
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import typer

REPO = Path(__file__).resolve().parents[1]
TITLES = {
    "results_safety": "Safety-critical scenes (Table 2, right)",
    "results_unseen": "Unseen town, nominal (Table 2, left)",
    "results_value_sc": "A Q model trained with 10 extra adversarial train-town scenes",
}


def _section(folder: Path, title: str, figure: str) -> list[str]:
    from mpa.evaluation.tables import markdown

    summary = json.loads((folder / "summary.json").read_text())["agents"]
    meta = json.loads((folder / "eval.json").read_text())
    agents = [a for a in meta["agents"] if a in summary]
    shutil.copy(folder / "hdscore.png", REPO / "docs" / "figures" / figure)
    episodes = sum(e["episodes"] for a in summary.values() for e in a.values())
    return [
        f"## {title}",
        "",
        f"{episodes} episodes: {len(agents)} agents x {len(meta['scenes'])} scenes x seeds {meta['seeds']}"
        f" (step limit {meta['max_steps']}). Scenes: {', '.join(meta['scenes'])}.",
        "",
        markdown(summary, agents),
        f"![HDScore]({'figures/' + figure})",
        "",
    ]


def main(
    main_results: list[Path] = typer.Option(..., "--main", help="results folder(s) of the main tables"),
    ablations: Path = typer.Option(None, help="results folder of the ablations"),
    seed: int = typer.Option(0, help="unused: the numbers come from the results folders (kept for the CLI rule)"),
    intro: Path = typer.Option(REPO / "docs" / "results_intro.md", help="hand-written text placed first"),
) -> None:
    lines = [intro.read_text().rstrip(), ""] if intro.is_file() else ["# Results", ""]
    for folder in main_results:
        title = TITLES.get(folder.name, folder.name)
        lines += _section(folder, f"{title} (3-seed mean ± std)", f"{folder.name}.png")
    if ablations is not None and (ablations / "summary.json").is_file():
        lines += _section(ablations, "Ablations of mpa:ltf (Table 3), seed 0", "results_ablations.png")
    (REPO / "docs" / "results.md").write_text("\n".join(lines))
    print("wrote docs/results.md")


if __name__ == "__main__":
    typer.run(main)
