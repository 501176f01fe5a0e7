"""``mpa scenes``: the benchmark suite, the CommonRoad import, scene figures and the demo scenes."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from mpa.checks import MAX_SEED
from mpa.cli.common import _fail
from mpa.errors import MPAError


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
