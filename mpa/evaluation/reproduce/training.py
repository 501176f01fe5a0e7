"""The run's trainings as jobs (adapters, Q models, baselines), run a pool's worth at a time;
a finished checkpoint is skipped, an interrupted one goes on after its last epoch."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from mpa.evaluation.reproduce.config import (
    ReproduceConfig,
    adapter_names,
    baseline_schedule,
    epochs_folder,
    untrained,
    value_names,
)
from mpa.sim.rewards import PrincipleWeights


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


def fine_tune_jobs(cfg: ReproduceConfig, first: str, data: tuple[str, ...], starts: list[str], epochs: int, encoder=""):
    """The Q models ``first``, -e1, ... on whole states, each fine-tuned from its seed's checkpoint
    in ``starts`` for ``epochs`` at ``final_value_lr``."""
    jobs = value_jobs(cfg, first, data, cfg.final_value_within_state_weight, encoder=encoder)
    return [replace(job, epochs=epochs, lr=cfg.final_value_lr, init=start) for job, start in zip(jobs, starts)]


def train_pending(todo: list[TrainJob], models: Path, cfg: ReproduceConfig, say: Callable[[str], None], what: str = ""):
    """The jobs not finished yet, ``cfg.workers`` at a time."""
    from mpa.parallel import run_tasks

    # a job is done with its checkpoint, or with the chosen one (a baseline's, in models/NAME)
    early = [j for j in todo if untrained(models, [j.name]) == [j.name] and _stopped_early(models, j)]
    for j in early:
        say(f"{models / j.path}: stopped before its {j.epochs} epochs by a time budget; trained again")
    todo = [j for j in todo if untrained(models, [j.path, j.name]) == [j.path, j.name] or j in early]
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
    train_pending(train_jobs(cfg, data), models, cfg, say)
    return models
