"""``mpa reproduce``: every model and every table from today's code, in one resumable run.

    OUT/
      data/BASE/            counterfactual data of each base policy on the training scenes
      models/adapter-BASE/  the residual adapter of each base
      models/value/         the Q model, on the data of every base (value-e1, ...: ensemble members)
      models/BASELINE/      ad-mlp-cf, bc-safe, diffusion on the same data
      validation/           the selection candidates on the validation split (an eval folder)
      selection.json        the choice (the MPA options of the validated row) and its evidence
      benchmark/            `mpa benchmark` with these models, run once the choice is frozen
      reproduce.json        the configuration

Every step skips what a previous run finished (a dataset with its manifest, a checkpoint with
its config, finished episodes, a written selection), so an interrupted run goes on where it
stopped. Every checkpoint records its provenance (``mpa.provenance``): the commit, the command,
the hashes of the data manifests it was trained on, its seed and its training time. The base
policies are the shipped ones; everything built on them is rebuilt here.

The protocol: every choice is made on the ``validation`` split (training town, scenes no model
trains on and no evaluation split holds) by :func:`select`, which writes the evidence; the
benchmark's evaluation splits run after that, once."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from mpa.errors import InputError
from mpa.evaluation.benchmark import BenchmarkConfig
from mpa.registry import BASE_POLICIES, BASELINES

# the MPA variants the validation chooses between (options appended to mpa:BASE): the code's
# default (no progress term, margin 1), the paper's configuration, and other margins
SELECTION_CANDIDATES = ("", "+paper", "+margin=0", "+margin=3")
SELECTION_METRIC = "hdscore"


@dataclass(frozen=True)
class ReproduceConfig:
    bases: tuple[str, ...] = BASE_POLICIES
    baselines: tuple[str, ...] = BASELINES
    train_scenes: int = 30  # training-split scenes whose counterfactual data trains every model
    train_scene_dirs: tuple[str, ...] = ()  # these scene folders instead (tests, small runs)
    horizon: int = 5
    beams: int = 2
    frame_stride: int = 16
    adapter_epochs: int = 60
    value_epochs: int = 8
    value_collision_weight: float = 10.0
    value_members: int = 3  # Q models of seeds seed, seed+1, ...: models/value, value-e1, value-e2
    baseline_epochs: int = 20
    selection_candidates: tuple[str, ...] = SELECTION_CANDIDATES
    validation_seeds: tuple[int, ...] = (0,)
    validation_limit: int = 0  # at most this many validation scenes (0: all)
    validation_scenes: tuple[tuple[str, str, str], ...] = ()  # (id, path, split) instead of the split
    max_steps: int = 200
    benchmark: BenchmarkConfig = field(default_factory=BenchmarkConfig)
    workers: int = 1
    seed: int = 0

    def __post_init__(self) -> None:
        unknown = [b for b in self.bases if b not in BASE_POLICIES]
        if unknown:
            raise InputError(f"unknown base policies {unknown}; known: {', '.join(BASE_POLICIES)}")
        unknown = [b for b in self.baselines if b not in BASELINES]
        if unknown:
            raise InputError(f"unknown baselines {unknown}; known: {', '.join(BASELINES)}")
        if not self.selection_candidates:
            raise InputError("the selection needs at least one candidate")


def quick_config(seed: int = 0, workers: int = 1, **overrides) -> ReproduceConfig:
    """The whole pipeline, small: 2 training scenes, short rollouts, 1-2 epochs, short episodes."""
    bench = BenchmarkConfig(
        seeds=(seed,), quick=True, max_steps=5, workers=workers, parts=("main",), seed=seed, ablation_limit=1
    )
    cfg = ReproduceConfig(
        train_scenes=2,
        horizon=2,
        beams=1,
        frame_stride=40,
        adapter_epochs=1,
        value_epochs=1,
        value_members=2,
        baseline_epochs=1,
        validation_seeds=(seed,),
        validation_limit=2,
        max_steps=5,
        benchmark=bench,
        workers=workers,
        seed=seed,
    )
    return replace(cfg, **overrides)


def _scene_dirs(cfg: ReproduceConfig) -> list[Path]:
    if cfg.train_scene_dirs:
        return [Path(p) for p in cfg.train_scene_dirs]
    from mpa.evaluation.studies import train_scene_dirs

    return train_scene_dirs(cfg.train_scenes)


def generate_data(out: Path, cfg: ReproduceConfig, say: Callable[[str], None]) -> dict[str, Path]:
    """OUT/data/BASE for every base (finished shards are skipped by the generator)."""
    from mpa.counterfactual.generate import GenerateConfig, generate
    from mpa.registry import make_agent

    dirs = _scene_dirs(cfg)
    data = {}
    for base in cfg.bases:
        folder = out / "data" / base
        if not (folder / "manifest.json").is_file():
            say(f"counterfactual data of {base} ({len(dirs)} scenes)")
            gcfg = GenerateConfig(
                base=base, horizon=cfg.horizon, beams=cfg.beams, frame_stride=cfg.frame_stride, seed=cfg.seed
            )
            generate(dirs, folder, gcfg, workers=cfg.workers, make_agent=make_agent)
        data[base] = folder
    return data


def train_models(out: Path, cfg: ReproduceConfig, data: dict[str, Path], say: Callable[[str], None]) -> Path:
    """OUT/models: an adapter per base, the Q model and the baselines (finished ones skipped)."""
    from mpa.method.train import train_adapter, train_baseline, train_value
    from mpa.training import TrainConfig

    models = out / "models"
    done = lambda name: (models / name / "config.json").is_file()  # noqa: E731
    for base in cfg.bases:
        if not done(f"adapter-{base}"):
            say(f"adapter of {base}")
            tcfg = TrainConfig(epochs=cfg.adapter_epochs, batch_size=64, lr=1e-3, seed=cfg.seed)
            train_adapter(base, [data[base]], models / f"adapter-{base}", tcfg, device="cpu")
    all_data = [data[b] for b in cfg.bases]
    for i, name in enumerate(value_names(cfg)):  # an ensemble's members differ by their seed only
        if not done(name):
            say(f"Q model {name}")
            tcfg = TrainConfig(epochs=cfg.value_epochs, batch_size=256, lr=1e-3, seed=cfg.seed + i)
            train_value(all_data, models / name, tcfg, collision_weight=cfg.value_collision_weight, device="cpu")
    baseline_data = [data[b] for b in cfg.bases]
    for name in cfg.baselines:
        if not done(name):
            say(f"baseline {name}")
            tcfg = TrainConfig(epochs=cfg.baseline_epochs, batch_size=32, lr=1e-3, seed=cfg.seed)
            train_baseline(name, baseline_data, models / name, tcfg, device="cpu")
    return models


def value_names(cfg: ReproduceConfig) -> list[str]:
    """The Q checkpoints: ``value`` and the other ensemble members (``mpa:BASE+ensemble=N``)."""
    return ["value"] + [f"value-e{i}" for i in range(1, cfg.value_members)]


def candidates(cfg: ReproduceConfig) -> tuple[str, ...]:
    """The selection's candidates, with the pessimistic ensemble where the members exist."""
    extra = (f"+ensemble={cfg.value_members}+pessimism=1",) if cfg.value_members > 1 else ()
    return tuple(dict.fromkeys((*cfg.selection_candidates, *extra)))


def validation_scenes(cfg: ReproduceConfig) -> list[tuple[str, str, str]]:
    if cfg.validation_scenes:
        return [tuple(s) for s in cfg.validation_scenes]
    from mpa.scene.catalog import BUILD_HINT, list_scenes, spread

    rows = [e for e in list_scenes() if e["split"] == "validation"]
    if not rows or not all(e["built"] for e in rows):
        raise InputError(f"the validation split is not built: {BUILD_HINT}")
    if cfg.validation_limit and len(rows) > cfg.validation_limit:
        rows = spread(rows, cfg.validation_limit)
    return [(e["id"], e["path"], "validation") for e in rows]


def select(out: Path, cfg: ReproduceConfig, models: Path, say: Callable[[str], None]) -> dict:
    """Each candidate MPA variant of every base on the validation scenes; the chosen variant has
    the best mean HDScore over the bases (ties: the earlier candidate). Writes OUT/selection.json
    (the choice, every candidate's numbers, the scenes and seeds) and returns it; an existing
    selection is kept (the choice is frozen once made)."""
    from mpa.evaluation.run import evaluate
    from mpa.evaluation.tables import summarize
    from mpa.storage.atomic import write_text

    path = out / "selection.json"
    if path.is_file():
        return json.loads(path.read_text())
    scenes = validation_scenes(cfg)
    options = candidates(cfg)
    agents = [f"mpa:{b}{v}" for v in options for b in cfg.bases]
    say(f"selection: {len(agents)} agents x {len(scenes)} validation scenes")
    rows = evaluate(
        agents,
        scenes,
        list(cfg.validation_seeds),
        out / "validation",
        cfg.workers,
        max_steps=cfg.max_steps,
        models=(str(models),),
        batch=cfg.benchmark.batch,
    )
    summary = summarize(rows)
    evidence = {}
    for v in options:
        per_base = {b: summary[f"mpa:{b}{v}"]["validation"][SELECTION_METRIC]["mean"] for b in cfg.bases}
        evidence[v or "(default)"] = {"mean": sum(per_base.values()) / len(per_base), "per_base": per_base}
    best = max(options, key=lambda v: evidence[v or "(default)"]["mean"])  # the first of ties
    result = {
        "chosen": best,
        "metric": SELECTION_METRIC,
        "split": "validation",
        "scenes": [s[0] for s in scenes],
        "seeds": list(cfg.validation_seeds),
        "candidates": evidence,
        "rule": "the candidate with the largest mean over the bases of the validation HDScore",
        "frozen_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    write_text(path, json.dumps(result, indent=1))
    return result


def reproduce(
    out: Path,
    cfg: ReproduceConfig,
    benchmark_scenes: list[tuple[str, str, str]],
    say: Callable[[str], None] | None = None,
    progress=None,
) -> dict:
    """Data -> models -> selection on validation -> benchmark; returns {"selection", "report"}."""
    from mpa.evaluation.benchmark import run_benchmark
    from mpa.storage.atomic import write_text
    from mpa.storage.outputs import claim_output

    say = say or (lambda _msg: None)
    out = claim_output(Path(out), "mpa reproduce", legacy=("reproduce.json",))
    if any(s[2] == "validation" for s in benchmark_scenes):
        raise InputError("the benchmark's scenes must not include the validation split")
    write_text(out / "reproduce.json", json.dumps(asdict(cfg), indent=1, default=list))
    data = generate_data(out, cfg, say)
    models = train_models(out, cfg, data, say)
    selection = select(out, cfg, models, say)
    say(f"selection frozen: mpa:BASE{selection['chosen']}; the benchmark")
    bench = replace(cfg.benchmark, models=(str(models),), selection=selection["chosen"])
    report = run_benchmark(out / "benchmark", benchmark_scenes, bench, progress=progress, say=say)
    return {"selection": selection, "report": report}
