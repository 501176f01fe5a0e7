"""docs/results.md from a `mpa benchmark` folder: the hand-written reading of the numbers
(docs/results_intro.md), then the benchmark's report with its figures copied to docs/figures.

    python -m bench.results_report --benchmark out/benchmark [--seed 0]
    python -m bench.results_report --replot   # only the main / ablation figures, from docs/results.md's tables
    python -m bench.results_report --rebuild  # every table and figure of docs/results/ from its episode CSVs
                                              # (the studies' too, from docs/results/studies/NAME.csv),
                                              # and README.md's results table (bench.results_headline)

The first form also copies each part's episodes.csv to docs/results/PART.csv (and a reproduce
run's validation episodes to docs/results/validation.csv): the committed per-episode results,
from which ``--rebuild`` remakes the tables, and from which a later session's ``mpa benchmark
--committed docs/results`` goes on without running those episodes again.
"""

from __future__ import annotations

import re
import shutil
from functools import partial
from pathlib import Path

import numpy as np
import typer

from bench.results_headline import TARGET_GAIN, write_readme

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


def replot(results: Path = REPO / "docs" / "results_old_protocol.md") -> None:
    """docs/figures/benchmark_{main,ablations}.png again from the tables of the old protocol's run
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


def study_sections(results: Path, page_folder: Path) -> list[str]:
    """The results page's part for each study rebuilt under RESULTS/studies/NAME (``rebuild_studies``)."""
    import os

    from mpa.evaluation.studies import STUDIES, markdown
    from mpa.storage.jsonfile import read_json

    parts = []
    for name in STUDIES:
        folder = results / "studies" / name
        if not (folder / "study.json").is_file():
            continue
        result = read_json(folder / "study.json", "study", kind=dict)
        figure = Path(os.path.relpath(folder / "study.png", page_folder)).as_posix()
        parts += [
            f"## {result['title']}",
            "",
            f"From `docs/results/studies/{name}.csv`: `mpa:{result['base']}{result['variant']}` with each point's "
            "option, every point once per training seed (pooled); intervals over scenes, and each point "
            "minus the first paired over scenes.",
            "",
            markdown(result).rstrip(),
            "",
            f"![{result['title']}]({figure})",
            "",
        ]
    return parts


# The paper's numbers this comparison can quote (HDScore of VAD and of MPA on VAD, Table 2):
# {split: (base, MPA)}. Its other cells are not available offline, so they are left out, not guessed.
PAPER_VAD = {"unseen": (29.3, 61.2), "safety_critical": (16.0, 74.7)}


def score_cell(summary: dict, agent: str, split: str) -> str:
    """A table cell: the agent's HDScore on the split, its interval and its number of scenes ("-": none)."""
    e = summary.get(agent, {}).get(split)
    if not e:
        return "-"
    m = e["hdscore"]
    ci = f" [{m['ci'][0]:.1f}, {m['ci'][1]:.1f}]" if m["ci"][0] == m["ci"][0] else ""
    return f"{m['mean']:.1f}{ci} ({e['scenes']} scenes)"


def difference_cell(rows: list[dict], agent: str, reference: str, split: str) -> str:
    """A table cell: ``agent`` minus ``reference`` paired over the scenes both drove, with its interval."""
    from mpa.evaluation.tables import paired_difference

    d = paired_difference(rows, agent, reference, split)
    if not d["scenes"]:
        return "-"
    ci = f" [{d['low']:+.1f}, {d['high']:+.1f}]" if d["low"] == d["low"] else ""
    return f"{d['mean']:+.1f}{ci}"


def paper_comparison(rows: list[dict], selection: dict, bases: tuple[str, ...], weights) -> str:
    """Markdown: per split and base, the base's HDScore, MPA's in the validated variant and in the
    paper's configuration (the selection's names), each beside its second row (the registry's
    ``DEFAULT_SECOND_ROW``, ``PAPER_SECOND_ROW``), each MPA row's paired difference to the base
    over the scenes both drove, each second row's paired difference to its first, and the
    paper's VAD cells beside ours."""
    from mpa.evaluation.tables import SPLIT_TITLES, row_name, summarize
    from mpa.method.options import paper_weights

    summary = summarize(rows)
    from mpa.registry import DEFAULT_SECOND_ROW, PAPER_SECOND_ROW

    lines = [
        "| split | base policy | its HDScore | validated variant | minus base "
        "| validated, augmentations where unsafe | minus base | minus validated | paper's configuration | minus base "
        "| paper's, comfortable candidates only | minus base | minus paper's | the paper: VAD -> MPA on VAD |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    cell, diff = partial(score_cell, summary), partial(difference_cell, rows)

    for split in SPLIT_TITLES:
        if not any(r["split"] == split for r in rows):
            continue
        for b in bases:
            chosen = row_name(paper_weights(f"mpa:{b}{selection['chosen']}", weights))
            paper = row_name(paper_weights(f"mpa:{b}{selection['paper_chosen']}", weights))
            theirs = PAPER_VAD.get(split) if b == "vad" else None
            quoted = f"{theirs[0]} -> {theirs[1]} ({theirs[1] - theirs[0]:+.1f})" if theirs else ""
            second, comfort = chosen + DEFAULT_SECOND_ROW, paper + PAPER_SECOND_ROW
            lines.append(
                f"| {SPLIT_TITLES[split]} | {b} | {cell(b, split)} | {cell(chosen, split)} | {diff(chosen, b, split)} "
                f"| {cell(second, split)} | {diff(second, b, split)} | {diff(second, chosen, split)} "
                f"| {cell(paper, split)} | {diff(paper, b, split)} "
                f"| {cell(comfort, split)} | {diff(comfort, b, split)} | {diff(comfort, paper, split)} | {quoted} |"
            )
    return "\n".join(lines) + "\n"


def third_row_comparison(rows: list[dict], selection: dict, bases: tuple[str, ...], weights) -> str:
    """Markdown: per split, variant and base, the variant's row and its third row (the
    registry's ``DEFAULT_THIRD_ROW`` for the validated variant, ``PAPER_THIRD_ROW`` for the
    paper's configuration: a second family of Q models), each one's HDScore, the third row minus
    the base and minus its variant, paired over the scenes both drove, and the collision counts;
    "" before any third-row episode."""
    from mpa.evaluation.tables import SPLIT_TITLES, row_name, summarize
    from mpa.method.options import paper_weights
    from mpa.registry import DEFAULT_THIRD_ROW, PAPER_THIRD_ROW

    summary = summarize(rows)
    lines = [
        "| split | variant | base policy | its HDScore | the variant | with the second Q family | minus base "
        "| minus the variant | collisions (episodes on the scenes both drove): the variant -> with it |",
        "|---|---|---|---|---|---|---|---|---|",
    ]

    cell, diff = partial(score_cell, summary), partial(difference_cell, rows)

    def scenes_of(agent: str, split: str) -> set:
        return {r["scene"] for r in rows if row_name(r["agent"]) == agent and r["split"] == split}

    def collisions(agent: str, split: str, scenes: set) -> str:  # on the scenes both rows drove
        ends = [
            r["termination"]
            for r in rows
            if row_name(r["agent"]) == agent and r["split"] == split and r["scene"] in scenes
        ]
        return f"{sum(t.startswith('collision') for t in ends)} / {len(ends)}"

    variants = (("validated", "chosen", DEFAULT_THIRD_ROW), ("paper's", "paper_chosen", PAPER_THIRD_ROW))
    found = False
    for split in SPLIT_TITLES:
        for label, field, extra in variants:
            for b in bases:
                first = row_name(paper_weights(f"mpa:{b}{selection[field]}", weights))
                third = first + extra
                if third not in summary or split not in summary[third]:
                    continue
                found = True
                both = scenes_of(first, split) & scenes_of(third, split)
                lines.append(
                    f"| {SPLIT_TITLES[split]} | {label} | {b} | {cell(b, split)} | {cell(first, split)} "
                    f"| {cell(third, split)} | {diff(third, b, split)} | {diff(third, first, split)} "
                    f"| {collisions(first, split, both)} -> {collisions(third, split, both)} |"
                )
    return "\n".join(lines) + "\n" if found else ""


def ensemble_comparison(rows: list[dict], selection: dict, bases: tuple[str, ...], weights) -> str:
    """Markdown: per split and base, the paper's configuration with its own training seed's Q
    model and with the ensemble of the three (``PAPER_ENSEMBLE_ROW``): each training seed's
    HDScore (mean over the scenes it drove), their spread (largest minus smallest), the pooled
    row, and the ensemble minus the single Q model and minus the base, paired over scenes."""
    from mpa.evaluation.tables import SPLIT_TITLES, paired_difference, row_name, scene_means, training_seed
    from mpa.method.options import paper_weights
    from mpa.registry import PAPER_ENSEMBLE_ROW

    def per_seed(agent: str, split: str) -> tuple[str, str]:
        mine = [r for r in rows if row_name(r["agent"]) == agent and r["split"] == split]
        seeds = sorted({training_seed(r["agent"])[1] for r in mine})
        means = [
            np.mean(list(scene_means([r for r in mine if training_seed(r["agent"])[1] == t], "hdscore").values()))
            for t in seeds
        ]
        if not means:
            return "-", "-"
        return " / ".join(f"{m:.1f}" for m in means), f"{max(means) - min(means):.1f}"

    def interval(d: dict) -> str:
        return f"{d['mean']:+.1f} [{d['low']:+.1f}, {d['high']:+.1f}]" if d["scenes"] > 1 else "-"

    def pooled(agent: str, split: str) -> str:
        means = scene_means([r for r in rows if row_name(r["agent"]) == agent and r["split"] == split], "hdscore")
        return f"{np.mean(list(means.values())):.1f} ({len(means)} scenes)" if means else "-"

    lines = [
        "| split | base | one Q: per training seed | spread | pooled | ensemble: per training seed | spread "
        "| pooled | ensemble minus one Q (paired) | ensemble minus base (paired) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for split in SPLIT_TITLES:
        if not any(r["split"] == split for r in rows):
            continue
        for b in bases:
            single = row_name(paper_weights(f"mpa:{b}{selection['paper_chosen']}", weights))
            ensemble = single + PAPER_ENSEMBLE_ROW
            diff, to_base = (paired_difference(rows, ensemble, other, split) for other in (single, b))
            (s1, w1), (s2, w2) = per_seed(single, split), per_seed(ensemble, split)
            lines.append(
                f"| {SPLIT_TITLES[split]} | {b} | {s1} | {w1} | {pooled(single, split)} | {s2} | {w2} "
                f"| {pooled(ensemble, split)} | {interval(diff)} | {interval(to_base)} |"
            )
    return "\n".join(lines) + "\n"


# What each ablation removes, in the words of the paper's Table 3.
ABLATION_TITLES = {
    "+no-adapter": "no adapter (Q ranks augmentations of the base plan)",
    "+no-q": "no Q (the adapter sample nearest the samples' mean)",
    "+no-route": "no route principle",
    "+no-dist": "no lane-distance principle",
    "+no-collision": "no collision principle",
    "+no-speed": "no speed principle",
}


def ablation_comparison(rows: list[dict], selection: dict, bases: tuple[str, ...], weights) -> str:
    """Markdown, one table per split in the paper's Table 3 form: each ablation of the paper's
    configuration (``ABLATION_TITLES``) minus the full configuration, per base, paired over the
    scenes both drove, with its 95 % interval; a first line gives the full configuration's score."""
    from mpa.evaluation.tables import SPLIT_TITLES, paired_difference, row_name, summarize
    from mpa.method.options import paper_weights

    summary = summarize(rows)
    full = {b: row_name(paper_weights(f"mpa:{b}{selection['paper_chosen']}", weights)) for b in bases}
    lines = []
    for split in SPLIT_TITLES:
        if not any(r["split"] == split for r in rows):
            continue
        lines += [f"### {SPLIT_TITLES[split]}: HDScore of each ablation minus the full configuration", ""]
        lines += ["| row | " + " | ".join(bases) + " |", "|---|" + "---|" * len(bases)]
        cells = []
        for b in bases:
            e = summary.get(full[b], {}).get(split)
            m = e["hdscore"] if e else None
            cells.append(f"{m['mean']:.1f} [{m['ci'][0]:.1f}, {m['ci'][1]:.1f}]" if m else "-")
        lines.append("| full configuration (HDScore) | " + " | ".join(cells) + " |")
        for option, title in ABLATION_TITLES.items():
            cells = []
            for b in bases:
                d = paired_difference(rows, full[b] + option, full[b], split)
                ci = f" [{d['low']:+.1f}, {d['high']:+.1f}]" if d["scenes"] and d["low"] == d["low"] else ""
                cells.append(f"{d['mean']:+.1f}{ci}" if d["scenes"] else "-")
            lines.append(f"| {title} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def ablation_by_training_seed(rows: list[dict], selection: dict, bases: tuple[str, ...], weights) -> str:
    """Markdown, one table per split: each ablation minus the full configuration, as in
    :func:`ablation_comparison`, for each training seed alone (cells "seed 0 / seed 1 / ...",
    each paired over the scenes both rows of that seed drove; '-' where a seed has none, and
    "(N)" after a seed's cell on fewer scenes than another's). A Table 3 cell whose sign
    follows one seed's models shows here."""
    from mpa.evaluation.tables import SPLIT_TITLES, paired_difference, row_name, training_seed
    from mpa.method.options import paper_weights

    full = {b: row_name(paper_weights(f"mpa:{b}{selection['paper_chosen']}", weights)) for b in bases}
    seeds = sorted({training_seed(r["agent"])[1] for r in rows if row_name(r["agent"]) in full.values()})
    by_seed = {n: [r for r in rows if training_seed(r["agent"])[1] == n] for n in seeds}
    lines = []
    for split in SPLIT_TITLES:
        if not any(r["split"] == split for r in rows):
            continue
        title = " / ".join(map(str, seeds))
        lines += [f"### {SPLIT_TITLES[split]}: each ablation minus the full configuration, training seed {title}", ""]
        lines += ["| row | " + " | ".join(bases) + " |", "|---|" + "---|" * len(bases)]
        for option, name in ABLATION_TITLES.items():
            cells = []
            for b in bases:
                diffs = [paired_difference(by_seed[n], full[b] + option, full[b], split) for n in seeds]
                most = max(d["scenes"] for d in diffs)  # a seed on fewer scenes says on how many

                def cell(d, most=most):
                    return (
                        "-"
                        if not d["scenes"]
                        else f"{d['mean']:+.1f}" + (f" ({d['scenes']})" if d["scenes"] < most else "")
                    )

                cells.append(" / ".join(cell(d) for d in diffs))
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def results_page(
    results: Path = RESULTS, intro: Path = REPO / "docs" / "results_intro.md", page: Path = REPO / "docs" / "results.md"
) -> Path:
    """docs/results.md (``page``) from the committed results alone: the hand-written intro, the
    comparison with the paper, the main and ablation tables and their paired differences as
    rebuilt (``rebuild``), each table saying on how many scenes its rows stand, then every
    finished study's table and figure."""
    from bench.benchmark_progress import markdown as progress_markdown
    from bench.benchmark_progress import progress
    from mpa.evaluation.committed import read_committed
    from mpa.storage.atomic import write_text
    from mpa.storage.jsonfile import read_json

    parts = [intro.read_text().rstrip(), ""]
    run = results / "run"
    if (run / "selection.json").is_file():
        parts += ["## How far the benchmark has run", "", progress_markdown(progress(results)).rstrip(), ""]
    main_csv = results / "main.csv"
    if main_csv.is_file() and (run / "selection.json").is_file():
        cfg = read_json(run / "reproduce.json", "reproduce configuration", kind=dict)
        selection = read_json(run / "selection.json", "selection", kind=dict)
        parts += [
            "## Side by side with the paper (HDScore, mean over scenes [95 % bootstrap interval])",
            "",
            "Differences are paired over the scenes both agents drove, with their 95 % bootstrap "
            f"interval. Issue 17's target: the paper's configuration beats ltf and vad by at least {TARGET_GAIN:.0f} "
            "on unseen nominal and safety-critical, the interval above 0. Rebuilt from "
            "`docs/results/main.csv` by `python -m bench.results_report --rebuild`.",
            "",
            paper_comparison(read_committed(main_csv), selection, tuple(cfg["bases"]), cfg["weights"]),
            "### The paper's configuration with one Q model and with the ensemble of three",
            "",
            "Each MPA row runs once per training seed (its own adapter and Q model); the ensemble row ranks "
            "with the three training seeds' Q models together (mean minus one std of the weighted totals). "
            "HDScore per training seed is the mean over the scenes that seed drove.",
            "",
            ensemble_comparison(read_committed(main_csv), selection, tuple(cfg["bases"]), cfg["weights"]),
        ]
        third = third_row_comparison(read_committed(main_csv), selection, tuple(cfg["bases"]), cfg["weights"])
        if third:
            parts += [
                "### Both variants with a second family of Q models",
                "",
                "`+value2=value-bev-final`: the perception's three Q models read beside the variant's three as one "
                "pessimistic ensemble; the paper's configuration also ranks only comfortable candidates "
                "(`+comfort+ensemble=3+pessimism=1+value2=value-bev-final`). A fourth round of validation chose "
                "both (the introduction says why). Differences paired over the scenes both drove.",
                "",
                third,
            ]
    for part, title in (("main", "Main tables (Tables 1 and 2)"), ("ablations", "Ablations (Table 3)")):
        folder = results / part
        if (folder / "tables.md").is_file():
            parts += [f"## {title}", "", f"From `docs/results/{part}.csv`.", ""]
            if (folder / "hdscore.png").is_file():
                parts += [f"![HDScore per agent and split, 95 % intervals](results/{part}/hdscore.png)", ""]
            parts += [(folder / "tables.md").read_text().rstrip(), ""]
            if part == "ablations" and (run / "selection.json").is_file():
                cfg = read_json(run / "reproduce.json", "reproduce configuration", kind=dict)
                selection = read_json(run / "selection.json", "selection", kind=dict)
                rows = read_committed(results / "ablations.csv")
                parts += [ablation_comparison(rows, selection, tuple(cfg["bases"]), cfg["weights"]).rstrip(), ""]
                parts += [ablation_by_training_seed(rows, selection, tuple(cfg["bases"]), cfg["weights"]).rstrip(), ""]
            if (folder / "differences.md").is_file():
                parts += [(folder / "differences.md").read_text().rstrip(), ""]
    parts += study_sections(results, page.parent)
    write_text(page, with_contents("\n".join(parts).rstrip() + "\n"))
    return page


def heading_anchor(title: str) -> str:
    """The anchor GitHub gives a heading: lower case, only letters, digits, ``-``, ``_`` and
    spaces kept, spaces made ``-``."""
    return re.sub(r"[^\w\- ]", "", title.lower()).replace(" ", "-")


def with_contents(text: str) -> str:
    """``text`` with a list of its ``## `` sections, linked, before the first of them (a long
    page a reader can jump through); a page without sections is returned unchanged."""
    lines = text.split("\n")
    heads = [i for i, line in enumerate(lines) if line.startswith("## ")]
    if not heads:
        return text
    links = [f"- [{lines[i][3:]}](#{heading_anchor(lines[i][3:])})" for i in heads]
    return "\n".join(lines[: heads[0]] + ["On this page:", "", *links, ""] + lines[heads[0] :])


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
        print(f"wrote {results_page().relative_to(REPO)}")
        print(f"wrote {write_readme().relative_to(REPO)} (its results table)")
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
