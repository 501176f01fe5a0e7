"""Renderer benchmark (issue 3): six cameras on the largest bundled scene.

python -m bench.bench_render --seed 0
python -m bench.bench_render --seed 0 --part observation   # the batched policy observation only
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import typer

from mpa.render.observer import SceneRenderer
from mpa.scene.catalog import list_scenes
from mpa.scene.io import load_scene


def observation_per_world(repeats: int = 5) -> dict[str, float]:
    """The base policies' observation (six 48 x 84 cameras of the straight demo scene, 90k
    splats) rendered for B worlds in one ``render_worlds`` call: best-of-``repeats`` ms per world."""
    from mpa.scene.catalog import resolve_scene
    from mpa.sim.engine import Engine

    engine = Engine(load_scene(resolve_scene("straight_lead")))
    sr = SceneRenderer(engine.scene)
    out = {}
    for batch in (1, 8):
        state = engine.reset_worlds(list(range(batch)))
        sr.render_worlds(state, 48, 84)
        best = np.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            sr.render_worlds(state, 48, 84)
            best = min(best, time.perf_counter() - t0)
        out[f"B={batch}"] = 1e3 * best / batch
    return out


def main(
    seed: int = typer.Option(0, help="unused: rendering is deterministic"),
    out: Path = Path("bench/results_render.json"),
    part: str = typer.Option("all", help="all, or observation (only the batched 48 x 84 observation; no suite needed)"),
) -> None:
    if part == "observation":
        results = json.loads(out.read_text()) if out.is_file() else {}
        results["observation_48x84_ms_per_world"] = observation_per_world()
        out.write_text(json.dumps(results, indent=1))
        print(json.dumps(results["observation_48x84_ms_per_world"]))
        return
    paths = [Path(e["path"]) for e in list_scenes() if (Path(e["path"]) / "splats.ply").is_file()]
    if not paths:
        raise typer.BadParameter("no built scenes: run `mpa scenes build --seed 0` first")
    sizes = {p: (p / "splats.ply").stat().st_size for p in paths}
    largest = max(paths, key=sizes.get)
    scene = load_scene(largest)
    sr = SceneRenderer(scene)
    t = 8
    results = {"scene": scene.id, "gaussians": len(scene.splats)}
    for h, w in ((112, 200), (225, 400), (450, 800)):
        sr.render(scene.ego_log[t], scene.agent_log[:, t], scene.agent_log_valid[:, t], h, w)
        best = np.inf
        for _ in range(3):
            t0 = time.perf_counter()
            sr.render(scene.ego_log[t], scene.agent_log[:, t], scene.agent_log_valid[:, t], h, w)
            best = min(best, time.perf_counter() - t0)
        results[f"six_cameras_{h}x{w}_ms"] = 1e3 * best
    from mpa.render.cameras import rig_cameras
    from mpa.render.reference import render_reference

    cam = rig_cameras(scene.ego_log[t], 12, 20)[0]
    sub = scene.splats.select(np.linalg.norm(scene.splats.means[:, :2] - scene.ego_log[t, :2], axis=1) < 25.0)
    t0 = time.perf_counter()
    render_reference(cam, sub)
    results["reference_one_camera_12x20_ms"] = 1e3 * (time.perf_counter() - t0)
    results["reference_gaussians"] = len(sub)
    results["observation_48x84_ms_per_world"] = observation_per_world()
    out.write_text(json.dumps(results, indent=1))
    for k, v in results.items():
        print(f"{k:<36} {v}")


if __name__ == "__main__":
    typer.run(main)
