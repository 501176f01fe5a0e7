"""``mpa reproduce``: every model and every table from today's code, in one resumable run.

    OUT/
      data/BASE/            counterfactual data of each base policy on the training scenes
                            (nominal ``train`` scenes and adversarial ``train_adversarial`` ones)
      models/adapter-BASE/  the residual adapter of each base
      models/value/         the Q model, on the data of every base (value-e1, ...: ensemble members)
      models/epochs-E/BASELINE/  ad-mlp-cf, bc-safe, diffusion on the same data: each trained for
                            the budget (``baseline_epochs``, E), snapshots after fewer epochs
      models/BASELINE/      the snapshot the validation chose (``select_baselines``)
      data/onpolicy-BASE/   on-policy data (DAgger): mpa:BASE+paper with the models above drives
                            the training scenes; the candidates it ranks, scored by the simulator
      models/value-dagger/  the Q model on both kinds of data (value-dagger-e1, ...: members)
      data/onpolicyR-BASE/  with --onpolicy-rounds: round R (2, 3, ...) driven with round R-1's
      models/value-daggerR/ Q model, and the Q model on the expert data and rounds 1..R
      models/value-final/   the final Q models: from scratch on the expert data and every round,
                            on whole states with the within-state loss (value-final-e1, ...)
      data/expert/          with --perception: the expert dataset of the training scenes (cameras,
      models/perception/    true BEV rasters) and the geometric BEV perception trained on it
      models/value-bev/     Q models that read the scene through that perception, trained on the
      models/value-bev-final/  data and in the two stages value-dagger-R and value-final were;
      models/value-twin[-final]/  the same with LTF's encoder (the encoder's effect alone)
      validation/           the selection candidates on the validation split (an eval folder)
      selection.json        the choice (the MPA options of the validated row) and its evidence
      validation-baselines/ the baselines' snapshots on the validation split; baseline_selection.json
                            the epochs chosen for each baseline and the evidence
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

from mpa.counterfactual.returns import TAIL_COUNTS, check_tail_counts
from mpa.errors import InputError
from mpa.evaluation.benchmark import BenchmarkConfig
from mpa.registry import BASE_POLICIES, BASELINES
from mpa.sim.rewards import PrincipleWeights, check_weights

# the MPA variants the validation chooses between (options appended to mpa:BASE): the code's
# default (no progress term, margin 1), the paper's configuration, and other margins
SELECTION_CANDIDATES = ("", "+paper", "+margin=0", "+margin=3")
SELECTION_METRIC = "hdscore"
STEPS = ("data", "models", "onpolicy", "selection", "benchmark")  # the run's steps, in order (``until``)
DAGGER_VALUE = "value-dagger"  # the Q model trained on the expert and the on-policy data
FINAL_VALUE = "value-final"  # the Q model on all of the run's data with the within-state loss
# with --perception: the geometric BEV perception and the Q models that read the scene through it
PERCEPTION = "perception"
BEV_VALUE = "value-bev"  # on the data of the last round's Q models, as they were trained
BEV_FINAL_VALUE = "value-bev-final"  # then as the final Q models (whole states, within-state loss)
# their twins with LTF's encoder, trained the same way on the same (this machine's) data: what
# separates the encoder's effect from that of data generated again (docs/method.md)
TWIN_VALUE, TWIN_FINAL_VALUE = "value-twin", "value-twin-final"
# with --fallback-round: the final Q models fine-tuned on a round driven by the paper's
# configuration with the braking check's stop among its candidates (+fallback), the states where
# the stop is the way out (docs/method.md, "Candidates that can stop")
FALLBACK_VALUE = "value-final-fb"
FALLBACK_DRIVER = f"+paper+value={FINAL_VALUE}+fallback"
# (first stage, second stage, encoder folder under models: "" is LTF's) of the --perception Q models
PERCEPTION_FAMILIES = ((BEV_VALUE, BEV_FINAL_VALUE, PERCEPTION), (TWIN_VALUE, TWIN_FINAL_VALUE, ""))
MAX_ONPOLICY_ROUNDS = 8


def dagger_value(round_: int) -> str:
    """The Q model of on-policy round ``round_`` (1, 2, ...): value-dagger, value-dagger2, ..."""
    return DAGGER_VALUE if round_ == 1 else f"{DAGGER_VALUE}{round_}"


def onpolicy_folder(round_: int, base: str) -> str:
    """The data folder (under OUT/data) of on-policy round ``round_`` of ``base``."""
    return f"onpolicy-{base}" if round_ == 1 else f"onpolicy{round_}-{base}"


@dataclass(frozen=True)
class ReproduceConfig:
    bases: tuple[str, ...] = BASE_POLICIES
    baselines: tuple[str, ...] = BASELINES
    train_scenes: int = 30  # training-split scenes whose counterfactual data trains every model
    train_adversarial_scenes: int = 20  # train_adversarial scenes added to them (0: none)
    train_scene_dirs: tuple[str, ...] = ()  # these scene folders instead (tests, small runs)
    horizon: int = 5
    tail: int = 0  # braking-check steps of every return (mpa.counterfactual.returns; 0: T-step returns alone)
    tail_counts: str = TAIL_COUNTS[0]  # what makes the check's fallback collide (mpa.counterfactual.returns)
    # the principle weights (route, dist, collision, speed) of a* (the adapters' and the policy
    # baselines' target) and of the paper configuration's selection: one knob, as the paper has it
    weights: tuple[float, float, float, float] = PrincipleWeights.default_tuple()
    beams: int = 2
    frame_stride: int = 16
    adapter_epochs: int = 60
    value_epochs: int = 8
    value_collision_weight: float = 10.0
    # every MPA model trained with seeds seed, seed+1, ...: value, value-e1, ... (the Q ensemble's
    # members) and adapter-BASE, adapter-BASE-e1, ...; the main table's MPA rows use each pair
    # (mpa:BASE+train_seed=N) so their intervals hold the spread between trainings
    members: int = 3
    # the baselines' training budget, in epochs: about the minutes of MPA's per training seed (an
    # adapter and its three Q models, docs/benchmarks.md) for bc-safe and diffusion; the
    # validation chooses among the budget and the snapshots after fewer epochs
    baseline_epochs: int = 70
    baseline_snapshots: tuple[int, ...] = (20, 40)
    onpolicy: bool = True  # a round of on-policy data and the Q models trained on it (value-dagger)
    # the options of the MPA agent that drives the on-policy rounds (mpa:BASE+...; "": the default
    # variant): one for every round, or one per round, the last driving the rounds after it
    onpolicy_agent: tuple[str, ...] = ("+paper",)
    # DAgger rounds: round R >= 2 is driven by that agent with round R-1's Q model, whose
    # successor learns on the expert data and on every round's states so far
    onpolicy_rounds: int = 1
    onpolicy_stride: int = 4  # a state every this many steps of its drive
    # the final Q models (value-final, -e1, ...; with on-policy rounds): the last round's Q
    # models (the same training seed each) trained on, on the expert data and every round's, for
    # final_value_epochs more epochs at final_value_lr, on whole states with this weight on the
    # loss of the differences within a state (QModel.grouped_losses). The configuration measured
    # on validation states (docs/method.md); weight 0: no final Q models
    final_value_within_state_weight: float = 4.0
    final_value_epochs: int = 6
    final_value_lr: float = 5e-4
    # a second family of Q models whose frozen scene encoder is the geometric BEV perception
    # (mpa.policies.perception, trained here on the expert data of the training scenes) instead
    # of LTF's, trained on the same data with the same two stages as value-dagger-R and
    # value-final: only the scene input differs (docs/method.md, "What the Q model sees")
    perception: bool = False
    perception_epochs: int = 15
    # after the final Q models: one more on-policy round of each base driven by FALLBACK_DRIVER
    # (data/onpolicy-fallback-BASE) and value-final-fb, -e1, ..., each final member fine-tuned on
    # its data and those rounds for fallback_value_epochs at final_value_lr (whole states)
    fallback_round: bool = False
    fallback_value_epochs: int = 2
    selection_candidates: tuple[str, ...] = SELECTION_CANDIDATES
    validation_seeds: tuple[int, ...] = (0,)
    validation_limit: int = 0  # at most this many validation scenes (0: all)
    validation_scenes: tuple[tuple[str, str, str], ...] = ()  # (id, path, split) instead of the split
    max_steps: int = 200
    benchmark: BenchmarkConfig = field(default_factory=BenchmarkConfig)
    workers: int = 1
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "weights", check_weights(self.weights, "reproduce weights"))
        unknown = [b for b in self.bases if b not in BASE_POLICIES]
        if unknown:
            raise InputError(f"unknown base policies {unknown}; known: {', '.join(BASE_POLICIES)}")
        unknown = [b for b in self.baselines if b not in BASELINES]
        if unknown:
            raise InputError(f"unknown baselines {unknown}; known: {', '.join(BASELINES)}")
        if not self.selection_candidates:
            raise InputError("the selection needs at least one candidate")
        check_tail_counts(self.tail_counts, "tail_counts (--tail-counts)")
        snaps = tuple(sorted(set(self.baseline_snapshots)))
        if any(not 1 <= e < self.baseline_epochs for e in snaps):
            raise InputError(
                f"baseline_snapshots {list(snaps)}: each must be 1..{self.baseline_epochs - 1} "
                f"(fewer than baseline_epochs, {self.baseline_epochs})"
            )
        object.__setattr__(self, "baseline_snapshots", snaps)
        if self.members < 1:
            raise InputError(f"members (training seeds) must be >= 1, not {self.members}")
        w = self.final_value_within_state_weight
        if not (isinstance(w, (int, float)) and 0 <= w < float("inf")):
            raise InputError(f"final_value_within_state_weight must be a finite number >= 0, not {w!r}")
        if self.final_value_epochs < 1 or not 0 < self.final_value_lr < float("inf"):
            raise InputError(
                f"final_value_epochs must be >= 1 and final_value_lr a positive number, not "
                f"{self.final_value_epochs!r} / {self.final_value_lr!r}"
            )
        if self.perception and not has_final_values(self):
            raise InputError("perception: its Q models follow the final ones (on-policy rounds and final Q models)")
        if self.fallback_round and not has_final_values(self):
            raise InputError(
                "fallback_round: its round drives with the final Q models (on-policy rounds, final Q models)"
            )
        if self.fallback_value_epochs < 1:
            raise InputError(f"fallback_value_epochs must be >= 1, not {self.fallback_value_epochs}")
        if self.perception_epochs < 1:
            raise InputError(f"perception_epochs must be >= 1, not {self.perception_epochs}")
        if self.onpolicy_stride < 1:
            raise InputError(f"onpolicy_stride must be >= 1, not {self.onpolicy_stride}")
        if not 1 <= self.onpolicy_rounds <= MAX_ONPOLICY_ROUNDS:
            raise InputError(f"onpolicy_rounds must be 1..{MAX_ONPOLICY_ROUNDS}, not {self.onpolicy_rounds}")
        agents = _as_drivers(self.onpolicy_agent)
        object.__setattr__(self, "onpolicy_agent", agents)
        if not agents or len(agents) > self.onpolicy_rounds:
            raise InputError(
                f"onpolicy_agent: {len(agents)} drivers for {self.onpolicy_rounds} on-policy rounds; give one for "
                "every round or one per round"
            )
        for r, options in enumerate(agents, start=1):
            if options and not options.startswith("+"):
                raise InputError(f"onpolicy_agent holds MPA options such as '+paper', not {options!r}")
            drives_later = r > 1 or (r == len(agents) and self.onpolicy_rounds > 1)
            if "+value=" in options and drives_later:
                raise InputError(
                    f"onpolicy_agent {options!r} names a Q model: rounds after the first drive with the "
                    "previous round's"
                )

    def round_driver(self, round_: int) -> str:
        """The MPA options that drive on-policy round ``round_`` (1, 2, ...)."""
        return _round_driver(self.onpolicy_agent, round_)


def _as_drivers(value) -> tuple[str, ...]:
    """The per-round drivers as a tuple (a run file of before per-round drivers holds one string)."""
    return (value,) if isinstance(value, str) else tuple(value)


def _round_driver(agents, round_: int) -> str:
    agents = _as_drivers(agents)
    return agents[min(round_, len(agents)) - 1]


def quick_config(seed: int = 0, workers: int = 1, **overrides) -> ReproduceConfig:
    """The whole pipeline, small: 2 training scenes, short rollouts, 1-2 epochs, short episodes."""
    bench = BenchmarkConfig(
        seeds=(seed,), quick=True, max_steps=5, workers=workers, parts=("main",), seed=seed, ablation_limit=1
    )
    cfg = ReproduceConfig(
        train_scenes=2,
        train_adversarial_scenes=0,
        horizon=2,
        beams=1,
        frame_stride=40,
        adapter_epochs=1,
        value_epochs=1,
        final_value_epochs=1,
        perception_epochs=1,
        onpolicy_stride=40,
        members=2,
        baseline_epochs=2,
        baseline_snapshots=(1,),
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

    dirs = train_scene_dirs(cfg.train_scenes)
    if cfg.train_adversarial_scenes:
        dirs += train_scene_dirs(cfg.train_adversarial_scenes, split="train_adversarial")
    return dirs


def run_models(cfg: ReproduceConfig) -> list[str]:
    """Every checkpoint the run trains."""
    names = [n for b in cfg.bases for n in adapter_names(cfg, b)] + value_names(cfg) + list(cfg.baselines)
    for r in range(1, cfg.onpolicy_rounds + 1) if cfg.onpolicy else ():
        names += value_names(cfg, dagger_value(r))
    if has_final_values(cfg):
        names += value_names(cfg, FINAL_VALUE)
    if cfg.fallback_round:
        names += value_names(cfg, FALLBACK_VALUE)
    if cfg.perception:
        names += [PERCEPTION]
        for first, final, _ in PERCEPTION_FAMILIES:
            names += value_names(cfg, first) + value_names(cfg, final)
    return names


def has_final_values(cfg: ReproduceConfig) -> bool:
    """Whether the run trains the final Q models (after its on-policy rounds)."""
    return bool(cfg.onpolicy and cfg.final_value_within_state_weight)


def _untrained(models: Path, names: list[str]) -> list[str]:
    """The names among ``names`` without a finished checkpoint in ``models`` (one with its config)."""
    return [n for n in names if not (models / n / "config.json").is_file()]


def _missing_models(out: Path, cfg: ReproduceConfig) -> list[str]:
    """The run's checkpoints still to train (a baseline trained for its budget, not chosen yet, counts as trained)."""
    models = out / "models"
    budget_trained = {n for n in cfg.baselines if not _untrained(models / epochs_folder(cfg, name=n), [n])}
    return [n for n in _untrained(models, run_models(cfg)) if n not in budget_trained]


# (epochs, snapshots) of a baseline that does not train for the run's budget: the -anchored rows
# imitate mostly their own plans and drift from them within epochs (docs/results.md: bc-safe
# with this target scored 70.9 on validation after 1 epoch, 65.9 after 3), so their validation
# chooses among 1, 3 and 10 epochs (never more than the run's budget: a --quick run's is 2)
BASELINE_SCHEDULES = {"ad-mlp-cf-anchored": (10, (1, 3)), "bc-safe-anchored": (10, (1, 3))}


def baseline_schedule(cfg: ReproduceConfig, name: str) -> tuple[int, tuple[int, ...]]:
    """The epochs a baseline trains for and the snapshots saved on the way."""
    if name not in BASELINE_SCHEDULES:
        return cfg.baseline_epochs, cfg.baseline_snapshots
    epochs, snapshots = BASELINE_SCHEDULES[name]
    epochs = min(epochs, cfg.baseline_epochs)
    return epochs, tuple(e for e in snapshots if e < epochs)


def epochs_folder(cfg: ReproduceConfig, epochs: int | None = None, name: str | None = None) -> str:
    """The models subfolder of the baselines after ``epochs`` (default: the budget of ``name``,
    else the run's) epochs."""
    budget = baseline_schedule(cfg, name)[0] if name else cfg.baseline_epochs
    return f"epochs-{budget if epochs is None else epochs}"


def baseline_epochs_choices(cfg: ReproduceConfig, name: str | None = None) -> tuple[int, ...]:
    """The epochs the validation chooses a baseline's checkpoint among (the snapshots, then the budget)."""
    epochs, snapshots = baseline_schedule(cfg, name) if name else (cfg.baseline_epochs, cfg.baseline_snapshots)
    return (*snapshots, epochs)


def generate_data(out: Path, cfg: ReproduceConfig, say: Callable[[str], None]) -> dict[str, Path]:
    """OUT/data/BASE for every base whose data a missing model needs (finished shards are skipped
    by the generator; with every model in place, as after ``bench.ship_models --to``, none)."""
    from mpa.counterfactual.generate import GenerateConfig, generate
    from mpa.registry import make_agent

    missing = _missing_models(out, cfg)
    shared = any(not n.startswith("adapter-") for n in missing)  # Q models, baselines: on every base
    data = {}
    for base in cfg.bases:
        folder = out / "data" / base
        data[base] = folder
        if not (shared or set(adapter_names(cfg, base)) & set(missing)):
            continue
        if not (folder / "manifest.json").is_file():
            dirs = _scene_dirs(cfg)
            say(f"counterfactual data of {base} ({len(dirs)} scenes)")
            gcfg = GenerateConfig(
                base=base,
                horizon=cfg.horizon,
                beams=cfg.beams,
                frame_stride=cfg.frame_stride,
                seed=cfg.seed,
                tail=cfg.tail,
                tail_counts=cfg.tail_counts,
            )
            generate(dirs, folder, gcfg, workers=cfg.workers, make_agent=make_agent, progress=_counter(say, base, dirs))
            _compare_committed(out, cfg, folder, say)
    return data


def _compare_committed(out: Path, cfg: ReproduceConfig, folder: Path, say: Callable[[str], None]) -> None:
    """A dataset generated again: the same as the one the committed models trained on?"""
    if cfg.benchmark.committed:
        from mpa.evaluation.run_state import check_regenerated

        check_regenerated(out, Path(cfg.benchmark.committed), folder, say)


def _counter(say: Callable[[str], None], what: str, dirs: list) -> Callable[[], None]:
    """A progress callback that says how many of the scenes are done."""
    done = [0]

    def tick() -> None:
        done[0] += 1
        say(f"data of {what}: {done[0]}/{len(dirs)} scenes")

    return tick


@dataclass(frozen=True)
class TrainJob:
    """One checkpoint to train: ``kind`` is adapter (of ``base``), value or baseline (``name``)."""

    kind: str
    name: str
    data: tuple[str, ...]
    epochs: int
    batch_size: int
    seed: int
    base: str = ""
    collision_weight: float = 0.0
    within_state_weight: float = 0.0  # Q models: > 0 trains on whole states (QModel.grouped_losses)
    init: str = ""  # a checkpoint folder under models the training starts from (a fine-tune)
    lr: float = 1e-3
    weights: tuple[float, ...] = PrincipleWeights.default_tuple()  # a*'s (adapters, policy baselines)
    folder: str = ""  # the checkpoint's folder under models (default: its name)
    snapshots: tuple[tuple[int, str], ...] = ()  # (epoch, folder under models): baselines' snapshots
    encoder: str = ""  # Q models: a perception checkpoint folder under models ("": LTF's encoder)

    @property
    def path(self) -> str:
        return self.folder or self.name


def _baseline_lr(name: str) -> float:
    return 1e-3 if name == "diffusion" else 1e-4  # diffusion trains from scratch


def train_jobs(cfg: ReproduceConfig, data: dict[str, Path]) -> list[TrainJob]:
    """Every checkpoint of the run: MPA's (Q models, adapters) first, then the baselines, so an
    interrupted run has the method's models soonest."""
    every = tuple(str(data[b]) for b in cfg.bases)
    jobs = value_jobs(cfg, "value", every)
    jobs += [
        TrainJob("adapter", n, (str(data[b]),), cfg.adapter_epochs, 64, cfg.seed + i, base=b, weights=cfg.weights)
        for i in range(cfg.members)  # every base's first adapter first
        for b in cfg.bases
        for n in adapter_names(cfg, b)[i : i + 1]
    ]
    for n in cfg.baselines:  # the policy baselines fine-tune a base policy: a tenth of the from-scratch rate
        # without snapshots there is nothing to choose: the budget's checkpoint is the baseline
        epochs, snapshots = baseline_schedule(cfg, n)
        snaps = tuple((e, f"{epochs_folder(cfg, e)}/{n}") for e in snapshots)
        folder = f"{epochs_folder(cfg, epochs)}/{n}" if snaps else ""
        jobs.append(
            TrainJob(
                "baseline",
                n,
                every,
                epochs,
                32,
                cfg.seed,
                lr=_baseline_lr(n),
                weights=cfg.weights,
                folder=folder,
                snapshots=snaps,
            )
        )
    return jobs


def value_jobs(
    cfg: ReproduceConfig, first: str, data: tuple[str, ...], within_state_weight: float = 0.0, encoder: str = ""
):
    """The Q models ``first``, ``first-e1``, ...: an ensemble's members differ by their seed only."""
    return [
        TrainJob(
            "value",
            n,
            data,
            cfg.value_epochs,
            256,
            cfg.seed + i,
            collision_weight=cfg.value_collision_weight,
            within_state_weight=within_state_weight,
            encoder=encoder,
        )
        for i, n in enumerate(value_names(cfg, first))
    ]


def _train(todo: list[TrainJob], models: Path, cfg: ReproduceConfig, say: Callable[[str], None], what: str = ""):
    """The jobs not finished yet, ``cfg.workers`` at a time."""
    from mpa.parallel import run_tasks

    # a job is done with its checkpoint, or with the chosen one (a baseline's, in models/NAME)
    early = [j for j in todo if _untrained(models, [j.name]) == [j.name] and _stopped_early(models, j)]
    for j in early:
        say(f"{models / j.path}: stopped before its {j.epochs} epochs by a time budget; trained again")
    todo = [j for j in todo if _untrained(models, [j.path, j.name]) == [j.path, j.name] or j in early]
    if todo:
        say(f"training {', '.join(j.name for j in todo)}{what}, {cfg.workers} at a time")
        run_tasks(run_train_job, todo, str(models), workers=cfg.workers, progress=lambda n: say(f"trained {n}"))


def _stopped_early(models: Path, job: TrainJob) -> bool:
    """Whether ``job``'s checkpoint ran fewer epochs than the job's: a wall-clock budget of
    before the run's trainings were budgeted in epochs only stopped it (a wrong checkpoint)."""
    from mpa.storage.jsonfile import read_json

    path = models / job.path / "config.json"
    if not path.is_file():
        return False
    training = read_json(path, "checkpoint configuration", kind=dict).get("training", {})
    return int(training.get("epochs_run", job.epochs)) < job.epochs


def run_train_job(job: TrainJob, models: str) -> str:
    """Train one checkpoint into ``models/NAME`` (a pool task: each worker its share of the cores)."""
    from mpa.method.train import train_adapter, train_baseline, train_value
    from mpa.training import TrainConfig
    from mpa.training.state import state_file

    out = Path(models) / job.path
    resume = state_file(out)  # a job a stop interrupted goes on after its last finished epoch
    # budgeted in epochs only: a wall-clock cap would stop a training early on a busy machine
    tcfg = TrainConfig(epochs=job.epochs, batch_size=job.batch_size, lr=job.lr, seed=job.seed, max_minutes=None)
    data = [Path(d) for d in job.data]
    if job.kind == "adapter":
        train_adapter(job.base, data, out, tcfg, weights=job.weights, device="cpu", resume=resume)
    elif job.kind == "value":
        train_value(
            data,
            out,
            tcfg,
            collision_weight=job.collision_weight,
            device="cpu",
            resume=resume,
            within_state_weight=job.within_state_weight,
            init=Path(models) / job.init if job.init else None,
            encoder=Path(models) / job.encoder if job.encoder else "ltf",
        )
    else:
        snapshots = {e: Path(models) / f for e, f in job.snapshots}
        train_baseline(job.name, data, out, tcfg, weights=job.weights, device="cpu", snapshots=snapshots, resume=resume)
    return job.name


def train_models(out: Path, cfg: ReproduceConfig, data: dict[str, Path], say: Callable[[str], None]) -> Path:
    """OUT/models: an adapter per base, the Q model(s) and the baselines (finished ones skipped),
    ``cfg.workers`` at a time."""
    models = out / "models"
    _train(train_jobs(cfg, data), models, cfg, say)
    return models


def value_names(cfg: ReproduceConfig, first: str = "value") -> list[str]:
    """The Q checkpoints: ``first`` and the other members (``mpa:BASE+ensemble=N``, ``+train_seed=N``)."""
    from mpa.method.agent import member_name

    return [member_name(first, i) for i in range(cfg.members)]


def adapter_names(cfg: ReproduceConfig, base: str) -> list[str]:
    """The adapters of ``base``: adapter-BASE and one per further training seed (``+train_seed=N``)."""
    from mpa.method.agent import member_name

    return [member_name(f"adapter-{base}", i) for i in range(cfg.members)]


def candidates(cfg: ReproduceConfig) -> tuple[str, ...]:
    """The selection's candidates, with the pessimistic ensemble where the members exist, and
    with the on-policy Q model of every round (``value=value-dagger``, ``value-dagger2``, ...)
    in the default and the paper's form (the ensemble with the last round's), and the final Q
    models (``value=value-final``) in all three forms. The
    paper-configuration candidates select with the run's weights (``paper_weights``)."""
    from mpa.method.agent import paper_weights

    ensemble = (f"+ensemble={cfg.members}+pessimism=1",) if cfg.members > 1 else ()
    extra = ensemble
    for r in range(1, cfg.onpolicy_rounds + 1) if cfg.onpolicy else ():
        dagger = f"+value={dagger_value(r)}"
        extra += (dagger, f"+paper{dagger}")
        if r == cfg.onpolicy_rounds:
            extra += tuple(f"{e}{dagger}" for e in ensemble)
    if has_final_values(cfg):
        final = f"+value={FINAL_VALUE}"
        extra += (final, f"+paper{final}", *(f"{e}{final}" for e in ensemble))
    if cfg.fallback_round:  # the Q models that learned the stop's value, with the stop as a candidate
        fb = f"+value={FALLBACK_VALUE}+fallback"
        extra += (fb, f"+paper{fb}", *(f"{e}{fb}" for e in ensemble))
    return tuple(dict.fromkeys(paper_weights(o, cfg.weights) for o in (*cfg.selection_candidates, *extra)))


def onpolicy_rounds(
    out: Path, cfg: ReproduceConfig, data: dict[str, Path], models: Path, say: Callable[[str], None]
) -> None:
    """Every DAgger round in turn (finished ones skipped). A round's data is made again where a
    later round's Q models, which train on it, are still missing (as in a session that goes on
    from committed checkpoints without the data)."""
    missing = [r for r in range(1, cfg.onpolicy_rounds + 1) if _missing_values(models, cfg, r)]
    if (
        _missing_final(models, cfg) or _missing_bev(models, cfg) or _missing_fallback(models, cfg)
    ):  # on every round's data
        missing.append(cfg.onpolicy_rounds)
    for r in range(1, max(missing, default=0) + 1):
        onpolicy_round(out, cfg, data, models, say, r)


def _missing_values(models: Path, cfg: ReproduceConfig, round_: int) -> list[str]:
    return _untrained(models, value_names(cfg, dagger_value(round_)))


def _missing_final(models: Path, cfg: ReproduceConfig) -> list[str]:
    return _untrained(models, value_names(cfg, FINAL_VALUE)) if has_final_values(cfg) else []


def _missing_fallback(models: Path, cfg: ReproduceConfig) -> list[str]:
    return _untrained(models, value_names(cfg, FALLBACK_VALUE)) if cfg.fallback_round else []


def _fine_tune_jobs(
    cfg: ReproduceConfig, first: str, data: tuple[str, ...], starts: list[str], epochs: int, encoder=""
):
    """The Q models ``first``, -e1, ... on whole states, each fine-tuned from its seed's checkpoint
    in ``starts`` for ``epochs`` at ``final_value_lr``."""
    jobs = value_jobs(cfg, first, data, cfg.final_value_within_state_weight, encoder=encoder)
    return [replace(job, epochs=epochs, lr=cfg.final_value_lr, init=start) for job, start in zip(jobs, starts)]


def _missing_bev(models: Path, cfg: ReproduceConfig) -> list[str]:
    finals = [n for _, final, _ in PERCEPTION_FAMILIES for n in value_names(cfg, final)]
    return _untrained(models, finals) if cfg.perception else []


def _final_data(out: Path, cfg: ReproduceConfig, data: dict[str, Path]) -> tuple[str, ...]:
    """The data the final Q models learn from: the expert data, then every round's, by base."""
    dirs = tuple(str(data[b]) for b in cfg.bases)
    rounds = range(1, cfg.onpolicy_rounds + 1)
    return dirs + tuple(str(out / "data" / onpolicy_folder(r, b)) for r in rounds for b in cfg.bases)


def final_values(out: Path, cfg: ReproduceConfig, data: dict[str, Path], models: Path, say: Callable[[str], None]):
    """OUT/models/value-final, -e1, ...: the Q models the selection's ``+value=value-final``
    candidates rank with: each of the last round's Q models trained on, on the expert data and
    every on-policy round's (that round's Q data, in its order), on whole states with the
    within-state loss. Why: a pointwise loss leaves the collision head unable to order a state's
    own candidates, and the same loss from scratch for the rounds' epochs underfits the rest
    (docs/method.md); the rounds' Q models keep the loss they drove their rounds with."""
    if not _missing_final(models, cfg):
        return
    dirs = _final_data(out, cfg, data)
    last = value_names(cfg, dagger_value(cfg.onpolicy_rounds))  # each seed's member starts from its own
    jobs = _fine_tune_jobs(cfg, FINAL_VALUE, dirs, last, cfg.final_value_epochs)
    _train(jobs, models, cfg, say, " on every round's data, on whole states")


def perception_values(out: Path, cfg: ReproduceConfig, data: dict[str, Path], models: Path, say: Callable[[str], None]):
    """With ``cfg.perception``: OUT/data/expert/train.zarr (the expert states of the run's
    training scenes, every second step: cameras and true BEV rasters), OUT/models/perception
    trained on it, then OUT/models/value-bev, -e1, ... (from scratch, pointwise, for
    ``value_epochs``, as the last round's Q models) and value-bev-final, -e1, ... (each from its
    seed's value-bev, on whole states, as the final Q models), all on the final Q models' data
    and with that perception frozen as their scene encoder; then value-twin and
    value-twin-final the same way with LTF's encoder. Finished parts are skipped."""
    if not cfg.perception or not (_untrained(models, [PERCEPTION]) or _missing_bev(models, cfg)):
        return
    from mpa.policies.dataset import build_dataset
    from mpa.policies.train import TrainConfig, train_perception

    expert = out / "data" / "expert" / "train.zarr"
    if _untrained(models, [PERCEPTION]):
        if not (expert / "zarr.json").is_file():
            dirs = _scene_dirs(cfg)
            say(f"expert data of {len(dirs)} training scenes (cameras, BEV rasters)")
            build_dataset(dirs, expert, stride=2, seed=cfg.seed, progress=_counter(say, "the expert", dirs))
        say(f"training the BEV perception ({cfg.perception_epochs} epochs)")
        tcfg = TrainConfig(epochs=cfg.perception_epochs, batch_size=16, lr=2e-3, seed=cfg.seed, max_minutes=None)

        def epoch(row: dict) -> None:
            say(f"the BEV perception: epoch {row['epoch']}/{cfg.perception_epochs}, loss {row['loss']:.4f}")

        train_perception(expert, models / PERCEPTION, tcfg, progress=epoch)
    dirs = _final_data(out, cfg, data)
    for first, final, encoder in PERCEPTION_FAMILIES:
        what = " on the BEV perception" if encoder else " on LTF's encoder, this run's data"
        _train(value_jobs(cfg, first, dirs, encoder=encoder), models, cfg, say, what)
        jobs = _fine_tune_jobs(cfg, final, dirs, value_names(cfg, first), cfg.final_value_epochs, encoder)
        _train(jobs, models, cfg, say, what + ", on whole states")


def _drive_round(cfg: ReproduceConfig, agent: str, folder: Path, models: Path, say: Callable[[str], None]) -> None:
    """FOLDER: the on-policy data of ``agent`` (an MPA agent with the run's checkpoints) driving
    the run's training scenes, a state every ``onpolicy_stride`` steps, with the run's returns."""
    import functools

    from mpa.counterfactual.generate import GenerateConfig, generate
    from mpa.registry import make_agent

    maker = functools.partial(make_agent, models=(str(models),))  # picklable: the pool's workers build it
    dirs = _scene_dirs(cfg)
    say(f"on-policy data of {agent} ({len(dirs)} scenes)")
    gcfg = GenerateConfig(
        base=agent,
        states="agent",
        horizon=cfg.horizon,
        frame_stride=cfg.onpolicy_stride,
        seed=cfg.seed,
        tail=cfg.tail,
        tail_counts=cfg.tail_counts,
    )
    generate(dirs, folder, gcfg, workers=cfg.workers, make_agent=maker, progress=_counter(say, agent, dirs))


def fallback_folder(base: str) -> str:
    """The data folder (under OUT/data) of ``base``'s fallback round."""
    return f"onpolicy-fallback-{base}"


def fallback_values(
    out: Path, cfg: ReproduceConfig, data: dict[str, Path], models: Path, say: Callable[[str], None]
) -> None:
    """With ``cfg.fallback_round``: OUT/data/onpolicy-fallback-BASE (each base's MPA agent in the
    paper's configuration with value-final and the braking check's stop among its candidates
    drives the training scenes), then value-final-fb, -e1, ..., each from its seed's value-final,
    on the final Q models' data and those rounds for ``fallback_value_epochs`` at
    ``final_value_lr`` on whole states. Not on the rounds alone: fine-tuned on them only, the Q
    models learn to stop everywhere (docs/method.md, "The fallback in the Q model's data").
    Finished parts are skipped; a round's data is made again only while its Q models are missing."""
    if not _missing_fallback(models, cfg):
        return
    from mpa.method.agent import paper_weights

    folders = []
    for base in cfg.bases:
        folder = out / "data" / fallback_folder(base)
        folders.append(str(folder))
        if (folder / "manifest.json").is_file():
            continue
        _drive_round(cfg, paper_weights(f"mpa:{base}{FALLBACK_DRIVER}", cfg.weights), folder, models, say)
    dirs = _final_data(out, cfg, data) + tuple(folders)
    jobs = _fine_tune_jobs(cfg, FALLBACK_VALUE, dirs, value_names(cfg, FINAL_VALUE), cfg.fallback_value_epochs)
    _train(jobs, models, cfg, say, " on every round's data and the fallback rounds, on whole states")


def onpolicy_driver(cfg: ReproduceConfig, base: str, round_: int = 1) -> str:
    """The agent that drives round ``round_``: that round's configured MPA variant of ``base``,
    from round 2 on with the previous round's Q model."""
    from mpa.method.agent import paper_weights

    q = f"+value={dagger_value(round_ - 1)}" if round_ > 1 else ""
    return paper_weights(f"mpa:{base}{cfg.round_driver(round_)}{q}", cfg.weights)


def onpolicy_round(
    out: Path, cfg: ReproduceConfig, data: dict[str, Path], models: Path, say: Callable[[str], None], round_: int = 1
) -> None:
    """OUT/data/onpolicy-BASE (round 1: the MPA agent of each base drives the training scenes
    with the models just trained; round R: ``onpolicy_driver``'s, data/onpolicyR-BASE), then
    that round's Q models on the expert data and the on-policy data of rounds 1..R of every base
    (finished parts skipped: the data where it has a manifest, the models where they exist)."""
    onpolicy = [out / "data" / onpolicy_folder(r, b) for r in range(1, round_) for b in cfg.bases]
    for base in cfg.bases:
        folder = out / "data" / onpolicy_folder(round_, base)
        onpolicy.append(folder)
        if not (folder / "manifest.json").is_file():
            _drive_round(cfg, onpolicy_driver(cfg, base, round_), folder, models, say)
            _compare_committed(out, cfg, folder, say)
    if not _missing_values(models, cfg, round_):
        return  # its data was needed by a later round only
    both = tuple(str(data[b]) for b in cfg.bases) + tuple(map(str, onpolicy))
    what = " on expert and on-policy data" + (f" (round {round_})" if round_ > 1 else "")
    _train(value_jobs(cfg, dagger_value(round_), both), models, cfg, say, what)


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


def _committed_validation(cfg: ReproduceConfig) -> Path | None:
    """The validation episodes of earlier sessions (``COMMITTED/validation.csv``), if any."""
    path = Path(cfg.benchmark.committed) / "validation.csv" if cfg.benchmark.committed else None
    return path if path is not None and path.is_file() else None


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
        committed=_committed_validation(cfg),
        say=say,
    )
    summary = summarize(rows)
    evidence = {}
    for v in options:
        per_base = {b: summary[f"mpa:{b}{v}"]["validation"][SELECTION_METRIC]["mean"] for b in cfg.bases}
        evidence[v or "(default)"] = {"mean": sum(per_base.values()) / len(per_base), "per_base": per_base}
    best = max(options, key=lambda v: evidence[v or "(default)"]["mean"])  # the first of ties
    result = {
        "chosen": best,
        "paper_chosen": paper_choice(evidence),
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


def select_baselines(out: Path, cfg: ReproduceConfig, models: Path, say: Callable[[str], None]) -> dict:
    """Each baseline's checkpoint after each of ``baseline_epochs_choices`` epochs on the
    validation scenes; the one with the best HDScore (ties: fewer epochs) becomes
    models/NAME, the checkpoint the benchmark runs. Writes OUT/baseline_selection.json (the
    epochs chosen, every candidate's mean, the scenes and seeds) and returns it; a baseline
    chosen before keeps its choice."""
    from mpa.evaluation.run import evaluate
    from mpa.evaluation.run_state import (
        BASELINE_SELECTION,
        BASELINE_VALIDATION,
        committed_baseline_episodes,
        copy_checkpoint,
    )
    from mpa.evaluation.tables import summarize
    from mpa.storage.atomic import write_text
    from mpa.storage.jsonfile import read_json

    path = out / BASELINE_SELECTION
    result = read_json(path, "baseline selection", kind=dict) if path.is_file() else {}
    chosen = dict(result.get("chosen", {}))
    evidence = dict(result.get("candidates", {}))
    scenes = validation_scenes(cfg)
    for name in cfg.baselines:
        if name in chosen or (models / name / "config.json").is_file():
            continue
        epochs = baseline_epochs_choices(cfg, name)
        say(f"baseline selection: {name} after {', '.join(map(str, epochs))} epochs x {len(scenes)} validation scenes")
        means = {}
        for e in epochs:
            earlier = None  # the episodes of this snapshot that earlier sessions committed
            if cfg.benchmark.committed:
                earlier = committed_baseline_episodes(Path(cfg.benchmark.committed), name, epochs_folder(cfg, e))
            rows = evaluate(
                [name],
                scenes,
                list(cfg.validation_seeds),
                out / BASELINE_VALIDATION / name / epochs_folder(cfg, e),
                cfg.workers,
                max_steps=cfg.max_steps,
                models=(str(models / epochs_folder(cfg, e)),),
                batch=cfg.benchmark.batch,
                committed=earlier if earlier is not None and earlier.is_file() else None,
                say=say,
            )
            means[str(e)] = summarize(rows)[name]["validation"][SELECTION_METRIC]["mean"]
        chosen[name] = max(epochs, key=lambda e: means[str(e)])  # the first (fewest epochs) of ties
        evidence[name] = means
        now = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        # a baseline added to a run later is chosen then: each choice keeps its own time and budget
        earlier = [n for n in chosen if n != name]
        result = {
            "chosen": chosen,
            "metric": SELECTION_METRIC,
            "split": "validation",
            "scenes": [s[0] for s in scenes],
            "seeds": list(cfg.validation_seeds),
            "budget_epochs": cfg.baseline_epochs,
            "budget_epochs_of": {
                **{n: result.get("budget_epochs", cfg.baseline_epochs) for n in earlier},
                **result.get("budget_epochs_of", {}),
                name: baseline_schedule(cfg, name)[0],
            },
            "candidates": evidence,
            "rule": "per baseline, the epochs with the largest validation HDScore (ties: the fewest)",
            "frozen_utc": result.get("frozen_utc", now),  # the first choice's
            "frozen_utc_of": {
                **{n: result.get("frozen_utc", now) for n in earlier},
                **result.get("frozen_utc_of", {}),
                name: now,
            },
        }
        write_text(path, json.dumps(result, indent=1))  # the choice first: a resumed run copies it
    for name in cfg.baselines:
        if name in chosen and not (models / name / "config.json").is_file():
            copy_checkpoint(models / epochs_folder(cfg, int(chosen[name])) / name, models / name)
            say(f"baseline {name}: the checkpoint after {chosen[name]} epochs (chosen on validation)")
    return result


def selection_markdown(rows: list[dict], selection: dict, bases: tuple[str, ...]) -> str:
    """The selection's evidence with intervals, from its validation episodes: per candidate, the
    HDScore mean over the bases (each scene: the bases' mean over its seeds), its 95 % bootstrap
    interval over scenes, and its paired difference to the chosen candidate and to the paper's
    configuration row (scenes resampled together). Only scenes that every base drove count."""
    import numpy as np

    from mpa.evaluation.tables import bootstrap_interval, scene_means

    split = selection.get("split", "validation")
    per_option: dict[str, dict[str, float]] = {}
    for v in selection["candidates"]:
        option = "" if v == "(default)" else v
        by_base = [
            scene_means([r for r in rows if r["agent"] == f"mpa:{b}{option}" and r["split"] == split], "hdscore")
            for b in bases
        ]
        common = set.intersection(*(set(m) for m in by_base)) if by_base else set()
        per_option[v] = {s: float(np.mean([m[s] for m in by_base])) for s in sorted(common)}

    def key(v: str) -> str:
        return v or "(default)"

    def cell(values, sign: str = "+") -> str:
        if not len(values):
            return "-"
        low, high = bootstrap_interval(values)
        return f"{np.mean(values):{sign}.1f} [{low:{sign}.1f}, {high:{sign}.1f}]"

    def paired(v: str, ref: str) -> str:
        a, b = per_option[key(v)], per_option[key(ref)]
        common = sorted(set(a) & set(b))
        return "-" if v == ref else cell([a[s] - b[s] for s in common])

    chosen, paper = selection["chosen"], selection.get("paper_chosen", "")
    lines = [
        f"Selection on the {split} split (HDScore; seeds {selection.get('seeds')}). Mean over the bases "
        f"{', '.join(bases)}, 95 % bootstrap interval over scenes; differences paired over scenes.",
        "",
        f"Chosen: `{key(chosen)}`; the paper's configuration row: `{key(paper) if paper else '-'}`.",
        "",
        "| candidate | scenes | mean [95 % CI] | minus chosen | minus paper row |",
        "|---|---|---|---|---|",
    ]
    for v, values in per_option.items():
        option = "" if v == "(default)" else v
        mean = cell(list(values.values()), sign="")
        vs_paper = paired(option, paper) if paper else "-"
        lines.append(f"| `{v}` | {len(values)} | {mean} | {paired(option, chosen)} | {vs_paper} |")
    return "\n".join(lines) + "\n"


def paper_choice(evidence: dict) -> str:
    """The paper configuration's row among the selection's candidates (the ``+paper`` ones, which
    differ by their Q model: first round, each on-policy round): the best validation mean, the
    first of ties; "" without such a candidate."""
    paper = [v for v in evidence if v.startswith("+paper")]
    return max(paper, key=lambda v: evidence[v]["mean"]) if paper else ""


# the settings every dataset and model of a run depends on: a run goes on only with the same ones
FROZEN_SETTINGS = ("horizon", "tail", "tail_counts", "onpolicy_agent", "beams", "frame_stride", "weights", "seed")


def _check_resume(path: Path, cfg: ReproduceConfig) -> None:
    """Refuse to go on with a run made with other data or a* settings (its finished parts would
    mix with new ones). Settings a run's file predates count as their defaults."""
    from mpa.storage.jsonfile import read_json

    if not path.is_file():
        return
    old = read_json(path, "reproduce configuration", kind=dict)
    problem = frozen_difference(old, json.loads(json.dumps(asdict(cfg), default=list)))
    if problem:
        raise InputError(f"{path}: {problem}; use a new --out")


def frozen_difference(old: dict, new: dict) -> str:
    """The first frozen setting in which two runs' reproduce.json differ ("" if none), e.g.
    "field 'tail': this run was made with 0, not 28". Settings a file predates count as their
    defaults; the on-policy drivers are compared for the rounds both runs have."""
    defaults = json.loads(json.dumps(asdict(ReproduceConfig()), default=list))  # tuples as lists, as in the files
    for key in FROZEN_SETTINGS:
        before, now = old.get(key, defaults[key]), new.get(key, defaults[key])
        if key == "onpolicy_agent":  # the drivers of the rounds both runs have (later ones are new)
            rounds = range(1, min(old.get("onpolicy_rounds", 1), new.get("onpolicy_rounds", 1)) + 1)
            before, now = ([_round_driver(a, r) for r in rounds] for a in (before, now))
        if before != now:
            return f"field {key!r}: this run was made with {before!r}, not {now!r}"
    return ""


def _restore_committed(out: Path, cfg: ReproduceConfig, say: Callable[[str], None]) -> None:
    """With ``--committed``: the checkpoints (and the selection) an earlier session committed for
    this run (``mpa.evaluation.run_state``), checked to be of its frozen settings."""
    from mpa.evaluation.run_state import RUN, restore_run

    if not cfg.benchmark.committed:
        return
    committed = Path(cfg.benchmark.committed)
    if (committed / RUN / "reproduce.json").is_file():
        _check_resume(committed / RUN / "reproduce.json", cfg)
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
    _check_resume(out / "reproduce.json", cfg)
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
