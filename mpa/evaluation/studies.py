"""Scaling studies of the paper: counterfactual rollout steps T (Figure 7), adapter modes N
(Figure 8), inference samples K, and guidance variants. Each study prepares what its points
need (data and checkpoints under ``STUDY/models``), evaluates one MPA agent per point through
`mpa.evaluation.run.evaluate` (resumable), and writes ``study.json`` and ``study.png``.

    STUDY/
      data/T{T}/                  counterfactual data per rollout horizon (steps study)
      models/adapter-BASE-T{T}, value-T{T}, adapter-BASE-N{N}   (-eN: training seed N)
      eval/                       an ordinary results folder (tables, summary.json, episodes)
      settings.json               what the data and checkpoints depend on (a resumed study must match)
      study.json, study.png       HDScore (and RC / NC) per point and split: mean and 95 % CI over
                                  scenes, each training seed's mean, the point minus the first (paired)

Inside ``mpa benchmark`` and ``mpa reproduce`` a study measures the run's method: every point's
agent is the validated variant (``variant``) with the run's checkpoints (``models``), the steps
and modes points train their adapters with the run's a* weights on data with its braking check,
and each point runs once per training seed (``+train_seed=N``), pooled into one point.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from mpa.counterfactual.returns import TAIL_COUNTS, check_tail_counts
from mpa.errors import InputError
from mpa.sim.rewards import PrincipleWeights, check_weights


@dataclass(frozen=True)
class Study:
    name: str
    title: str
    x_label: str
    values: tuple
    quick_values: tuple


STUDIES = {
    "steps": Study("steps", "Counterfactual rollout steps T (Figure 7)", "rollout steps T", (1, 3, 5, 8, 12), (1, 5)),
    "modes": Study("modes", "Adapter modes N (Figure 8)", "adapter modes N", (1, 2, 4, 8), (1, 4)),
    "samples": Study("samples", "Inference samples K", "samples K", (1, 5, 10, 20, 40), (1, 20)),
    "guidance": Study(
        "guidance", "Guidance variants", "guidance", ("none", "Q-argmax", "gradient+argmax"), ("none", "Q-argmax")
    ),
}
GUIDANCE_SCALE = 0.3


def agent_for(study: str, base: str, v, variant: str = "", train_seed: int = 0) -> str:
    """The MPA agent name of one study point (checkpoints named as `prepare` writes them): the
    MPA options ``variant`` with the point's after them (a later option wins), for training seed
    ``train_seed`` (``+train_seed=N``: the checkpoints' -eN members)."""
    if study == "steps":
        point = f"+adapter=adapter-{base}-T{v}+value=value-T{v}"
    elif study == "modes":
        point = f"+adapter=adapter-{base}-N{v}"
    elif study == "samples":
        point = f"+k={v}"
    elif study == "guidance":
        point = {"none": "+no-q", "Q-argmax": "", "gradient+argmax": f"+guide={GUIDANCE_SCALE}"}[v]
        variant = single_q(variant)
    else:
        raise InputError(f"unknown study {study!r}; known: {', '.join(STUDIES)}")
    return f"mpa:{base}{variant}{point}" + (f"+train_seed={train_seed}" if train_seed else "")


def single_q(variant: str) -> str:
    """MPA options without an ensemble (``ensemble=N``, ``pessimism=P``): gradient guidance
    steers by one Q model, so every point of the guidance study ranks with the variant's first
    Q member alone, and the points differ by the guidance only."""
    kept = [o for o in variant.split("+")[1:] if not o.startswith(("ensemble=", "pessimism="))]
    return "".join(f"+{o}" for o in kept)


@dataclass(frozen=True)
class StudyConfig:
    base: str = "ltf"
    seed: int = 0
    values: tuple | None = None  # None: the study's values (or its quick ones)
    quick: bool = False
    data: tuple[str, ...] = ()  # modes study: counterfactual data (default: generated, T=5)
    train_scenes: int = 0  # steps / modes data: at most this many train scenes (0: all)
    scene_dirs: tuple[str, ...] = ()  # scenes to generate data from instead of the train split
    adapter_epochs: int = 60
    value_epochs: int = 4
    beams: int = 2
    frame_stride: int = 16
    steps_depth: int = 2  # steps study: beam levels, fixed so that only T varies (0: T)
    steps_frame_stride: int = 8  # steps study: more start frames, as the shallow tree stores fewer states
    workers: int = 1
    variant: str = ""  # the MPA options every point's agent starts from (a run's validated selection)
    models: tuple[str, ...] = ()  # checkpoint folders searched after the study's own (a run's models)
    weights: tuple[float, float, float, float] = PrincipleWeights.default_tuple()  # a* of the study's adapters
    tail: int = 0  # braking-check steps of the study's new data (mpa.counterfactual.returns)
    tail_counts: str = TAIL_COUNTS[0]
    training_seeds: tuple[int, ...] = (0,)  # each point trained (steps, modes) and run once per seed
    # a committed results folder (mpa.evaluation.run_state): the checkpoints and episodes an
    # earlier session committed for this study count as made
    committed: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "weights", check_weights(self.weights, "study weights"))
        check_tail_counts(self.tail_counts, "study tail_counts")
        if self.variant and not self.variant.startswith("+"):
            raise InputError(f"study variant holds MPA options such as '+paper', not {self.variant!r}")
        from mpa.method.options import check_train_seeds

        check_train_seeds(self.training_seeds, "study training seeds")
        if self.tail < 0:
            raise InputError(f"study tail must be >= 0, not {self.tail}")


# what a study's data and checkpoints depend on: a study goes on only with the same ones
FROZEN_STUDY_SETTINGS = (
    "base",
    "seed",
    "data",
    "train_scenes",
    "scene_dirs",
    "adapter_epochs",
    "value_epochs",
    "beams",
    "frame_stride",
    "steps_depth",
    "steps_frame_stride",
    "weights",
    "tail",
    "tail_counts",
)


def check_study_settings(root: Path, cfg: StudyConfig) -> None:
    """Record the study's frozen settings in ROOT/settings.json, or refuse to go on with others
    (finished data and checkpoints would silently mix with new ones). A study folder of before
    the record counts as made with the defaults of the settings it lacks."""
    from mpa.storage.atomic import write_text
    from mpa.storage.jsonfile import read_json

    path = root / "settings.json"
    current = {k: v for k, v in json.loads(json.dumps(asdict(cfg), default=list)).items() if k in FROZEN_STUDY_SETTINGS}
    if path.is_file():
        old = read_json(path, "study settings", kind=dict)
        for key, now in current.items():
            if key in old and old[key] != now:
                raise InputError(f"{path}: field {key!r}: this study was made with {old[key]!r}, not {now!r}")
    write_text(path, json.dumps(current, indent=1))


def quick_training(cfg: StudyConfig) -> StudyConfig:
    """The short training of ``--quick`` runs (one place for `mpa study` and `mpa benchmark`)."""
    return replace(cfg, adapter_epochs=min(cfg.adapter_epochs, 10), value_epochs=1)


def study_values(study: Study, cfg: StudyConfig) -> tuple:
    vals = cfg.values or (study.quick_values if cfg.quick else study.values)
    if study.name in ("steps", "modes", "samples"):
        bad = [v for v in vals if not str(v).isdigit() or int(v) < 1]
        if bad:
            raise InputError(f"study {study.name!r} takes positive integers, not {bad}")
        return tuple(int(v) for v in vals)
    unknown = [v for v in vals if v not in study.values]
    if unknown:
        raise InputError(f"study {study.name!r}: unknown points {unknown}; known: {', '.join(study.values)}")
    return tuple(vals)


def train_scene_dirs(limit: int, split: str = "train") -> list[Path]:
    """At most ``limit`` scenes of a training split of the catalog, spread evenly (0: all)."""
    from mpa.scene.catalog import list_scenes

    rows = [e for e in list_scenes() if e["split"] == split]
    if not rows:
        raise InputError(f"no {split} scenes: run `mpa scenes build --seed 0`")
    if limit and len(rows) > limit:
        rows = [rows[round(i * (len(rows) - 1) / max(limit - 1, 1))] for i in range(limit)]
    return [Path(e["path"]) for e in rows]


def _generate(out: Path, base: str, horizon: int, cfg: StudyConfig, progress, depth: int = 0, stride: int = 0) -> Path:
    from mpa.counterfactual.generate import GenerateConfig, generate
    from mpa.registry import make_agent

    gcfg = GenerateConfig(
        base=base,
        horizon=horizon,
        beams=cfg.beams,
        depth=min(depth, horizon),
        frame_stride=stride or cfg.frame_stride,
        seed=cfg.seed,
        tail=cfg.tail,
        tail_counts=cfg.tail_counts,
    )
    if not (out / "manifest.json").is_file():
        dirs = [Path(p) for p in cfg.scene_dirs] or train_scene_dirs(cfg.train_scenes)
        generate(dirs, out, gcfg, workers=cfg.workers, progress=progress, make_agent=make_agent)
    return out


def _point_data(study: str, root: Path, cfg: StudyConfig, v, say: Callable[[str], None]) -> list[Path]:
    """The counterfactual data a point's checkpoints train on (generated where missing; data
    generated again is compared with the committed fingerprint of the one earlier sessions'
    checkpoints trained on, ``mpa.evaluation.run_state``)."""
    if study == "modes" and cfg.data:
        return [Path(d) for d in cfg.data]
    folder = root / "data" / (f"T{v}" if study == "steps" else "T5")
    fresh = not (folder / "manifest.json").is_file()
    if study == "steps":
        say(f"T={v}: counterfactual data")
        _generate(folder, cfg.base, v, cfg, None, cfg.steps_depth, cfg.steps_frame_stride)
    else:
        _generate(folder, cfg.base, 5, cfg, None)
    if fresh and cfg.committed:
        from mpa.evaluation.run_state import check_regenerated, study_committed

        committed_models, _ = study_committed(Path(cfg.committed), study)
        check_regenerated(root, Path(cfg.committed), folder, say, fingerprints=committed_models.parent / "data")
    return [folder]


def point_checkpoints(study: str, base: str, v, variant: str, training_seeds: tuple[int, ...]) -> list[tuple[str, int]]:
    """(folder, member index) of every checkpoint the study trains for point ``v``: those its
    agents load (one per training seed; with an ensemble ``variant``, all of the point's Q
    members), each seed's Q model before its adapter. Member N trains with seed + N, as `mpa reproduce` trains its."""
    from mpa.method.options import MPAConfig

    found: dict[str, int] = {}
    for n in training_seeds:
        agent = MPAConfig.parse(agent_for(study, base, v, variant, n))
        if study == "steps":
            own = agent.value_folders
            for i, folder in enumerate(own):
                found.setdefault(folder, i if len(own) > 1 else n)
        if study in ("steps", "modes"):
            found.setdefault(agent.adapter_folder, n)
    return sorted(found.items(), key=lambda item: (item[1], not item[0].startswith("value-")))


def prepare(study: str, root: Path, cfg: StudyConfig, progress: Callable[[str], None] | None = None) -> tuple:
    """Data and checkpoints of the study's points (skipping finished ones: a point whose
    checkpoints all exist needs no data); returns the model folders to search."""
    from mpa.method.adapter import AdapterConfig
    from mpa.method.diffusion import DiffusionConfig
    from mpa.method.train import train_adapter, train_value
    from mpa.training import TrainConfig
    from mpa.training.state import state_file

    s = STUDIES[study]
    models = root / "models"
    if study in ("samples", "guidance"):
        return tuple(cfg.models)
    say = progress or (lambda _msg: None)
    for v in study_values(s, cfg):
        todo = [  # seed cfg.seed + n, as `mpa reproduce` trains its members
            (n, models / folder)
            for folder, n in point_checkpoints(study, cfg.base, v, cfg.variant, cfg.training_seeds)
            if not (models / folder / "config.json").is_file()
        ]
        if not todo:
            continue
        data = _point_data(study, root, cfg, v, say)
        for n, out in todo:
            tag = f"{s.x_label} {v}" + (f", training seed {n}" if n else "")
            if out.name.startswith("value-"):
                say(f"{tag}: Q model")
                vcfg = TrainConfig(
                    epochs=cfg.value_epochs, batch_size=256, lr=1e-3, seed=cfg.seed + n, max_minutes=None
                )
                train_value(data, out, vcfg, collision_weight=10.0, device="cpu", resume=state_file(out))
                continue
            say(f"{tag}: adapter")
            a = None
            if study == "modes":
                from mpa.policies.agent import policy_assets
                from mpa.policies.models import load_policy

                pol = load_policy(policy_assets() / cfg.base, device="cpu")
                a = AdapterConfig(base=pol.cfg.name, latent_dim=pol.cfg.latent_dim, diffusion=DiffusionConfig(modes=v))
            acfg = TrainConfig(epochs=cfg.adapter_epochs, batch_size=64, lr=1e-3, seed=cfg.seed + n, max_minutes=None)
            train_adapter(
                cfg.base, data, out, acfg, adapter_cfg=a, weights=cfg.weights, device="cpu", resume=state_file(out)
            )
    return (models, *cfg.models)


def collect(study: str, base: str, values: tuple, summary: dict, variant: str = "", rows=None) -> dict:
    """{split: {metric: {"mean", "low", "high", "per_training_seed"[, "vs_first"]}}}, each a list
    over the points, from an eval summary (whose rows pool a point's training seeds): the mean
    over scenes and its 95 % bootstrap interval over scenes, each training seed's mean, and with
    the episodes (``rows``) the point minus the first point, paired over scenes ({"mean",
    "low", "high"} each). A study of one episode seed has no spread over seeds to show: the
    scenes are what a new draw would change."""
    from mpa.evaluation.tables import paired_difference

    def finite(x):  # study.json stays JSON: an interval of one scene is null, not NaN
        return float(x) if np.isfinite(x) else None

    agents = [agent_for(study, base, v, variant) for v in values]
    out: dict = {}
    for agent in agents:
        for split, e in summary.get(agent, {}).items():
            for m in ("hdscore", "rc", "nc"):
                fields = {"mean": [], "low": [], "high": [], "per_training_seed": []}
                d = out.setdefault(split, {}).setdefault(m, fields)
                low, high = e[m].get("ci", (float("nan"), float("nan")))
                d["mean"].append(e[m]["mean"])
                d["low"].append(finite(low))
                d["high"].append(finite(high))
                d["per_training_seed"].append(e[m].get("per_training_seed", [e[m]["mean"]]))
                if rows is not None:
                    diff = paired_difference(rows, agent, agents[0], split, m)
                    d.setdefault("vs_first", []).append({k: finite(diff[k]) for k in ("mean", "low", "high")})
    return out


def plot(study: Study, values: tuple, table: dict, base: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mpa.storage.atomic import atomic_path

    splits = sorted(table)
    fig, axes = plt.subplots(1, max(len(splits), 1), figsize=(4.6 * max(len(splits), 1), 3.6), squeeze=False)
    numeric = all(isinstance(v, int) for v in values)
    xs = np.asarray(values, float) if numeric else np.arange(len(values))
    for ax, split in zip(axes[0], splits):
        for m, style in (("hdscore", "o-"), ("rc", "s--"), ("nc", "^:")):
            d = table[split][m]
            if len(d["mean"]) != len(values):
                continue
            label = m.upper() if m != "hdscore" else "HDScore"
            mean = np.asarray(d["mean"], float)
            low, high = (np.array([np.nan if x is None else x for x in d[k]], float) for k in ("low", "high"))
            spread = np.abs(np.stack([mean - low, high - mean]))
            ax.errorbar(xs, mean, yerr=np.nan_to_num(spread), fmt=style, capsize=3, label=label)
        ax.set_title(f"mpa:{base}, {split.replace('_', ' ')}")
        ax.set_xlabel(study.x_label)
        ax.set_xticks(xs)
        ax.set_xticklabels([str(v) for v in values])
        if numeric and max(values) / max(min(values), 1) > 8:
            ax.set_xscale("log")
            ax.set_xticks(xs)
            ax.set_xticklabels([str(v) for v in values])
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("score (x100): mean, 95 % CI over scenes")
    axes[0][0].legend(fontsize=8)
    fig.suptitle(study.title)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


def run_study(
    study: str,
    root: Path,
    cfg: StudyConfig,
    scenes: list[tuple[str, str, str]],
    seeds: list[int],
    max_steps: int = 200,
    progress=None,
    say: Callable[[str], None] | None = None,
    count: Callable[[int, int], None] | None = None,
) -> dict:
    from mpa.evaluation.run import evaluate
    from mpa.storage.outputs import claim_output

    if study not in STUDIES:
        raise InputError(f"unknown study {study!r}; known: {', '.join(STUDIES)}")
    s = STUDIES[study]
    values = study_values(s, cfg)

    root = claim_output(Path(root), "mpa study", legacy=("study.json", "eval"))
    episodes = None  # the committed episodes CSV of this study
    if cfg.committed:  # an earlier session's checkpoints and episodes of this study
        from mpa.evaluation.run_state import restore_study

        episodes = restore_study(root, Path(cfg.committed), study, say or (lambda _msg: None))
    check_study_settings(root, cfg)
    models = prepare(study, root, cfg, say)
    agents = [agent_for(study, cfg.base, v, cfg.variant, n) for v in values for n in cfg.training_seeds]
    rows = evaluate(
        agents,
        scenes,
        seeds,
        root / "eval",
        cfg.workers,
        None,
        max_steps,
        progress,
        models,
        committed=episodes,
        say=say,
        count=count,
    )
    spec = {
        "study": study,
        "title": s.title,
        "base": cfg.base,
        "x_label": s.x_label,
        "values": list(values),
        "agents": agents,
        "variant": cfg.variant,
        "training_seeds": list(cfg.training_seeds),
        "seeds": list(seeds),
        "scenes": [sc[0] for sc in scenes],
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in cfg.__dict__.items()},
    }
    return finish_study(root, spec, rows)


def finish_study(root: Path, spec: dict, rows: list[dict]) -> dict:
    """ROOT/eval's tables, ROOT/study.json and ROOT/study.png from the study's episodes
    (``rows``); ``spec``: study.json's fields but "splits". The last step of :func:`run_study`,
    and of a rebuild from committed episodes (``bench.results_report --rebuild``)."""
    from mpa.evaluation.tables import write_tables
    from mpa.storage.atomic import write_text

    summary = write_tables(root / "eval", rows, spec["agents"])
    values = tuple(spec["values"])
    table = collect(spec["study"], spec["base"], values, summary, spec["variant"], rows)
    result = {**spec, "splits": table}
    write_text(root / "study.json", json.dumps(result, indent=1))
    plot(STUDIES[spec["study"]], values, table, spec["base"], root / "study.png")
    return result


def markdown(result: dict) -> str:
    """One table per split, the points as columns: HDScore (mean over scenes [95 % interval over
    scenes]), each training seed's mean, and the point minus the first point, paired over scenes."""

    def interval(mean, low, high, sign=""):
        if mean is None:
            return "-"
        text = f"{mean:{sign}.1f}"
        return text if low is None or high is None else f"{text} [{low:{sign}.1f}, {high:{sign}.1f}]"

    lines = []
    seeds, trained = len(result["seeds"]), len(result.get("training_seeds", [0]))
    for split, t in sorted(result["splits"].items()):
        d = t["hdscore"]
        scenes = f"{len(result['scenes'])} scenes of the study" if "scenes" in result else "the study's scenes"
        lines += [
            f"**{split.replace('_', ' ')}** (HDScore; {scenes}, {seeds} episode seed(s), {trained} training seed(s))",
            "",
        ]
        lines.append(f"| {result['x_label']} | " + " | ".join(str(v) for v in result["values"]) + " |")
        lines.append("|---" * (len(result["values"]) + 1) + "|")
        cells = [interval(m, lo, hi) for m, lo, hi in zip(d["mean"], d["low"], d["high"])]
        lines.append("| HDScore [95 % CI] | " + " | ".join(cells) + " |")
        if trained > 1:
            cells = [" / ".join(f"{x:.1f}" for x in per) for per in d["per_training_seed"]]
            lines.append("| per training seed | " + " | ".join(cells) + " |")
        if "vs_first" in d:
            cells = ["-"] + [interval(x["mean"], x["low"], x["high"], "+") for x in d["vs_first"][1:]]
            lines.append(f"| minus {result['values'][0]}, paired | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)
