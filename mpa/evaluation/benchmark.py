"""Every table and study of the paper in one resumable run, and one report.

    OUT/
      main/          Tables 1 and 2 (+ the privileged reference row): results folder
      ablations/     Table 3 and the appendix: adapter and each principle, every base policy
      studies/steps|modes|samples|guidance/   study.json, study.png, eval/
      report.md      all tables, the studies' tables and figures, the exact configuration

``quick`` keeps 2 scenes per split, seed 0, the studies' quick points and short training: a
small version of every table (docs/results.md gives its run time)."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

from mpa.counterfactual.returns import TAIL_COUNTS, check_tail_counts
from mpa.errors import InputError
from mpa.evaluation.run import DEFAULT_BATCH
from mpa.registry import BASE_POLICIES as BASES
from mpa.registry import BASELINES
from mpa.sim.rewards import PrincipleWeights, check_weights

PARTS = ("main", "ablations", "samples", "guidance", "modes", "steps")
TABLE_PARTS = PARTS[:2]  # the parts that are tables of agents (the rest: studies)


@dataclass(frozen=True)
class BenchmarkConfig:
    seeds: tuple[int, ...] = (0, 1, 2)  # the main tables
    ablation_seeds: tuple[int, ...] = (0,)
    study_seeds: tuple[int, ...] = (0,)
    parts: tuple[str, ...] = PARTS
    quick: bool = False
    workers: int = 1
    batch: int = DEFAULT_BATCH  # episodes of one scene per batch of worlds
    ray_address: str | None = None
    max_steps: int = 200
    study_base: str = "ltf"
    ablation_limit: int = 0  # at most this many scenes per split for the ablations (0: all given)
    study_limit: int = 0  # and for the studies
    train_scene_dirs: tuple[str, ...] = ()  # studies' data from these scenes instead of the train split
    train_scenes: int = 0
    models: tuple[str, ...] = ()  # checkpoint folders searched before assets/ (`mpa reproduce`'s)
    # the main table's baseline rows: a run's own (`mpa reproduce` trains them), else every shipped one
    baselines: tuple[str, ...] = BASELINES
    selection: str = ""  # the validated MPA options: the main table's default rows are mpa:BASE+this
    # the validated options of the paper configuration's rows (main and ablations), e.g.
    # "+paper+route=0.25+value=value-dagger2": its Q model chosen on validation ("": plain +paper)
    paper_variant: str = ""
    # the principle weights of the +paper rows' selection (those their adapters' a* was chosen with)
    weights: tuple[float, float, float, float] = PrincipleWeights.default_tuple()
    # the MPA rows of the main table and the ablations: each trained model set (+train_seed=N);
    # one training seed is not enough to read an ablation by (docs/results.md)
    training_seeds: tuple[int, ...] = (0,)
    training_bases: tuple[str, ...] = BASES  # the bases whose MPA rows run per training seed
    committed: str = ""  # a folder of PART.csv (episodes.csv of earlier sessions) whose episodes count as run
    # the studies (mpa.evaluation.studies): their adapters' data and training as the run's, each
    # point once per training seed; study_data: the modes study's data (default: generated)
    tail: int = 0
    tail_counts: str = TAIL_COUNTS[0]
    study_training_seeds: tuple[int, ...] = (0,)
    study_data: tuple[str, ...] = ()
    seed: int = 0

    def __post_init__(self) -> None:
        unknown = [p for p in self.parts if p not in PARTS]
        if unknown:
            raise InputError(f"unknown benchmark parts {unknown}; known: {', '.join(PARTS)}")
        object.__setattr__(self, "weights", check_weights(self.weights, "benchmark weights"))
        from mpa.method.options import check_train_seeds

        check_train_seeds(self.training_seeds, "benchmark training seeds")
        check_train_seeds(self.study_training_seeds, "benchmark study training seeds")
        check_tail_counts(self.tail_counts, "benchmark tail_counts")
        unknown = [b for b in self.baselines if b not in BASELINES]
        if unknown:
            raise InputError(f"unknown benchmark baselines {unknown}; known: {', '.join(BASELINES)}")
        if self.paper_variant and not self.paper_variant.startswith("+paper"):
            raise InputError(f"benchmark paper_variant must start with '+paper', not {self.paper_variant!r}")


def part_agents(part: str, cfg: BenchmarkConfig) -> list[str]:
    """The agents of a table: the preset's (of its baselines, ``cfg.baselines``), the validated
    variant in place of the code's default MPA row (main), the +paper rows in their validated
    form (``cfg.paper_variant``), they and the selection oracles ranking with ``cfg.weights``
    (in the main table each beside its twin with the run's braking check, ``braking_oracle``),
    the MPA rows of the main table and of the ablations once per training seed."""
    from mpa.evaluation.presets import PRESETS, braking_oracle, selection_oracle
    from mpa.method.options import paper_weights

    agents = [a for a in PRESETS[part]["agents"]() if a not in BASELINES or a in cfg.baselines]
    if cfg.paper_variant:  # the paper configuration's rows with their validated Q model
        agents = [a.replace("+paper", cfg.paper_variant, 1) if a.startswith("mpa:") else a for a in agents]
    if part == "main" and cfg.selection:  # the validated variant replaces the code's default row (and its second)
        agents = [with_selection(a, cfg.selection) for a in agents]
    oracles = {selection_oracle(b): selection_oracle(b, cfg.weights) for b in BASES}  # the run's weights
    agents = [oracles.get(a, a) for a in agents]
    if part == "main":  # beside each selection oracle, the one whose values are the run's Q targets
        with_braking = [(a, braking_oracle(a, cfg.tail, cfg.tail_counts)) for a in agents]
        agents = [x for a, b in with_braking for x in (a, b) if x is not None]
    agents = list(dict.fromkeys(paper_weights(a, cfg.weights) for a in agents))
    if part in ("main", "ablations"):
        agents = with_training_seeds(agents, cfg.training_seeds, cfg.training_bases)
    return agents


def with_selection(agent: str, selection: str) -> str:
    """A main-table MPA row of the default variant (``mpa:BASE`` or ``mpa:BASE+OPTIONS``, not
    ``+paper``) as the validated variant: ``selection``'s options right after the base, the
    row's own after them (a later option wins). Every other agent as it is."""
    if not agent.startswith("mpa:") or "+paper" in agent:
        return agent
    base, plus, rest = agent[len("mpa:") :].partition("+")
    return f"mpa:{base}{selection}{plus}{rest}"


def _split_scenes(scenes: list[tuple[str, str, str]], splits, limit: int = 0) -> list[tuple[str, str, str]]:
    """The scenes of the splits; with ``limit``, at most that many per split, spread over layouts."""
    from mpa.scene.catalog import spread

    out = []
    for split in dict.fromkeys(s[2] for s in scenes):
        if split in splits:
            rows = [s for s in scenes if s[2] == split]
            out += spread(rows, limit, key=lambda r: r[0]) if limit else rows
    return out


def part_scenes(part: str, scenes: list[tuple[str, str, str]], cfg: BenchmarkConfig) -> list[tuple[str, str, str]]:
    """The scenes a table part runs on: those of its preset's splits (the ablations at most
    ``cfg.ablation_limit`` per split)."""
    from mpa.evaluation.presets import PRESETS

    return _split_scenes(scenes, PRESETS[part]["splits"], cfg.ablation_limit if part == "ablations" else 0)


def with_training_seeds(agents: list[str], seeds: tuple[int, ...], bases=BASES) -> list[str]:
    """Every MPA agent of ``bases`` once per training seed (``+train_seed=N`` for N > 0; the
    tables pool them into one row); every other agent once."""
    from mpa.evaluation.tables import base_of

    out = []
    for a in agents:
        out.append(a)
        if base_of(a) in bases:
            out += [f"{a}+train_seed={n}" for n in seeds if n > 0]
    return list(dict.fromkeys(out))


STUDY_ORDER = ("samples", "guidance", "modes", "steps")  # the evaluation-only studies first


def passes(cfg: BenchmarkConfig) -> list[tuple[str, list[int]]]:
    """The benchmark's evaluations in the order they run, (part, seeds) each: the main tables
    with their first seed, the ablations, the studies, then the main tables' other seeds. A run
    that spans many sessions thus has every table and every study over all its scenes before
    it spends its time on more seeds (the intervals are over scenes; the seeds only sharpen
    each scene's mean)."""
    main = [("main", list(cfg.seeds))] if "main" in cfg.parts else []
    ablations = [("ablations", list(cfg.ablation_seeds))] if "ablations" in cfg.parts else []
    studies = [(name, list(cfg.study_seeds)) for name in STUDY_ORDER if name in cfg.parts]
    if main and len(cfg.seeds) > 1 and (ablations or studies):
        return [("main", list(cfg.seeds[:1])), *ablations, *studies, *main]
    return main + ablations + studies


def table_passes(cfg: BenchmarkConfig) -> list[tuple[str, list[int]]]:
    """The passes of the table parts (main, ablations), in the order they run (:func:`passes`)."""
    return [(part, seeds) for part, seeds in passes(cfg) if part in TABLE_PARTS]


def _committed(cfg: BenchmarkConfig, part: str) -> Path | None:
    """The part's committed episodes (``COMMITTED/PART.csv``), when there are any."""
    path = Path(cfg.committed) / f"{part}.csv" if cfg.committed else None
    return path if path is not None and path.is_file() else None


def run_benchmark(
    out: Path, scenes: list[tuple[str, str, str]], cfg: BenchmarkConfig, progress=None, say=None, count=None
) -> str:
    """Runs the chosen parts over ``scenes`` ((id, path, split) of in_domain / unseen /
    safety_critical) and writes OUT/report.md; returns its text."""
    from mpa.storage.atomic import write_text
    from mpa.storage.outputs import claim_output

    out = claim_output(Path(out), "mpa benchmark", legacy=("report.md", "main", "ablations", "studies"))
    say = say or (lambda _msg: None)
    tables: dict[str, str] = {}
    studies: dict[str, str] = {}
    study_scenes = _split_scenes(scenes, ("unseen", "safety_critical"), cfg.study_limit)
    for part, seeds in passes(cfg):
        if part in TABLE_PARTS:
            tables[part] = _run_table(out, part, seeds, scenes, cfg, progress, say, count)
        else:
            studies[part] = _run_study(out, part, study_scenes, cfg, progress, say, count)
    sections = [tables[p] for p in TABLE_PARTS if p in tables]
    sections += [studies[name] for name in STUDY_ORDER if name in studies]
    head = [
        "# MPA benchmark report",
        "",
        f"Configuration: {json.dumps({k: v for k, v in cfg.__dict__.items()})}",
        "",
        f"Scenes: {len(scenes)} ({', '.join(sorted({s[2] for s in scenes}))}).",
        "",
    ]
    text = "\n".join(head + sections)
    write_text(out / "report.md", text)
    return text


def _run_table(out: Path, part: str, seeds: list[int], scenes, cfg: BenchmarkConfig, progress, say, count) -> str:
    """One pass of a table part: its agents on its scenes with ``seeds``; returns its report section."""
    from mpa.evaluation.presets import PRESETS
    from mpa.evaluation.run import evaluate
    from mpa.evaluation.tables import write_tables

    agents = part_agents(part, cfg)
    chosen = part_scenes(part, scenes, cfg)
    if not chosen:
        splits = PRESETS[part]["splits"]
        raise InputError(f"benchmark part {part!r}: no scenes of the splits {', '.join(splits)}")
    label = f"{part}: {len(agents)} agents x {len(chosen)} scenes x {len(seeds)} seeds"
    say(label)
    rows = evaluate(
        agents,
        chosen,
        seeds,
        out / part,
        cfg.workers,
        cfg.ray_address,
        cfg.max_steps,
        progress,
        models=tuple(cfg.models),
        batch=cfg.batch,
        committed=_committed(cfg, part),
        say=lambda msg, label=label: say(f"{label}; {msg}"),  # the phase keeps its name
        count=count,
    )
    write_tables(out / part, rows, agents)
    return _table_section(out / part, part)


def _run_study(out: Path, name: str, study_scenes, cfg: BenchmarkConfig, progress, say, count) -> str:
    """One study, its points the run's method (its variant, checkpoints and training); returns its section."""
    from mpa.evaluation.studies import StudyConfig, quick_training, run_study

    if not study_scenes:
        raise InputError("the studies need unseen or safety_critical scenes")
    say(f"study {name}")
    scfg = StudyConfig(
        base=cfg.study_base,
        seed=cfg.seed,
        quick=cfg.quick,
        train_scenes=cfg.train_scenes,
        scene_dirs=cfg.train_scene_dirs,
        workers=cfg.workers,
        variant=cfg.selection,
        models=tuple(cfg.models),
        weights=cfg.weights,
        tail=cfg.tail,
        tail_counts=cfg.tail_counts,
        training_seeds=cfg.study_training_seeds,
        data=cfg.study_data if name == "modes" else (),
        committed=cfg.committed,
    )
    if cfg.quick:
        scfg = quick_training(scfg)
    result = run_study(
        name, out / "studies" / name, scfg, study_scenes, list(cfg.study_seeds), cfg.max_steps, progress, say, count
    )
    return _study_section(result, f"studies/{name}/study.png")


TITLES = {"main": "Main tables (Tables 1 and 2)", "ablations": "Ablations (Table 3 and appendix)"}


def _table_section(folder: Path, part: str) -> str:
    from mpa.evaluation.tables import markdown

    summary = json.loads((folder / "summary.json").read_text())["agents"]
    meta = json.loads((folder / "eval.json").read_text())
    agents = [a for a in meta["agents"] if a in summary]
    return "\n".join(
        [
            f"## {TITLES[part]}",
            "",
            f"{len(agents)} agents x {len(meta['scenes'])} scenes x seeds {meta['seeds']}. Cells: mean "
            "[95 % bootstrap interval over scenes, each scene averaged over its seeds] ± std over seeds. "
            f"Every episode: [{part}/episodes.csv]({part}/episodes.csv).",
            "",
            # the split titles name the main tables; elsewhere the split alone
            markdown(summary, agents) if part == "main" else re.sub(r" \(Table [^)]*\)", "", markdown(summary, agents)),
            f"![HDScore]({part}/hdscore.png)",
            "",
            differences if (differences := _read(folder / "differences.md")) else "",
        ]
    )


def _read(path: Path) -> str:
    return path.read_text() if path.is_file() else ""


def _study_section(result: dict, figure: str) -> str:
    from mpa.evaluation.studies import markdown

    return "\n".join([f"## {result['title']}", "", markdown(result), f"![{result['study']}]({figure})", ""])
