"""``mpa counterfactual`` and ``mpa dataset``: the counterfactual data and the expert datasets."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from mpa.checks import MAX_SEED
from mpa.cli.common import _fail
from mpa.errors import MPAError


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


def counterfactual_stats(
    data: Path = typer.Argument(..., help="a generated counterfactual folder"),
    out: Path = typer.Option(Path("out/counterfactual"), help="where the PNGs go"),
    fans: int = typer.Option(3, min=0, max=1000, help="fans to draw (one per shard)"),
    seed: int = typer.Option(0, min=0, max=MAX_SEED, help="deterministic; accepted so every command takes --seed"),
) -> None:
    """Dataset statistics and counterfactual fans as PNGs."""
    from mpa.counterfactual.figures import fan, scene_for_shard, statistics
    from mpa.counterfactual.shards import load_manifest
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
