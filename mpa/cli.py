"""The ``mpa`` command line."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import typer

from mpa.errors import MPAError

app = typer.Typer(add_completion=False, no_args_is_help=True, help="MPA: closed-loop simulation, scoring and scenes.")
sim_app = typer.Typer(no_args_is_help=True, help="Closed-loop simulation.")
scenes_app = typer.Typer(no_args_is_help=True, help="Benchmark scenes.")
app.add_typer(sim_app, name="sim")
app.add_typer(scenes_app, name="scenes")


def _fail(exc: Exception) -> None:
    typer.echo(f"error: {exc}", err=True)
    raise typer.Exit(2)


@sim_app.command("run")
def sim_run(
    scene: str = typer.Option("straight_lead", help="scene folder or bundled scene id"),
    agent: str = typer.Option("route-follower", help="agent name"),
    seed: int = typer.Option(0, help="random seed (traffic jitter)"),
    out: Path = typer.Option(Path("out/episode"), help="output folder for the record"),
    export_hugsim: bool = typer.Option(False, "--export-hugsim", help="also write OUT/hugsim/ in HUGSIM's format"),
    max_steps: int = typer.Option(200, help="episode step limit"),
) -> None:
    """Run one closed-loop episode; write the record, OUT/metrics.json and OUT/episode.png."""
    from rich.progress import Progress

    from mpa.agents import make_agent
    from mpa.config import SimConfig
    from mpa.records.atomic import write_text
    from mpa.records.hugsim_format import write_hugsim
    from mpa.scene.catalog import resolve_scene
    from mpa.scene.io import load_scene
    from mpa.sim.runner import run_episode

    try:
        sc = load_scene(resolve_scene(scene))
        driver = make_agent(agent)
        cfg = SimConfig(max_steps=max_steps)
        with Progress(transient=True, disable=not sys.stderr.isatty()) as bar:
            task = bar.add_task(f"{sc.id} / {agent}", total=max_steps)
            rec = run_episode(
                sc, driver, seed=seed, config=cfg, agent_name=agent, progress=lambda n: bar.advance(task, n)
            )
        rec.meta["path"] = str(out)
        rec.save(out)
        t0 = time.perf_counter()
        from mpa.metrics.hugsim import score_episode

        metrics = score_episode(rec.to_scoring()).as_dict()
        metrics["seconds"] = time.perf_counter() - t0
        write_text(out / "metrics.json", json.dumps(metrics))
        from mpa.records.figures import render_episode_png

        render_episode_png(rec, sc, out / "episode.png")
        if export_hugsim:
            write_hugsim(
                out / "hugsim", rec.hugsim_frames(), rec.arrays["ground_points"], rec.arrays["obstacle_points"]
            )
    except (MPAError, KeyError) as exc:
        _fail(exc)
    typer.echo(
        json.dumps(
            {"scene": sc.id, "agent": agent, "steps": rec.num_steps, "termination": rec.meta["termination"], **metrics}
        )
    )


@app.command("score")
def score(
    folder: Path = typer.Argument(..., help="episode record folder (or HUGSIM folder with --hugsim)"),
    hugsim: bool = typer.Option(
        False, "--hugsim", help="FOLDER is in HUGSIM's format (data.pkl, ground.ply, scene.ply)"
    ),
    as_json: bool = typer.Option(False, "--json", help="print one JSON line"),
    seed: int = typer.Option(0, help="scoring is deterministic; accepted so every command takes --seed"),
) -> None:
    """Score an episode with HUGSIM's metrics (x100)."""
    from mpa.metrics.hugsim import score_episode
    from mpa.records.episode import EpisodeRecord
    from mpa.records.hugsim_format import episode_from_hugsim

    try:
        ep = episode_from_hugsim(folder) if hugsim else EpisodeRecord.load(folder).to_scoring()
        t0 = time.perf_counter()
        result = score_episode(ep).as_dict()
        result["seconds"] = time.perf_counter() - t0
    except MPAError as exc:
        _fail(exc)
    if as_json:
        typer.echo(json.dumps(result))
    else:
        for k, v in result.items():
            typer.echo(f"{k:>8}: {v:.4f}")


@scenes_app.command("list")
def scenes_list(
    as_json: bool = typer.Option(False, "--json", help="print JSON"),
    seed: int = typer.Option(0, help="listing is deterministic; accepted so every command takes --seed"),
) -> None:
    """List the bundled scenes."""
    from mpa.scene.catalog import list_scenes

    try:
        entries = list_scenes()
    except MPAError as exc:
        _fail(exc)
    if as_json:
        typer.echo(json.dumps(entries))
    else:
        for e in entries:
            typer.echo(f"{e['id']:<24} {e['split']:<8} {e['path']}")


@scenes_app.command("build-demo")
def scenes_build_demo(
    out: Path = typer.Option(None, help="scenes root (default: the bundled scenes/ folder)"),
    seed: int = typer.Option(0, help="unused by the hand-built scenes; kept for the CLI contract"),
) -> None:
    """Rebuild the two hand-built demo scenes."""
    from mpa.scene.builders import BUILDERS
    from mpa.scene.catalog import scenes_root
    from mpa.scene.io import save_scene

    root = out or scenes_root()
    for name, build in BUILDERS.items():
        save_scene(build(), root / "demo" / name)
        typer.echo(f"wrote {root / 'demo' / name}")


if __name__ == "__main__":
    app()
