"""``mpa train``: the adapter, the Q model, the baselines, the perception and the base policies."""

from __future__ import annotations

import json
import math
from pathlib import Path

import typer

from mpa.checks import MAX_SEED
from mpa.cli.common import A_STAR_WEIGHTS_HELP, _epoch_list, _fail, _positive, _weights
from mpa.errors import MPAError

RESUME_HELP = (
    "save the training state after every epoch (beside OUT, as .OUT.training.safetensors) and go on "
    "from it after an interruption; --no-resume: neither"
)
DATA_HELP = (
    "counterfactual dataset folder(s) from `mpa counterfactual generate` (one or more values, or repeat the flag)"
)


def _train_run(label: str, epochs: int, fn) -> dict:
    """Run a training function under a progress bar (one tick per epoch); MPA errors exit 2."""
    from mpa.progress import ProgressReport

    try:
        with ProgressReport(label, total=epochs, unit="epochs") as bar:
            return fn(lambda row: bar.advance())
    except MPAError as exc:
        _fail(exc)


def _checkpoint_out(target: Path) -> Path:
    """A training's --out: absent, empty, or a checkpoint folder (config.json) it may overwrite."""
    from mpa.storage.outputs import check_replaceable

    check_replaceable(
        target, lambda f: (f / "config.json").is_file(), lambda rel: True, "a checkpoint folder (no config.json)"
    )
    return target


def _state_file(target: Path, resume: bool) -> Path | None:
    from mpa.training.state import state_file

    return state_file(target) if resume else None


def _method_assets() -> Path:
    from mpa.resources import assets_dir

    return assets_dir("mpa")


def _policy_assets() -> Path:
    from mpa.resources import assets_dir

    return assets_dir("policies")


def train_adapter_cmd(
    base: str = typer.Argument(..., help="base policy: ad-mlp, ltf or vad (or a checkpoint folder)"),
    data: list[Path] = typer.Option(..., help=DATA_HELP),
    out: Path = typer.Option(None, help="checkpoint folder (default: assets/mpa/adapter-BASE)"),
    epochs: int = typer.Option(60, min=1, max=100_000, help="epochs"),
    batch_size: int = typer.Option(64, min=1, max=65_536, help="batch size"),
    lr: float = typer.Option(1e-3, help="learning rate"),
    modes: int = typer.Option(4, min=1, max=64, help="N: residual modes of the adapter"),
    scheduler: str = typer.Option("ddim", help="sampling scheduler: ddim or ddpm"),
    inference_steps: int = typer.Option(10, min=1, max=1000, help="denoising steps at sampling"),
    device: str = typer.Option("auto", help="auto (CUDA when present), cpu or cuda; torchrun for several GPUs"),
    weights: str = typer.Option("1,1,20,1", help=A_STAR_WEIGHTS_HELP),
    braking_check: bool = typer.Option(
        True,
        "--braking-check/--no-braking-check",
        help="choose a* by the returns as stored (with --tail data: the braking check's mark) or the plain T-step ones",
    ),
    resume: bool = typer.Option(True, "--resume/--no-resume", help=RESUME_HELP),
    seed: int = typer.Option(0, min=0, max=MAX_SEED, help="random seed"),
) -> None:
    """Train the diffusion residual adapter of a base policy (min-over-modes DDPM loss)."""
    from mpa.method.adapter import AdapterConfig
    from mpa.method.diffusion import DiffusionConfig
    from mpa.method.train import train_adapter
    from mpa.storage.names import check_name
    from mpa.training import TrainConfig

    name = Path(base).name
    try:
        check_name(name, "base policy name")
        target = _checkpoint_out(out or _method_assets() / f"adapter-{name}")
        cfg = TrainConfig(epochs=epochs, batch_size=batch_size, lr=_positive(lr, "--lr"), seed=seed)
        a_star = _weights(weights)
        acfg = AdapterConfig(
            base=name, diffusion=DiffusionConfig(modes=modes, scheduler=scheduler, inference_steps=inference_steps)
        )
    except MPAError as exc:
        _fail(exc)
    info = _train_run(
        f"adapter ({name})",
        epochs,
        lambda p: train_adapter(
            base,
            data,
            target,
            cfg,
            acfg,
            progress=p,
            weights=a_star,
            device=device,
            braking_check=braking_check,
            resume=_state_file(target, resume),
        ),
    )
    typer.echo(json.dumps({"checkpoint": str(target), "epochs": info["epochs_run"], "last": info["history"][-1]}))


def train_value_cmd(
    data: list[Path] = typer.Option(..., help=DATA_HELP),
    out: Path = typer.Option(None, help="checkpoint folder (default: assets/mpa/value)"),
    encoder: str = typer.Option(
        "ltf",
        help="the Q model's frozen scene encoder: an ltf policy checkpoint (its camera backbone, BEV lift and head)"
        " or a perception checkpoint folder (`mpa train perception`)",
    ),
    collision_weight: float = typer.Option(
        10.0, help="extra loss weight of colliding transitions on the collision head"
    ),
    braking_check: bool = typer.Option(
        True,
        "--braking-check/--no-braking-check",
        help="learn the returns as stored (with --tail data: the braking check's mark) or the plain T-step ones",
    ),
    epochs: int = typer.Option(12, min=1, max=100_000, help="epochs"),
    batch_size: int = typer.Option(256, min=1, max=65_536, help="batch size"),
    lr: float = typer.Option(1e-3, help="learning rate"),
    device: str = typer.Option("auto", help="auto (CUDA when present), cpu or cuda; torchrun for several GPUs"),
    resume: bool = typer.Option(True, "--resume/--no-resume", help=RESUME_HELP),
    init: Path = typer.Option(None, help="a Q checkpoint folder to start from (a fine-tune; its settings are kept)"),
    max_minutes: float = typer.Option(
        None, help="a time budget: the training stops after the epoch that passes it (default: none, epochs only)"
    ),
    within_state_weight: float = typer.Option(
        0.0, help="> 0: batches of whole states, plus this weight times the loss on differences within a state"
    ),
    seed: int = typer.Option(0, min=0, max=MAX_SEED, help="random seed"),
) -> None:
    """Train the four-principle Q model on the counterfactual transitions."""
    from mpa.method.train import train_value
    from mpa.training import TrainConfig

    try:
        target = _checkpoint_out(out or _method_assets() / "value")
        if init is not None and init.resolve() == target.resolve():
            raise MPAError(f"--init {init} is the --out folder: a fine-tune writes a new checkpoint")
        cfg = TrainConfig(
            epochs=epochs,
            batch_size=batch_size,
            lr=_positive(lr, "--lr"),
            seed=seed,
            max_minutes=None if max_minutes is None else _positive(max_minutes, "--max-minutes"),
        )
        if not (math.isfinite(collision_weight) and collision_weight >= 0):
            raise MPAError(f"--collision-weight must be a finite number >= 0, got {collision_weight!r}")
        if not (math.isfinite(within_state_weight) and within_state_weight >= 0):
            raise MPAError(f"--within-state-weight must be a finite number >= 0, got {within_state_weight!r}")
    except MPAError as exc:
        _fail(exc)
    info = _train_run(
        "Q model",
        epochs,
        lambda p: train_value(
            data,
            target,
            cfg,
            encoder=encoder,
            progress=p,
            device=device,
            collision_weight=collision_weight,
            braking_check=braking_check,
            resume=_state_file(target, resume),
            init=init,
            within_state_weight=within_state_weight,
        ),
    )
    typer.echo(json.dumps({"checkpoint": str(target), "epochs": info["epochs_run"], "last": info["history"][-1]}))


def train_baseline_cmd(
    name: str = typer.Argument(..., help="ad-mlp-cf, ad-mlp-cf-anchored, bc-safe, bc-safe-anchored or diffusion"),
    data: list[Path] = typer.Option(..., help=DATA_HELP),
    out: Path = typer.Option(None, help="checkpoint folder (default: assets/policies/NAME)"),
    epochs: int = typer.Option(20, min=1, max=100_000, help="epochs"),
    batch_size: int = typer.Option(32, min=1, max=65_536, help="batch size"),
    lr: float = typer.Option(1e-3, help="learning rate"),
    device: str = typer.Option("auto", help="auto (CUDA when present), cpu or cuda; torchrun for several GPUs"),
    weights: str = typer.Option("1,1,20,1", help=A_STAR_WEIGHTS_HELP),
    snapshots: str = typer.Option(
        "", help="epochs (comma-separated, fewer than --epochs) after which the model is saved too, as OUT-epE"
    ),
    resume: bool = typer.Option(True, "--resume/--no-resume", help=RESUME_HELP),
    target: str = typer.Option(
        "",
        help="what a policy baseline imitates: a-star, or base-if-safe (the base plan where it is safe); "
        "default: the baseline's own (the -anchored ones: base-if-safe, the others: a-star)",
    ),
    seed: int = typer.Option(0, min=0, max=MAX_SEED, help="random seed"),
) -> None:
    """Train a baseline on the counterfactual data."""
    from mpa.method.baselines import BASELINES
    from mpa.method.train import BC_TARGETS, train_baseline
    from mpa.training import TrainConfig

    if name not in BASELINES:
        _fail(MPAError(f"unknown baseline {name!r}; known: {', '.join(BASELINES)}"))
    try:
        if target and target not in BC_TARGETS:
            raise MPAError(f"--target must be one of {', '.join(BC_TARGETS)}, got {target!r}")
        folder = _checkpoint_out(out or _policy_assets() / name)
        cfg = TrainConfig(epochs=epochs, batch_size=batch_size, lr=_positive(lr, "--lr"), seed=seed)
        a_star = _weights(weights)
        epochs_saved = _epoch_list(snapshots, "--snapshots")
        snaps = {e: _checkpoint_out(folder.with_name(f"{folder.name}-ep{e}")) for e in epochs_saved}
    except MPAError as exc:
        _fail(exc)
    info = _train_run(
        name,
        epochs,
        lambda p: train_baseline(
            name,
            data,
            folder,
            cfg,
            progress=p,
            weights=a_star,
            device=device,
            snapshots=snaps,
            resume=_state_file(folder, resume),
            target=target or None,
        ),
    )
    typer.echo(json.dumps({"checkpoint": str(folder), "epochs": info["epochs_run"]}))


def train_perception_cmd(
    data: Path = typer.Option(Path("data"), help="folder with train.zarr (and val.zarr) from `mpa dataset build`"),
    out: Path = typer.Option(Path("models/perception"), help="checkpoint folder"),
    epochs: int = typer.Option(15, min=1, max=100_000, help="epochs"),
    batch_size: int = typer.Option(16, min=1, max=65_536, help="batch size"),
    lr: float = typer.Option(2e-3, help="learning rate"),
    seed: int = typer.Option(0, min=0, max=MAX_SEED, help="random seed"),
) -> None:
    """Train the geometric BEV perception (cameras -> BEV raster through the rig's projection),
    the scene input of a Q model trained with --encoder on it."""
    from mpa.policies.train import TrainConfig, train_perception

    try:
        target = _checkpoint_out(out)
        cfg = TrainConfig(epochs=epochs, batch_size=batch_size, lr=_positive(lr, "--lr"), seed=seed)
    except MPAError as exc:
        _fail(exc)
    info = _train_run(
        "BEV perception", epochs, lambda p: train_perception(data / "train.zarr", target, cfg, data / "val.zarr", p)
    )
    last = info["history"][-1]
    typer.echo(json.dumps({"checkpoint": str(target), "epochs": info["epochs_run"], "last": last}))


def train_base(
    name: str = typer.Argument(..., help="ad-mlp, ltf or vad"),
    data: Path = typer.Option(Path("data"), help="folder with train.zarr (and val.zarr) from `mpa dataset build`"),
    out: Path = typer.Option(None, help="checkpoint folder (default: assets/policies/NAME)"),
    epochs: int = typer.Option(20, min=1, max=100_000, help="epochs"),
    batch_size: int = typer.Option(32, min=1, max=65_536, help="batch size"),
    lr: float = typer.Option(1e-3, help="learning rate"),
    seed: int = typer.Option(0, min=0, max=MAX_SEED, help="random seed"),
) -> None:
    """Train a base policy open loop (imitation of the expert waypoints)."""
    from mpa.policies.models import POLICY_NAMES
    from mpa.policies.train import TrainConfig, train_policy
    from mpa.progress import ProgressReport

    if name not in POLICY_NAMES:
        _fail(MPAError(f"unknown policy {name!r}; known: {', '.join(POLICY_NAMES)}"))
    try:
        target = _checkpoint_out(out or _policy_assets() / name)
        _positive(lr, "--lr")
        with ProgressReport(f"training {name}", total=epochs, unit="epochs") as bar:
            info = train_policy(
                name,
                data / "train.zarr",
                target,
                TrainConfig(epochs=epochs, batch_size=batch_size, lr=lr, seed=seed),
                data / "val.zarr",
                progress=lambda row: bar.advance(),
            )
    except MPAError as exc:
        _fail(exc)
    typer.echo(
        json.dumps(
            {
                "checkpoint": str(target),
                "epochs": info["epochs_run"],
                "minutes": round(info["minutes"], 2),
                "last": info["history"][-1],
            }
        )
    )
