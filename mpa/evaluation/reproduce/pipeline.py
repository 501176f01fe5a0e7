"""The run itself: data -> models -> on-policy rounds -> selection on validation -> benchmark,
each step skipping what an earlier run (or a committed one) finished."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path

from mpa.errors import InputError
from mpa.evaluation.reproduce.config import STEPS, ReproduceConfig, check_resume, run_models
from mpa.evaluation.reproduce.data import generate_data
from mpa.evaluation.reproduce.rounds import fallback_values, final_values, onpolicy_rounds, perception_values
from mpa.evaluation.reproduce.selection import paper_choice, select, select_baselines
from mpa.evaluation.reproduce.training import train_models


def _restore_committed(out: Path, cfg: ReproduceConfig, say: Callable[[str], None]) -> None:
    """With ``--committed``: the checkpoints (and the selection) an earlier session committed for
    this run (``mpa.evaluation.run_state``), checked to be of its frozen settings."""
    from mpa.evaluation.run_state import RUN, restore_run

    if not cfg.benchmark.committed:
        return
    committed = Path(cfg.benchmark.committed)
    if (committed / RUN / "reproduce.json").is_file():
        check_resume(committed / RUN / "reproduce.json", cfg)
        restore_run(out, committed, run_models(cfg), say)


def reproduce(
    out: Path,
    cfg: ReproduceConfig,
    benchmark_scenes: list[tuple[str, str, str]],
    say: Callable[[str], None] | None = None,
    progress=None,
    until: str = "benchmark",
    count=None,
) -> dict:
    """Data -> models -> selection on validation -> benchmark, stopping after step ``until`` (one
    of :data:`STEPS`); returns what was reached: {"data", "models", "selection", "report"}."""
    from mpa.evaluation.benchmark import run_benchmark
    from mpa.storage.atomic import write_text
    from mpa.storage.outputs import claim_output

    if until not in STEPS:
        raise InputError(f"unknown step {until!r} (--until); known: {', '.join(STEPS)}")
    say = say or (lambda _msg: None)
    out = claim_output(Path(out), "mpa reproduce", legacy=("reproduce.json",))
    if any(s[2] == "validation" for s in benchmark_scenes):
        raise InputError("the benchmark's scenes must not include the validation split")
    check_resume(out / "reproduce.json", cfg)
    write_text(out / "reproduce.json", json.dumps(asdict(cfg), indent=1, default=list))
    _restore_committed(out, cfg, say)
    data = generate_data(out, cfg, say)
    reached: dict = {"data": {b: str(p) for b, p in data.items()}}
    if until == "data":
        return reached
    models = train_models(out, cfg, data, say)
    reached["models"] = str(models)
    if until == "models":
        return reached
    if cfg.onpolicy:
        onpolicy_rounds(out, cfg, data, models, say)
        final_values(out, cfg, data, models, say)
        fallback_values(out, cfg, data, models, say)
        perception_values(out, cfg, data, models, say)
    if until == "onpolicy":
        return reached
    reached["selection"] = selection = select(out, cfg, models, say)
    if cfg.baselines:
        reached["baseline_selection"] = select_baselines(out, cfg, models, say)
    if until == "selection":
        return reached
    say(f"selection frozen: mpa:BASE{selection['chosen']}; the benchmark")
    bench = benchmark_config(cfg, selection, models)
    reached["report"] = run_benchmark(out / "benchmark", benchmark_scenes, bench, progress, say, count)
    return reached


def benchmark_config(cfg: ReproduceConfig, selection: dict, models: Path):
    """The benchmark of a run: its frozen selection's variants, its checkpoints (``models``) and
    settings. The studies make their own data: a study spans sessions, and the run's data
    folders are on one machine only (a modes study pointed at them would, on a fresh machine,
    find no data, and its frozen settings would refuse a new folder)."""
    return replace(
        cfg.benchmark,
        weights=cfg.weights,
        models=(str(models),),
        baselines=cfg.baselines,  # those the run trained: no shipped model joins its tables
        selection=selection["chosen"],
        # a selection of before this choice was recorded holds the evidence to make it
        paper_variant=selection.get("paper_chosen", paper_choice(selection["candidates"])),
        training_seeds=tuple(range(cfg.members)),
        training_bases=cfg.bases,  # the bases whose adapters this run trained per seed
        # the studies train their points as this run trains its models, two training seeds each
        tail=cfg.tail,
        tail_counts=cfg.tail_counts,
        study_training_seeds=tuple(range(min(2, cfg.members))),
    )
