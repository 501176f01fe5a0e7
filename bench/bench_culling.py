"""What chunk culling saves the renderer: the six 48 x 84 cameras along a scene's ego log, with
and without ``SplatRenderer(cull_chunks=...)``, alternated, in CPU seconds of one thread; and
the share of the splat projections the chunks leave out.

    python -m bench.bench_culling --scene scenes/suite/A_curve_300001 --seed 0
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import typer


def measure(scene_dir: Path, repeats: int, frames: int, seed: int) -> dict:
    import numpy as np

    from mpa.render import _raster_kernel as K
    from mpa.render.cameras import NUSCENES_RIG, rig_cameras
    from mpa.render.rasterizer import NEAR, SplatRenderer, packed_covariances
    from mpa.scene.io import load_scene

    scene = load_scene(scene_dir)
    rng = np.random.default_rng(seed)
    at = rng.choice(len(scene.ego_log), size=min(frames, len(scene.ego_log)), replace=False)
    poses = [(np.asarray(scene.ego_log[t, :3], float), None) for t in sorted(at)]
    culled, full = SplatRenderer(scene.splats), SplatRenderer(scene.splats, cull_chunks=False)
    for r in (culled, full):
        r.render_rigs(poses[:1], 48, 84)  # compiles the kernels
    seconds = {"culled": [], "full": []}
    for _ in range(repeats):
        for name, r in (("culled", culled), ("full", full)):
            t0 = time.process_time()
            r.render_rigs(poses, 48, 84)
            seconds[name].append((time.process_time() - t0) / len(poses))
    # projections: all splats per camera without chunks, the kept chunks' splats with them
    cov = packed_covariances(scene.splats)
    n = len(scene.splats)
    radius = np.empty(n, np.int64)
    scratch = (np.empty((n, 2)), np.empty(n), np.empty((n, 3)))
    kept = visible = 0
    for pose, _ in poses:
        for cam in rig_cameras(pose, 48, 84, NUSCENES_RIG):
            view = (np.ascontiguousarray(cam.R), np.ascontiguousarray(cam.t), cam.fx, cam.fy, cam.cx, cam.cy)
            kept += len(culled._chunks.rows_in_view(*view, 84, 48, NEAR))
            K.project(scene.splats.means, cov, *view, 84, 48, NEAR, scratch[0], scratch[1], scratch[2], radius)
            visible += int((radius > 0).sum())
    projections = n * len(poses) * len(NUSCENES_RIG)
    median = {k: float(np.median(v)) for k, v in seconds.items()}
    return {
        "scene": scene.id,
        "splats": n,
        "chunks": len(culled._chunks.radii),
        "frames": len(poses),
        "repeats": repeats,
        "ms_per_frame": {k: round(1e3 * v, 2) for k, v in median.items()},
        "speedup": round(median["full"] / median["culled"], 3),
        "projected_share": round(kept / projections, 3),
        "visible_share": round(visible / projections, 3),
    }


def main(
    scene: Path = typer.Option(..., help="a scene folder with splats (e.g. scenes/suite/A_curve_300001)"),
    repeats: int = typer.Option(7, min=1),
    frames: int = typer.Option(8, min=1),
    out: Path = typer.Option(Path(__file__).with_name("results_culling.json")),
    seed: int = typer.Option(0, help="which frames of the ego log are rendered"),
) -> None:
    from mpa.threads import configure

    configure(1)
    result = measure(scene, repeats, frames, seed)
    from mpa.storage.atomic import write_text

    write_text(out, json.dumps(result, indent=1))
    print(json.dumps(result))


if __name__ == "__main__":
    typer.run(main)
