"""``mpa sim run``, ``mpa agent serve-hugsim``, ``mpa viz``, ``mpa record`` and ``mpa score``: single episodes, the
HUGSIM bridge, the viewer, record export and scoring."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import typer

from mpa.checks import MAX_SEED
from mpa.cli.common import _fail, _weights
from mpa.errors import MPAError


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
