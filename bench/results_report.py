"""docs/results.md from a `mpa benchmark` folder: the hand-written reading of the numbers
(docs/results_intro.md), then the benchmark's report with its figures copied to docs/figures.

    python -m bench.results_report --benchmark out/benchmark [--seed 0]
    python -m bench.results_report --replot   # only the main / ablation figures, from docs/results.md's tables
    python -m bench.results_report --rebuild  # every table and figure of docs/results/ from its episode CSVs
                                              # (the studies' too, from docs/results/studies/NAME.csv)

The first form also copies each part's episodes.csv to docs/results/PART.csv (and a reproduce
run's validation episodes to docs/results/validation.csv): the committed per-episode results,
from which ``--rebuild`` remakes the tables, and from which a later session's ``mpa benchmark
--committed docs/results`` goes on without running those episodes again.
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


RESULTS = REPO / "docs" / "results"


def commit_episodes(benchmark: Path, results: Path = RESULTS) -> list[Path]:
    """docs/results/PART.csv from each part's episodes.csv (and the validation's, for a
    reproduce run's benchmark folder). The rows an earlier session committed for the same run
    (same checkpoints) are kept where this folder lacks them; rows of other checkpoints go."""
    from mpa.evaluation.committed import merge_committed, read_committed

    sources = {p.parent.name: p for p in sorted(benchmark.glob("*/episodes.csv"))}
    validation = benchmark.parent / "validation" / "episodes.csv"
    if validation.is_file():
        sources["validation"] = validation
    written = []
    for part, src in sources.items():
        if merge_committed(read_committed(src), results / f"{part}.csv"):
            written.append(results / f"{part}.csv")
    return written


def rebuild(results: Path = RESULTS) -> list[Path]:
    """Every part's tables (tables.md, differences.md, summary.json, hdscore.png) again from
    docs/results/PART.csv, into docs/results/PART/; the agents in the presets' order."""
    from mpa.evaluation.committed import read_committed
    from mpa.evaluation.presets import PRESETS
    from mpa.evaluation.tables import write_tables

    written = []
    for csv_path in sorted(results.glob("*.csv")):
        rows = read_committed(csv_path)
        if not rows:
            continue
        runs: dict[str, set[str]] = {}
        for r in rows:
            runs.setdefault(r["agent"], set()).add(r["models_sha256"])
        mixed = {a: sorted(f) for a, f in runs.items() if len(f) > 1}
        if mixed:  # one table row is one agent's checkpoints
            raise SystemExit(f"{csv_path}: an agent's episodes of several runs (models_sha256 {mixed}); keep one")
        part = csv_path.stem
        present = list(dict.fromkeys(r["agent"] for r in rows))
        order = PRESETS[part]["agents"]() if part in PRESETS else []
        agents = [a for a in order if a in present] + [a for a in present if a not in order]
        write_tables(results / part, rows, agents)
        selection = results / "run" / "selection.json"
        if part == "validation" and selection.is_file():  # the choice's evidence, with intervals
            write_selection(results / part, rows, selection)
        written.append(results / part)
    written += rebuild_studies(results)
    return written


def write_selection(folder: Path, rows: list[dict], selection: Path) -> Path:
    """FOLDER/selection.md: the frozen selection's candidates with intervals over scenes
    (``mpa.evaluation.reproduce.selection_markdown``), the bases those of the committed run."""
    from mpa.evaluation.reproduce import selection_markdown
    from mpa.storage.atomic import write_text
    from mpa.storage.jsonfile import read_json

    chosen = read_json(selection, "selection", kind=dict)
    run = read_json(selection.parent / "reproduce.json", "reproduce configuration", kind=dict)
    path = folder / "selection.md"
    write_text(path, selection_markdown(rows, chosen, tuple(run["bases"])))
    return path


def rebuild_studies(results: Path = RESULTS) -> list[Path]:
    """Each finished study's tables, study.json and study.png again from its committed
    episodes (docs/results/studies/NAME.csv) and points (docs/results/run/studies/NAME/study.json),
    into docs/results/studies/NAME/."""
    from mpa.evaluation.committed import read_committed
    from mpa.evaluation.run_state import study_committed
    from mpa.evaluation.studies import finish_study
    from mpa.storage.jsonfile import read_json

    written = []
    for csv_path in sorted((results / "studies").glob("*.csv")):
        models, _ = study_committed(results, csv_path.stem)
        if not (models.parent / "study.json").is_file():
            print(f"{csv_path}: the study has not finished (no {models.parent / 'study.json'}); skipped")
            continue
        spec = read_json(models.parent / "study.json", "committed study", kind=dict)
        spec.pop("splits", None)
        finish_study(results / "studies" / csv_path.stem, spec, read_committed(csv_path))
        written.append(results / "studies" / csv_path.stem)
    return written


def main(
    benchmark: Path = typer.Option(Path("out/benchmark"), help="a `mpa benchmark` folder"),
    seed: int = typer.Option(0, help="unused: the numbers come from the benchmark folder (kept for the CLI rule)"),
    intro: Path = typer.Option(REPO / "docs" / "results_intro.md", help="hand-written text placed first"),
    replot_only: bool = typer.Option(False, "--replot", help="only redraw the main / ablation figures"),
    rebuild_only: bool = typer.Option(False, "--rebuild", help="only the tables of docs/results/ from its CSVs"),
) -> None:
    if replot_only:
        replot()
        return
    if rebuild_only:
        for folder in rebuild():
            print(f"wrote {folder.relative_to(REPO)}/")
        return
    for path in commit_episodes(benchmark):
        print(f"wrote {path.relative_to(REPO)}")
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
