"""The ``mpa`` command line."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import typer
from typer.core import TyperGroup

from mpa.checks import MAX_BATCH, MAX_SEED
from mpa.errors import MPAError
from mpa.evaluation.run import DEFAULT_BATCH as EVAL_BATCH


def expand_lists(command, ctx, args: list[str]) -> list[str]:
    """``--agents A B C`` -> ``--agents A --agents B --agents C`` for every option of the
    invoked command that takes several values: the first word after the flag is always its
    value (as click reads it), further words are values until the next option (``-...``)."""
    i = 0
    while hasattr(command, "get_command") and i < len(args):  # walk down groups to the invoked command
        sub = command.get_command(ctx, args[i]) if not args[i].startswith("-") else None
        if sub is None:
            return args
        command, i = sub, i + 1
    # options (not arguments) declared with several values
    multi = {o for p in getattr(command, "params", ()) if getattr(p, "multiple", False) for o in p.opts if o[:1] == "-"}
    out, flag = list(args[:i]), None
    for j, word in enumerate(args[i:], i):
        if word == "--":
            return out + args[j:]
        if word.startswith("-"):
            flag = word if word in multi else None
            out.append(word)
        elif flag is not None and out[-1] != flag:
            out += [flag, word]  # a further value of a list option
        else:
            out.append(word)
    return out


class _Group(TyperGroup):
    """The CLI's top group: list options take several values after one flag (``expand_lists``);
    any MPAError that reaches it (from this process or a worker) is one line ``error: ...`` on
    stderr and exit 2, never a traceback; other exceptions are bugs and keep their traceback."""

    def parse_args(self, ctx, args):
        return super().parse_args(ctx, expand_lists(self, ctx, list(args)))

    def invoke(self, ctx):
        from mpa.threads import configure

        configure()  # threads sized to this process's cores, idle OpenMP threads spin only briefly (issue 15)
        try:
            return super().invoke(ctx)
        except MPAError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from None


app = typer.Typer(
    cls=_Group, add_completion=False, no_args_is_help=True, help="MPA: closed-loop simulation, scoring and scenes."
)
sim_app = typer.Typer(no_args_is_help=True, help="Closed-loop simulation.")
scenes_app = typer.Typer(no_args_is_help=True, help="Benchmark scenes.")
app.add_typer(sim_app, name="sim")
app.add_typer(scenes_app, name="scenes")
agent_app = typer.Typer(no_args_is_help=True, help="Agents and the HUGSIM bridge.")
app.add_typer(agent_app, name="agent")


cf_app = typer.Typer(no_args_is_help=True, help="Counterfactual data (the paper's Algorithm 1).")
app.add_typer(cf_app, name="counterfactual")


@cf_app.command("generate")
def counterfactual_generate(
    base: str = typer.Option(
        "route-follower", help="base agent (route-follower, ad-mlp, ltf, vad; with --states agent e.g. mpa:ltf+paper)"
    ),
    states: str = typer.Option(
        "expert",
        help="expert: beam search from the expert's states (teacher forcing); "
        "agent: the agent's own closed-loop states and the candidates it ranks (DAgger)",
    ),
    models: list[Path] = typer.Option(
        None, "--models", help="checkpoint folders searched before assets/ for the agent's models"
    ),
    split: str = typer.Option(None, help="scene split (e.g. train)"),
    scenes: Path = typer.Option(None, help="a folder of scene folders instead of a split"),
    horizon: int = typer.Option(5, help="T: rollout steps of each candidate's returns (Q horizon), 1..12"),
    depth: int = typer.Option(0, help="beam search levels (0: T)"),
    tail: int = typer.Option(
        0, help="braking-tail steps after T: a plan whose reached state braking cannot save counts a collision (0: off)"
    ),
    tail_counts: str = typer.Option(
        "collision_or_off_road",
        help="what makes the braking tail collide: collision_or_off_road (any collision-principle step) "
        "or obstacles_ahead (agents ahead and static obstacles: what braking cannot avoid)",
    ),
    beams: int = typer.Option(4, help="K: branches kept per step"),
    out: Path = typer.Option(..., help="output folder (shards + manifest)"),
    workers: int = typer.Option(1, min=1, max=256, help="local worker processes"),
    ray: str = typer.Option(None, "--ray", help="'auto', an address, or 'local' (a local Ray with --workers CPUs)"),
    frame_stride: int = typer.Option(8, help="a reference start every n expert steps"),
    seed: int = typer.Option(0, min=0, max=MAX_SEED, help="random seed (augmentation noise)"),
) -> None:
    """Counterfactual transitions (zarr): beam-search branches of the base agent from expert
    states, or (--states agent) the candidates an agent ranks in its own closed-loop drive."""
    from mpa.counterfactual.generate import GenerateConfig, generate
    from mpa.progress import ProgressReport
    from mpa.registry import make_agent
    from mpa.scene.catalog import list_scenes, unbuilt

    try:
        if (split is None) == (scenes is None):
            raise MPAError("give exactly one of --split or --scenes")
        # options first (nothing is read or written before they are valid)
        cfg = GenerateConfig(
            base=base,
            horizon=horizon,
            beams=beams,
            depth=depth,
            frame_stride=frame_stride,
            seed=seed,
            states=states,
            tail=tail,
            tail_counts=tail_counts,
        )
        if models:
            import functools

            make_agent = functools.partial(make_agent, models=tuple(str(m) for m in models))
        if out.exists() and not out.is_dir():
            raise MPAError(f"--out {out}: is a file, expected a folder")
        if split is not None:
            entries = list_scenes()
            if unbuilt(entries, split):
                raise MPAError(unbuilt(entries, split))
            folders = [Path(e["path"]) for e in entries if e["split"] == split]
        elif not scenes.exists():
            raise MPAError(f"--scenes {scenes}: no such folder")
        elif not scenes.is_dir():
            raise MPAError(f"--scenes {scenes}: is a file, expected a folder of scene folders")
        elif (scenes / "scene.json").is_file():
            folders = [scenes]  # one scene folder
        else:
            folders = sorted(p for p in scenes.iterdir() if (p / "scene.json").is_file())
        folders = [f for f in folders if (f / "scene.json").is_file()]
        if not folders:
            raise MPAError(f"no built scenes in {'split ' + split if split else scenes}")
        make_agent(base)  # fail early on a checkpoint that does not load
        with ProgressReport("counterfactual shards", total=len(folders)) as bar:
            manifest = generate(
                folders,
                out,
                cfg,
                workers=workers,
                ray_address=ray,
                progress=lambda: bar.advance(),
                make_agent=make_agent,
            )
    except (MPAError, KeyError) as exc:
        _fail(exc)
    typer.echo(json.dumps({"out": str(out), "shards": len(manifest["shards"]), "transitions": manifest["transitions"]}))


@cf_app.command("stats")
def counterfactual_stats(
    data: Path = typer.Argument(..., help="a generated counterfactual folder"),
    out: Path = typer.Option(Path("out/counterfactual"), help="where the PNGs go"),
    fans: int = typer.Option(3, min=0, max=1000, help="fans to draw (one per shard)"),
    seed: int = typer.Option(0, min=0, max=MAX_SEED, help="deterministic; accepted so every command takes --seed"),
) -> None:
    """Dataset statistics and counterfactual fans as PNGs."""
    from mpa.counterfactual.figures import fan, scene_for_shard, statistics
    from mpa.counterfactual.generate import load_manifest
    from mpa.errors import InputError

    try:
        if not data.is_dir():
            problem = "no such folder" if not data.exists() else "is a file"
            raise MPAError(f"{data}: {problem}, expected a counterfactual dataset folder")
        manifest = load_manifest(data)
        from mpa.storage.outputs import claim_output

        claim_output(out, "mpa counterfactual stats", legacy=("stats.png",))  # never overwrites a user's PNGs
        stats = statistics(data, out / "stats.png")  # verifies every shard
        for sid, entry in list(manifest["shards"].items())[:fans]:
            scene, why = scene_for_shard(data, sid, entry)  # from the dataset's provenance
            if scene is None:
                typer.echo(f"warning: no fan for scene {sid!r}: {why}", err=True)
                continue
            try:
                fan(data, scene, out / f"fan_{sid}.png")
            except InputError as exc:  # a shard without transitions
                typer.echo(f"warning: no fan for scene {sid!r}: {exc}", err=True)
    except (MPAError, OSError) as exc:
        _fail(exc)
    typer.echo(json.dumps({k: stats[k] for k in ("transitions", "rejected_lateral", "rejected_reward", "collided")}))


dataset_app = typer.Typer(no_args_is_help=True, help="Expert datasets (zarr).")
app.add_typer(dataset_app, name="dataset")


@dataset_app.command("build")
def dataset_build(
    out: Path = typer.Option(Path("data"), help="folder for train.zarr and val.zarr"),
    split: str = typer.Option("train", help="scene split to read"),
    holdout: int = typer.Option(6, min=0, help="scenes of the split kept for open-loop validation (val.zarr)"),
    image_hw: str = typer.Option("48,84", help="camera image height,width"),
    stride: int = typer.Option(2, help="take every n-th expert frame"),
    seed: int = typer.Option(0, min=0, max=MAX_SEED, help="random seed (recorded; the build is deterministic)"),
) -> None:
    """Render the expert dataset of a split: cameras, ego features, waypoints, auxiliary GT."""
    from mpa.policies.dataset import build_dataset, check_build_options, check_target
    from mpa.progress import ProgressReport
    from mpa.scene.catalog import list_scenes, unbuilt
    from mpa.storage.outputs import claim_output

    try:
        try:
            hw = tuple(int(v) for v in image_hw.split(","))
        except ValueError:
            raise MPAError(f"--image-hw must be two integers height,width (e.g. 48,84), not {image_hw!r}") from None
        check_build_options(hw, stride, seed)
        if out.exists() and not out.is_dir():
            raise MPAError(f"--out {out}: is a file, expected a folder")
        folders = [Path(e["path"]) for e in list_scenes() if e["split"] == split]
        if not folders:
            raise MPAError(f"no scenes in split {split!r}")
        if unbuilt(list_scenes(), split):
            raise MPAError(unbuilt(list_scenes(), split))
        if holdout >= len(folders):
            raise MPAError(f"--holdout {holdout} leaves no training scenes (split {split!r} has {len(folders)})")
        train, val = folders[: len(folders) - holdout], folders[len(folders) - holdout :]
        claim_output(out, "mpa dataset build", legacy=("train.zarr", "val.zarr"))
        check_target(out / "train.zarr")  # a foreign folder there is refused before any rendering
        check_target(out / "val.zarr")
        with ProgressReport("rendering expert frames", total=len(folders)) as bar:
            build_dataset(train, out / "train.zarr", hw, stride, seed, split, progress=lambda: bar.advance())
            if val:
                build_dataset(val, out / "val.zarr", hw, stride, seed, split, progress=lambda: bar.advance())
    except (MPAError, ValueError) as exc:
        _fail(exc)
    typer.echo(json.dumps({"train": str(out / "train.zarr"), "val": str(out / "val.zarr"), "scenes": len(folders)}))


train_app = typer.Typer(no_args_is_help=True, help="Training.")
app.add_typer(train_app, name="train")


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


def _epoch_list(text: str, option: str) -> tuple[int, ...]:
    """Comma-separated positive epochs ('' for none), or an MPAError naming the option."""
    try:
        epochs = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise MPAError(f"{option}: comma-separated epochs such as 20,40, not {text!r}") from None
    if any(e < 1 for e in epochs):
        raise MPAError(f"{option}: epochs must be >= 1, not {text!r}")
    return epochs


def _weights(text: str, option: str = "--weights") -> tuple[float, float, float, float]:
    """ROUTE,DIST,COLLISION,SPEED: 4 comma-separated finite non-negative numbers."""
    from mpa.sim.rewards import check_weights

    try:
        numbers = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise MPAError(f"{option} must be 4 comma-separated numbers route,dist,collision,speed, got {text!r}") from None
    return check_weights(numbers, option)


A_STAR_WEIGHTS_HELP = "principle weights route,dist,collision,speed that choose each state's a* (select with the same)"


def _positive(value: float, option: str) -> float:
    if not (math.isfinite(value) and value > 0):
        raise MPAError(f"{option} must be a positive finite number, got {value!r}")
    return value


def _method_assets() -> Path:
    from mpa.resources import assets_dir

    return assets_dir("mpa")


def _policy_assets() -> Path:
    from mpa.resources import assets_dir

    return assets_dir("policies")


RESUME_HELP = (
    "save the training state after every epoch (beside OUT, as .OUT.training.safetensors) and go on "
    "from it after an interruption; --no-resume: neither"
)
DATA_HELP = (
    "counterfactual dataset folder(s) from `mpa counterfactual generate` (one or more values, or repeat the flag)"
)


@train_app.command("adapter")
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


@train_app.command("value")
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


@train_app.command("baseline")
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


@train_app.command("perception")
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


@train_app.command("base")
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


@agent_app.command("serve-hugsim")
def agent_serve_hugsim(
    agent: str = typer.Option("info-cruise", help="info-cruise, or a trained base policy: ad-mlp, ltf, vad"),
    output: Path = typer.Option(..., help="HUGSIM output folder holding obs_pipe / plan_pipe"),
    timeout: float = typer.Option(120.0, help="seconds to wait for each message before giving up"),
    max_message_mb: float = typer.Option(
        64.0, "--max-message-mb", help="largest (obs, info) message accepted, in MiB; a larger one is an error"
    ),
    seed: int = typer.Option(0, min=0, max=MAX_SEED, help="policy seed"),
) -> None:
    """Act as a HUGSIM AD client: read (obs, info) pickles, answer with plans, stop on 'Done'.

    Reads pickles from the local pipes (HUGSIM's protocol; the one documented exception), only
    after checking that the pipes are FIFOs of the current user that no one else can write,
    in a folder no one else can write, and only through an allow-list unpickler (numbers,
    containers, NumPy arrays): see mpa.bridge.pipes."""
    import math

    from mpa.bridge.hugsim_client import InfoCruisePolicy, serve_hugsim
    from mpa.registry import BASE_POLICIES as learned

    if agent not in ("info-cruise", *learned):
        _fail(MPAError(f"unknown observation-level agent {agent!r}; known: info-cruise, {', '.join(learned)}"))
    if not (math.isfinite(timeout) and 0 < timeout <= 86400):
        _fail(MPAError(f"--timeout must be in (0, 86400] seconds, got {timeout}"))
    if not (math.isfinite(max_message_mb) and 0 < max_message_mb <= 16384):
        _fail(MPAError(f"--max-message-mb must be in (0, 16384], got {max_message_mb}"))
    max_bytes = max(1, int(max_message_mb * (1 << 20)))
    try:
        if agent == "info-cruise":
            policy = InfoCruisePolicy()
        else:
            from mpa.policies.agent import HugsimObsPolicy, policy_assets
            from mpa.policies.models import load_policy

            policy = HugsimObsPolicy(load_policy(policy_assets() / agent))
        n = serve_hugsim(policy, output, timeout=timeout, max_message_bytes=max_bytes)
    except MPAError as exc:
        _fail(exc)
    typer.echo(json.dumps({"plans": n}))


def _fail(exc: Exception) -> None:
    typer.echo(f"error: {exc}", err=True)
    raise typer.Exit(2)


@sim_app.command("run")
def sim_run(
    scene: str = typer.Option("straight_lead", help="scene folder or bundled scene id"),
    agent: str = typer.Option(
        "route-follower", help="route-follower, ad-mlp, ltf, vad, ad-mlp-cf, bc-safe, diffusion or mpa:BASE[+OPTION...]"
    ),
    seed: int = typer.Option(0, min=0, max=MAX_SEED, help="random seed (traffic jitter)"),
    out: Path = typer.Option(Path("out/episode"), help="output folder for the record"),
    export_hugsim: bool = typer.Option(False, "--export-hugsim", help="also write OUT/hugsim/ in HUGSIM's format"),
    max_steps: int = typer.Option(200, min=1, max=100_000, help="episode step limit"),
    select: str = typer.Option(
        "base", help="base: execute the agent's plan; oracle: argmax of weighted oracle Q over 21 candidates"
    ),
    weights: str = typer.Option("1,1,20,1", help="principle weights route,dist,collision,speed (selection)"),
    candidates: bool = typer.Option(
        False, "--candidates", help="score and record the 21 candidates also with --select base"
    ),
) -> None:
    """Run one closed-loop episode; write the record, OUT/metrics.json and OUT/episode.png."""
    from mpa.config import SimConfig
    from mpa.episodes.runner import run_episode
    from mpa.episodes.writer import write_episode
    from mpa.progress import ProgressReport
    from mpa.registry import make_agent
    from mpa.scene.catalog import resolve_scene
    from mpa.scene.io import load_scene
    from mpa.storage.names import check_name
    from mpa.storage.outputs import claim_output

    try:
        w = _weights(weights)
        if select not in ("base", "oracle"):
            raise MPAError(f"--select must be base or oracle, not {select!r}")
        check_name(agent, "agent name")
        sc = load_scene(resolve_scene(scene))
        driver = make_agent(agent, seed=seed)
        claim_output(out, "mpa sim run", legacy=("record.json", "metrics.json"))  # before driving the episode
        cfg = SimConfig(max_steps=max_steps)
        from mpa.episodes.runner import SelectionConfig

        selection = SelectionConfig(mode=select, weights=w, candidates=candidates)
        t0 = time.perf_counter()
        with ProgressReport(f"{sc.id} / {agent}", total=max_steps, unit="steps", transient=True) as bar:
            rec = run_episode(
                sc,
                driver,
                seed=seed,
                config=cfg,
                agent_name=agent,
                progress=lambda n: bar.advance(n),
                selection=selection,
            )
        rec.meta["path"] = str(out)
        wall = time.perf_counter() - t0  # the episode's wall time (not in the record: it is not reproducible)
        row = write_episode(out, rec, scene=sc, hugsim=export_hugsim, extra={"wall_seconds": round(wall, 3)})
    except MPAError as exc:
        _fail(exc)
    typer.echo(json.dumps(row))


@app.command("viz")
def viz(
    scene: str = typer.Option(None, help="scene folder or bundled id to drive live (default: straight_lead)"),
    record: str = typer.Option(None, help="episode record folder to replay"),
    splats: str = typer.Option(None, help="a 3DGS .ply to view"),
    host: str = typer.Option("127.0.0.1", help="bind address (loopback unless asked otherwise)"),
    port: int = typer.Option(8080, min=1, max=65_535, help="port"),
    out: Path = typer.Option(Path("out/viz"), help="export folder"),
    seed: int = typer.Option(0, min=0, max=MAX_SEED, help="random seed of live episodes"),
    allow: list[Path] = typer.Option(
        None, "--allow", help="another folder whose records / results the panel may open (one or more)"
    ),
) -> None:
    """Open the browser viewer (viser). Folders typed into its panel must lie under the working
    folder, the export folder, the folder of --record / --splats, or an --allow folder."""
    from mpa_viz.app import main as viz_main

    viz_main(
        scene=scene,
        record=record,
        splats=splats,
        host=host,
        port=port,
        out=str(out),
        seed=seed,
        allow=[str(a) for a in allow or ()],
    )


@app.command("record")
def record_export(
    folder: Path = typer.Argument(..., help="episode record folder"),
    rrd: Path = typer.Option(..., "--rrd", help="output .rrd file for the rerun viewer"),
    cameras: bool = typer.Option(True, help="render the six cameras per step (scenes with splats)"),
    seed: int = typer.Option(
        0, min=0, max=MAX_SEED, help="export is deterministic; accepted so every command takes --seed"
    ),
) -> None:
    """Write an episode record for the rerun viewer."""
    from mpa.records.episode import EpisodeRecord
    from mpa.records.rerun_export import write_rrd
    from mpa.scene.catalog import resolve_scene
    from mpa.scene.io import load_scene

    try:
        if rrd.exists() and (not rrd.is_file() or rrd.read_bytes()[:3] != b"RRF"):
            raise MPAError(f"{rrd}: exists and is not a rerun recording (.rrd); refusing to overwrite it")
        rec = EpisodeRecord.load(folder)
        scene = None
        try:
            scene = load_scene(resolve_scene(rec.meta.get("scene", "")))
        except MPAError:
            scene = None
        write_rrd(rec, rrd, scene, (90, 160) if cameras else None)
    except MPAError as exc:
        _fail(exc)
    typer.echo(json.dumps({"rrd": str(rrd), "steps": rec.num_steps}))


@app.command("score")
def score(
    folder: Path = typer.Argument(..., help="episode record folder (or HUGSIM folder with --hugsim)"),
    hugsim: bool = typer.Option(
        False, "--hugsim", help="FOLDER is in HUGSIM's format (data.pkl, ground.ply, scene.ply)"
    ),
    as_json: bool = typer.Option(False, "--json", help="print one JSON line"),
    seed: int = typer.Option(
        0, min=0, max=MAX_SEED, help="scoring is deterministic; accepted so every command takes --seed"
    ),
) -> None:
    """Score an episode with HUGSIM's metrics (x100).

    An episode with no scored frame (no key frame with a plan) or without ground points is an
    error (exit 2), never NaN or a silent DAC of 0 (see mpa.metrics.hugsim.check_scorable)."""
    import math

    from mpa.metrics.hugsim import score_episode
    from mpa.records.episode import EpisodeRecord
    from mpa.records.hugsim_format import episode_from_hugsim

    try:
        if hugsim:
            ep = episode_from_hugsim(folder)
        else:
            ep = EpisodeRecord.load(folder).to_scoring()
        t0 = time.perf_counter()
        result = score_episode(ep, strict=True).as_dict()
        result["scoring_seconds"] = time.perf_counter() - t0
        bad = [k for k, v in result.items() if not math.isfinite(v)]
        if bad:  # cannot happen after check_scorable; kept so NaN can never be printed
            raise MPAError(f"{ep.source}: metrics {', '.join(bad)} are undefined for this episode")
    except MPAError as exc:
        _fail(exc)
    if as_json:
        typer.echo(json.dumps(result, allow_nan=False))
    else:
        for k, v in result.items():
            typer.echo(f"{k:>8}: {v:.4f}")


@scenes_app.command("list")
def scenes_list(
    as_json: bool = typer.Option(False, "--json", help="print JSON"),
    seed: int = typer.Option(
        0, min=0, max=MAX_SEED, help="listing is deterministic; accepted so every command takes --seed"
    ),
) -> None:
    """List the bundled scenes: id, split, whether it is built, folder."""
    from mpa.scene.catalog import list_scenes, unbuilt

    try:
        entries = list_scenes()
    except MPAError as exc:
        _fail(exc)
    if as_json:
        typer.echo(json.dumps(entries))
    else:
        for e in entries:
            typer.echo(f"{e['id']:<32} {e['split']:<16} {'built' if e['built'] else 'not built':<10} {e['path']}")
    if unbuilt(entries):
        typer.echo(unbuilt(entries), err=True)


@scenes_app.command("build")
def scenes_build(
    out: Path = typer.Option(None, help="output folder (default: the bundled scenes/suite)"),
    seed: int = typer.Option(0, min=0, max=MAX_SEED, help="random seed of the suite"),
    preset: str = typer.Option("default", help="default (60/20/30/10) or paper (290/70/70/10)"),
    town: str = typer.Option(None, help="with --count: A (train town) or B (unseen town)"),
    count: int = typer.Option(
        None, min=1, max=100_000, help="build this many scenes of the chosen kind instead of a preset suite"
    ),
    safety_critical: bool = typer.Option(False, "--safety-critical", help="with --count: adversarial scenes"),
    workers: int = typer.Option(2, min=1, max=256, help="worker processes"),
) -> None:
    """Build procedural scenes (deterministic from the seed) and their manifest."""
    from mpa.progress import ProgressReport
    from mpa.scene.catalog import scenes_root
    from mpa.suite import build as suite

    try:
        if count is not None:
            jobs = suite.custom_jobs(seed, town or "A", count, safety_critical)
        else:
            if town is not None or safety_critical:
                raise MPAError("--town and --safety-critical need --count")
            jobs = suite.suite_jobs(preset, seed)
        if town not in (None, "A", "B"):
            raise MPAError(f"--town must be A or B, not {town!r}")
        from mpa.storage.outputs import claim_output

        target = claim_output(out or scenes_root() / "suite", "mpa scenes build", legacy=("manifest.json",))
        with ProgressReport("building scenes", total=len(jobs), unit="scenes") as bar:
            results = suite.build_jobs(jobs, target, workers, progress=lambda: bar.advance())
        in_domain = 0 if count is not None else suite.PRESETS[preset]["in_domain"]
        entries = suite.manifest_entries(results, in_domain)
        suite.write_manifest(target / "manifest.json", entries, preset=preset if count is None else "custom", seed=seed)
    except MPAError as exc:
        _fail(exc)
    typer.echo(json.dumps({"out": str(target), "scenes": len(results)}))


@scenes_app.command("import-commonroad")
def scenes_import_commonroad(
    xml: Path = typer.Argument(..., help="CommonRoad scenario file (.xml)"),
    out: Path = typer.Option(..., help="scene folder to write"),
    ego_obstacle: int = typer.Option(None, help="use this recorded vehicle as the ego instead of the planning problem"),
    town: str = typer.Option("B", help="splat style: A or B"),
    seed: int = typer.Option(0, min=0, max=MAX_SEED, help="random seed of the generated splats"),
) -> None:
    """Import a CommonRoad scenario (lanelets, obstacles, planning problem) as a scene.

    OUT must be absent, empty, or a scene folder this command wrote (it is then replaced whole);
    anything else is refused and left as it is."""
    from mpa.scene.io import SCENE_FILES, is_scene_folder, write_scene
    from mpa.storage.outputs import check_replaceable
    from mpa.suite.commonroad_import import import_commonroad

    try:
        if town not in ("A", "B"):
            raise MPAError(f"--town must be A or B, not {town!r}")
        check_replaceable(out, is_scene_folder, lambda rel: rel in SCENE_FILES, "a scene folder")  # before the work
        scene = import_commonroad(xml, ego_obstacle=ego_obstacle, town=town, seed=seed)
        write_scene(scene, out)  # no partial scene folder is ever left behind
    except MPAError as exc:
        _fail(exc)
    typer.echo(
        json.dumps({"id": scene.id, "path": str(out), "agents": scene.num_agents, "gaussians": len(scene.splats)})
    )


@scenes_app.command("figures")
def scenes_figures(
    scenes: list[str] = typer.Argument(..., help="scene folders or bundled scene ids"),
    out: Path = typer.Option(Path("out/figures"), help="output folder"),
    height: int = typer.Option(225, min=16, max=4096, help="camera image height"),
    width: int = typer.Option(400, min=16, max=4096, help="camera image width"),
    step: int = typer.Option(8, min=0, help="expert-log step of the camera views"),
    seed: int = typer.Option(
        0, min=0, max=MAX_SEED, help="figures are deterministic; accepted so every command takes --seed"
    ),
) -> None:
    """Write a top view and a six-camera contact sheet per scene."""
    from mpa.scene.catalog import resolve_scene
    from mpa.scene.figures import camera_sheet, top_view
    from mpa.scene.io import load_scene
    from mpa.storage.outputs import claim_output

    try:
        claim_output(out, "mpa scenes figures")
        for name in scenes:
            sc = load_scene(resolve_scene(name))
            top_view(sc, out / f"{sc.id}_top.png")
            if sc.splats is not None:
                camera_sheet(sc, out / f"{sc.id}_cameras.png", height, width, step)
            typer.echo(f"wrote {out / sc.id}_*.png")
    except MPAError as exc:
        _fail(exc)


@scenes_app.command("build-demo")
def scenes_build_demo(
    out: Path = typer.Option(None, help="scenes root (default: the bundled scenes/ folder)"),
    seed: int = typer.Option(0, min=0, max=MAX_SEED, help="unused by the hand-built scenes; kept for the CLI contract"),
) -> None:
    """Rebuild the two hand-built demo scenes (each replaced only if it is a scene folder)."""
    from mpa.scene.builders import BUILDERS
    from mpa.scene.catalog import scenes_root
    from mpa.scene.io import write_scene

    root = out or scenes_root()
    for name, build in BUILDERS.items():
        write_scene(build(), root / "demo" / name)
        typer.echo(f"wrote {root / 'demo' / name}")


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


@app.command("eval")
def eval_cmd(
    agents: list[str] = typer.Option(None, "--agents", help="agent names (one or more values, or repeat the flag)"),
    preset: str = typer.Option(None, help="main, ablations, samples or guidance: the agents and splits of a table"),
    quick: bool = typer.Option(False, "--quick", help="a small version: 2 scenes per split, seed 0 only"),
    splits: list[str] = typer.Option(None, "--splits", help="scene splits: in_domain, unseen, safety_critical"),
    scenes: Path = typer.Option(None, help="a folder of scene folders instead of splits"),
    seeds: list[int] = typer.Option(
        [0, 1, 2], "--seeds", min=0, max=MAX_SEED, help="episode seeds (one or more values, or repeat the flag)"
    ),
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


@app.command("benchmark")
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


@app.command("reproduce")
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


@app.command("study")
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


if __name__ == "__main__":
    app()
