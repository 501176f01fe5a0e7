"""``mpa eval``, ``mpa benchmark``, ``mpa reproduce`` and ``mpa study``: closed-loop evaluation runs,
the paper's tables, the whole pipeline from scratch, and the scaling studies."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from mpa.checks import MAX_BATCH, MAX_SEED
from mpa.cli.common import _epoch_list, _fail, _weights
from mpa.errors import MPAError
from mpa.evaluation.run import DEFAULT_BATCH as EVAL_BATCH


def _eval_scenes(splits, scenes: Path | None, limit: int) -> list[tuple[str, str, str]]:
    """(id, path, split) of the named splits (at most ``limit`` per split, spread over its
    layouts) or of a folder of scene folders."""
    from mpa.scene.catalog import list_scenes, spread, unbuilt

    chosen: list[tuple[str, str, str]] = []
    if splits:
        entries = list_scenes()
        known = sorted({e["split"] for e in entries})
        for s in splits:
            if s not in known:
                raise MPAError(f"unknown split {s!r}; known: {', '.join(known)}")
            rows = [e for e in entries if e["split"] == s]
            if limit and len(rows) > limit:
                rows = spread(rows, limit)
            if unbuilt(rows, s):
                raise MPAError(unbuilt(rows, s))
            chosen += [(e["id"], e["path"], s) for e in rows]
    else:
        if not scenes.is_dir():
            raise MPAError(
                f"{scenes}: --scenes must be a folder of scene folders ({'a file' if scenes.exists() else 'not found'})"
            )
        folders = sorted(p for p in scenes.iterdir() if (p / "scene.json").is_file())
        if not folders:
            raise MPAError(f"no scene folders in {scenes}")
        from mpa.scene.io import read_scene_id

        ids: dict[str, Path] = {}
        for p in folders:  # one name everywhere: the scene's id (validated by the reader)
            sid = read_scene_id(p)
            if sid in ids:
                raise MPAError(f"scene folders {ids[sid]} and {p} hold the same scene id {sid!r}")
            ids[sid] = p
        chosen = [(sid, str(p), scenes.name) for sid, p in ids.items()]
    return chosen


def eval_cmd(
    agents: list[str] = typer.Option(None, "--agents", help="agent names (one or more values, or repeat the flag)"),
    preset: str = typer.Option(None, help="main, ablations, samples or guidance: the agents and splits of a table"),
    quick: bool = typer.Option(False, "--quick", help="a small version: 2 scenes per split, seed 0 only"),
    splits: list[str] = typer.Option(None, "--splits", help="scene splits: in_domain, unseen, safety_critical"),
    scenes: Path = typer.Option(None, help="a folder of scene folders instead of splits"),
    seeds: list[int] = typer.Option(
        None, "--seeds", min=0, max=MAX_SEED, help="episode seeds (one or more, or repeat the flag; default 0 1 2)"
    ),
    seed: int = typer.Option(None, "--seed", min=0, max=MAX_SEED, help="one episode seed: the same as --seeds SEED"),
    out: Path = typer.Option(Path("out/results"), help="results folder (resumable)"),
    limit: int = typer.Option(
        0, min=0, help="at most this many scenes per split (0: all), taken evenly over the split"
    ),
    max_steps: int = typer.Option(200, min=1, max=100_000, help="episode step limit"),
    workers: int = typer.Option(1, min=1, max=256, help="local worker processes"),
    batch: int = typer.Option(
        EVAL_BATCH, min=1, max=MAX_BATCH, help="episodes of one scene run as the worlds of one engine"
    ),
    ray: str = typer.Option(None, help="'auto', an address, or 'local' (a local Ray with --workers CPUs)"),
    models: list[Path] = typer.Option(
        None, "--models", help="checkpoint folders searched before assets/ (one or more)"
    ),
    committed: Path = typer.Option(
        None, help="an episodes.csv of an earlier session: its episodes of this run (same checkpoints) count as run"
    ),
) -> None:
    """Closed-loop evaluation of agents on scene splits over seeds: records, tables, summary.json."""
    from mpa.evaluation.run import evaluate
    from mpa.evaluation.tables import write_tables
    from mpa.progress import ProgressReport

    try:
        if seed is not None and seeds and list(seeds) != [seed]:
            raise MPAError(f"give --seed or --seeds, not both (--seed {seed}, --seeds {' '.join(map(str, seeds))})")
        seeds = [seed] if seed is not None else list(seeds or (0, 1, 2))
        if preset is not None:
            from mpa.evaluation.presets import preset as load_preset

            p_agents, p_splits = load_preset(preset)
            agents = list(agents or []) + [a for a in p_agents if a not in (agents or [])]
            splits = list(splits or []) or ([] if scenes is not None else p_splits)
        if quick:
            limit = min(limit, 2) if limit else 2
            seeds = [0]
        if not agents:
            raise MPAError("give --agents or --preset")
        if (not splits) == (scenes is None):
            raise MPAError("give --splits or --scenes (one of them)")
        chosen = _eval_scenes(splits, scenes, limit)
        total = len(agents) * len(chosen) * len(seeds)
        with ProgressReport("mpa eval", total=total, unit="episodes") as bar:
            rows = evaluate(
                list(agents),
                chosen,
                list(seeds),
                out,
                workers,
                ray,
                max_steps,
                progress=lambda r: bar.advance(),
                models=tuple(models or ()),
                batch=batch,
                committed=committed,
                say=lambda msg: bar.describe(f"mpa eval; {msg}"),
                count=bar.count,
            )
        summary = write_tables(out, rows, list(agents))
    except MPAError as exc:
        _fail(exc)
    typer.echo(json.dumps({"out": str(out), "episodes": len(rows), "agents": list(summary)}))


def _split_limits(items) -> dict[str, int]:
    out = {}
    for item in items or ():
        split, _, n = item.partition("=")
        if not n.isdigit() or split not in ("in_domain", "unseen", "safety_critical"):
            raise MPAError(f"--split-limit takes SPLIT=N with SPLIT in_domain, unseen or safety_critical, not {item!r}")
        out[split] = int(n)
    return out


def benchmark_cmd(
    out: Path = typer.Option(Path("out/benchmark"), help="benchmark folder (resumable)"),
    quick: bool = typer.Option(False, "--quick", help="small version of every table: 2 scenes per split, seed 0"),
    parts: list[str] = typer.Option(
        None, "--parts", help="main, ablations, samples, guidance, modes, steps (one or more)"
    ),
    seeds: list[int] = typer.Option(
        [0, 1, 2], "--seeds", min=0, max=MAX_SEED, help="episode seeds of the tables (one or more)"
    ),
    ablation_seeds: list[int] = typer.Option(
        [0], "--ablation-seeds", min=0, max=MAX_SEED, help="episode seeds of the ablations (one or more)"
    ),
    study_seeds: list[int] = typer.Option(
        [0], "--study-seeds", min=0, max=MAX_SEED, help="episode seeds of the studies (one or more)"
    ),
    training_seeds: list[int] = typer.Option(
        [0],
        "--training-seeds",
        min=0,
        max=99,
        help="the MPA rows of the main table and the ablations: these training seeds' checkpoints (N > 0: "
        "adapter-BASE-eN, value-eN)",
    ),
    study_training_seeds: list[int] = typer.Option(
        [0], "--study-training-seeds", min=0, max=99, help="the studies: each point trained and run once per seed"
    ),
    seed: int = typer.Option(0, min=0, max=MAX_SEED, help="seed of the studies' data generation and training"),
    limit: int = typer.Option(0, min=0, help="at most this many scenes per split (0: all)"),
    split_limit: list[str] = typer.Option(
        None, "--split-limit", help="SPLIT=N: another limit for one split (one or more)"
    ),
    ablation_limit: int = typer.Option(
        0, min=0, help="ablations: at most this many of those scenes per split (0: all)"
    ),
    study_limit: int = typer.Option(0, min=0, help="studies: at most this many of those scenes per split (0: all)"),
    train_scenes: int = typer.Option(0, min=0, help="studies: at most this many train scenes for new data (0: all)"),
    max_steps: int = typer.Option(200, min=1, max=100_000, help="episode step limit"),
    workers: int = typer.Option(1, min=1, max=256, help="local worker processes"),
    batch: int = typer.Option(
        EVAL_BATCH, min=1, max=MAX_BATCH, help="episodes of one scene run as the worlds of one engine"
    ),
    ray: str = typer.Option(None, help="'auto', an address, or 'local' (a local Ray with --workers CPUs)"),
    committed: Path = typer.Option(
        None, help="a folder of PART.csv (earlier sessions' episodes.csv, e.g. docs/results): episodes counted as run"
    ),
    baselines: list[str] = typer.Option(
        None, "--baselines", help="the main table's baseline rows (one or more; 'none': none; default all)"
    ),
) -> None:
    """The paper's tables, ablations and scaling studies in one resumable run; OUT/report.md."""
    from mpa.evaluation.benchmark import PARTS, BenchmarkConfig, run_benchmark
    from mpa.progress import ProgressReport

    try:
        limits = _split_limits(split_limit)
        if quick:
            limit = min(limit, 2) if limit else 2
            limits = {k: min(v, 2) if v else 2 for k, v in limits.items()}
            seeds, ablation_seeds, study_seeds, training_seeds = [0], [0], [0], [0]
            study_training_seeds = [0]
            train_scenes = min(train_scenes, 6) if train_scenes else 6
        cfg = BenchmarkConfig(
            study_training_seeds=tuple(study_training_seeds),
            seeds=tuple(seeds),
            ablation_seeds=tuple(ablation_seeds),
            study_seeds=tuple(study_seeds),
            training_seeds=tuple(training_seeds),
            parts=tuple(parts or PARTS),
            quick=quick,
            workers=workers,
            batch=batch,
            ray_address=ray,
            max_steps=max_steps,
            train_scenes=train_scenes,
            seed=seed,
            ablation_limit=ablation_limit,
            study_limit=study_limit,
            committed=str(committed or ""),
            **({"baselines": () if list(baselines) == ["none"] else tuple(baselines)} if baselines else {}),
        )
        from mpa.storage.outputs import claim_output

        claim_output(out, "mpa benchmark", legacy=("report.md", "main", "ablations", "studies"))  # before any work
        chosen = []
        for split in ("in_domain", "unseen", "safety_critical"):
            chosen += _eval_scenes([split], None, limits.get(split, limit))
        with ProgressReport("benchmark", total=None) as bar:
            run_benchmark(
                out,
                chosen,
                cfg,
                progress=lambda r: bar.advance(),
                say=lambda msg: bar.describe(msg),
                count=bar.count,
            )
    except MPAError as exc:
        _fail(exc)
    typer.echo(json.dumps({"out": str(out), "report": str(out / "report.md")}))


def reproduce_cmd(
    out: Path = typer.Option(Path("out/reproduce"), help="output folder (resumable)"),
    quick: bool = typer.Option(False, "--quick", help="the whole pipeline small: 2 train / validation scenes, 1 epoch"),
    bases: list[str] = typer.Option(None, "--bases", help="base policies (one or more; default all)"),
    baselines: list[str] = typer.Option(
        None, "--baselines", help="the baselines to train (one or more; 'none': none; default all)"
    ),
    members: int = typer.Option(
        None, min=1, max=16, help="training seeds of every MPA model (adapters, Q models: ensemble members; default 3)"
    ),
    train_scenes: int = typer.Option(
        30, min=1, help="training-split scenes whose counterfactual data trains the models"
    ),
    train_adversarial_scenes: int = typer.Option(
        20, min=0, help="train_adversarial scenes (safety-critical situations in the training town) added to them"
    ),
    until: str = typer.Option(
        "benchmark", help="stop after this step: data, models, onpolicy, selection or benchmark (a later run goes on)"
    ),
    onpolicy: bool = typer.Option(
        True, "--onpolicy/--no-onpolicy", help="a round of on-policy (DAgger) data and the value-dagger Q models"
    ),
    onpolicy_rounds: int = typer.Option(
        1, min=1, max=8, help="DAgger rounds: round R drives with round R-1's Q model (value-daggerR-1)"
    ),
    onpolicy_agent: list[str] = typer.Option(
        ["+paper"],
        help="the MPA options of the on-policy driver (mpa:BASE...; '' for the default variant); repeated: "
        "one per round, the last driving the rounds after it",
    ),
    tail: int = typer.Option(
        0, min=0, max=200, help="braking-check steps of every return (a doomed plan counts a collision; 0: off)"
    ),
    tail_counts: str = typer.Option(
        "collision_or_off_road", help="what the braking check counts: collision_or_off_road or obstacles_ahead"
    ),
    weights: str = typer.Option(
        "1,1,20,1", help="principle weights route,dist,collision,speed of a* and of mpa:BASE+paper's selection"
    ),
    adapter_epochs: int = typer.Option(60, min=1, max=100_000, help="adapter epochs"),
    value_epochs: int = typer.Option(8, min=1, max=100_000, help="Q model epochs"),
    final_q_within_state_weight: float = typer.Option(
        4.0,
        help="the final Q models (value-final): their within-state loss weight, on all the run's data (0: none)",
    ),
    perception: bool = typer.Option(
        False,
        "--perception/--no-perception",
        help="also train the geometric BEV perception and Q models that read the scene through it "
        "(value-bev-final, ...: the final Q models' data and stages, another scene encoder), and their twins "
        "with LTF's encoder on the same data (value-twin-final, ...)",
    ),
    fallback_round: bool = typer.Option(
        False,
        "--fallback-round/--no-fallback-round",
        help="after the final Q models, one more on-policy round driven by the paper's configuration with the "
        "braking check's stop among the candidates (+fallback), and value-final-fb, ... fine-tuned on the final "
        "data and that round; their +fallback variants join the selection",
    ),
    baseline_epochs: int = typer.Option(
        70, min=1, max=100_000, help="the baselines' training budget in epochs (about MPA's minutes per training seed)"
    ),
    baseline_snapshots: str = typer.Option(
        "20,40",
        help="epochs (comma-separated, fewer than --baseline-epochs; '': none) after which a baseline is "
        "saved too; the validation chooses among them and the budget",
    ),
    limit: int = typer.Option(0, min=0, help="benchmark: at most this many scenes per split (0: all)"),
    seeds: list[int] = typer.Option([0, 1, 2], "--seeds", min=0, max=MAX_SEED, help="episode seeds of the tables"),
    seed: int = typer.Option(0, min=0, max=MAX_SEED, help="seed of data generation and training"),
    max_steps: int = typer.Option(200, min=1, max=100_000, help="episode step limit"),
    workers: int = typer.Option(1, min=1, max=256, help="local worker processes"),
    committed: Path = typer.Option(
        None,
        help="earlier sessions' results (e.g. docs/results): PART.csv and validation.csv episodes count as run, "
        "run/models/ checkpoints (bench.commit_run) as trained",
    ),
) -> None:
    """Every model from today's code and every table: counterfactual data of each base, adapters,
    Q model, baselines, the selection on the validation split (OUT/selection.json), then the
    benchmark on the evaluation splits with those models (resumable)."""
    from mpa.evaluation.benchmark import BenchmarkConfig
    from mpa.evaluation.reproduce import ReproduceConfig, quick_config, reproduce
    from mpa.progress import ProgressReport

    try:
        chosen_bases = tuple(bases) if bases else None
        # the method's knobs: the same with --quick, which is small in scenes, epochs and episodes
        method = dict(
            onpolicy=onpolicy,
            onpolicy_rounds=onpolicy_rounds,
            onpolicy_agent=tuple(onpolicy_agent),
            tail=tail,
            tail_counts=tail_counts,
            weights=_weights(weights),
            final_value_within_state_weight=final_q_within_state_weight,
            perception=perception,
            fallback_round=fallback_round,
        )
        if quick:
            cfg = quick_config(seed=seed, workers=workers, **method)
            limit = 2
        else:
            bench = BenchmarkConfig(seeds=tuple(seeds), workers=workers, max_steps=max_steps, seed=seed)
            cfg = ReproduceConfig(
                train_scenes=train_scenes,
                train_adversarial_scenes=train_adversarial_scenes,
                adapter_epochs=adapter_epochs,
                value_epochs=value_epochs,
                baseline_epochs=baseline_epochs,
                baseline_snapshots=_epoch_list(baseline_snapshots, "--baseline-snapshots"),
                max_steps=max_steps,
                benchmark=bench,
                workers=workers,
                seed=seed,
                **method,
            )
        import dataclasses

        if chosen_bases:
            cfg = dataclasses.replace(cfg, bases=chosen_bases)
        if baselines:
            cfg = dataclasses.replace(cfg, baselines=() if list(baselines) == ["none"] else tuple(baselines))
        if members is not None:  # also with --quick
            cfg = dataclasses.replace(cfg, members=members)
        if committed:  # also with --quick
            cfg = dataclasses.replace(cfg, benchmark=dataclasses.replace(cfg.benchmark, committed=str(committed)))
        from mpa.storage.outputs import claim_output

        claim_output(out, "mpa reproduce", legacy=("reproduce.json",))  # before any work
        scenes = []
        for split in ("in_domain", "unseen", "safety_critical"):
            scenes += _eval_scenes([split], None, limit)
        with ProgressReport("reproduce", total=None) as bar:
            result = reproduce(
                out, cfg, scenes, say=bar.describe, progress=lambda r: bar.advance(), until=until, count=bar.count
            )
    except MPAError as exc:
        _fail(exc)
    summary = {"out": str(out), "until": until}
    if "selection" in result:
        summary["selection"] = result["selection"]["chosen"]
    if "report" in result:
        summary["report"] = str(out / "benchmark" / "report.md")
    typer.echo(json.dumps(summary))


def study_cmd(
    name: str = typer.Argument(..., help="steps (T, Figure 7), modes (N, Figure 8), samples (K) or guidance"),
    base: str = typer.Option("ltf", help="base policy of the MPA agent"),
    values: list[str] = typer.Option(None, "--values", help="the study's points (one or more; default: the paper's)"),
    splits: list[str] = typer.Option(["unseen", "safety_critical"], "--splits", help="scene splits to evaluate on"),
    seeds: list[int] = typer.Option(
        [0], "--seeds", min=0, max=MAX_SEED, help="episode seeds (one or more values, or repeat the flag)"
    ),
    seed: int = typer.Option(0, min=0, max=MAX_SEED, help="seed of data generation and training"),
    limit: int = typer.Option(0, min=0, help="at most this many scenes per split (0: all)"),
    quick: bool = typer.Option(
        False, "--quick", help="small: 2 points, 2 scenes per split, 6 train scenes, short runs"
    ),
    data: list[Path] = typer.Option(None, "--data", help="modes study: counterfactual data (default: generated, T=5)"),
    train_scenes: int = typer.Option(
        0, min=0, help="steps / modes: at most this many train scenes for new data (0: all)"
    ),
    adapter_epochs: int = typer.Option(60, min=1, max=100_000, help="epochs of each adapter"),
    value_epochs: int = typer.Option(4, min=1, max=100_000, help="epochs of each Q model (steps study)"),
    training_seeds: list[int] = typer.Option(
        [0], "--training-seeds", min=0, max=99, help="steps / modes: each point trained once per seed (seed + N)"
    ),
    variant: str = typer.Option("", help="MPA options every point starts from (e.g. '+value=value-dagger2')"),
    models: list[Path] = typer.Option(None, "--models", help="checkpoint folders searched after the study's own"),
    weights: str = typer.Option("1,1,20,1", help="principle weights route,dist,collision,speed of the adapters' a*"),
    tail: int = typer.Option(0, min=0, max=200, help="braking-check steps of the study's new data (0: off)"),
    tail_counts: str = typer.Option(
        "collision_or_off_road", help="what the braking check counts: collision_or_off_road or obstacles_ahead"
    ),
    out: Path = typer.Option(None, help="study folder (default out/studies/NAME; resumable)"),
    max_steps: int = typer.Option(200, min=1, max=100_000, help="episode step limit"),
    workers: int = typer.Option(1, min=1, max=256, help="local worker processes"),
) -> None:
    """A scaling study: prepares each point's data and checkpoints, evaluates, plots study.png."""
    from mpa.evaluation.studies import STUDIES, StudyConfig, markdown, quick_training, run_study, study_values
    from mpa.progress import ProgressReport

    try:
        if quick:
            limit = min(limit, 2) if limit else 2
            seeds = [0]
            train_scenes = min(train_scenes, 6) if train_scenes else 6
        cfg = StudyConfig(
            base=base,
            seed=seed,
            values=tuple(values) if values else None,
            quick=quick,
            data=tuple(str(d) for d in data or ()),
            train_scenes=train_scenes,
            adapter_epochs=adapter_epochs,
            value_epochs=value_epochs,
            workers=workers,
            training_seeds=tuple(training_seeds),
            variant=variant,
            models=tuple(str(m) for m in models or ()),
            weights=_weights(weights),
            tail=tail,
            tail_counts=tail_counts,
        )
        cfg = quick_training(cfg) if quick else cfg
        if name not in STUDIES:
            raise MPAError(f"unknown study {name!r}; known: {', '.join(STUDIES)}")
        study_values(STUDIES[name], cfg)  # bad points fail before the scenes are looked up
        from mpa.storage.outputs import claim_output

        out = claim_output(out or Path("out/studies") / name, "mpa study", legacy=("study.json", "eval"))
        chosen = _eval_scenes(splits, None, limit)
        with ProgressReport(f"study {name}", total=None) as bar:
            result = run_study(
                name,
                out,
                cfg,
                chosen,
                list(seeds),
                max_steps,
                progress=lambda r: bar.advance(),
                say=lambda msg: bar.describe(f"study {name}: {msg}"),
                count=bar.count,
            )
    except MPAError as exc:
        _fail(exc)
    typer.echo(markdown(result))
