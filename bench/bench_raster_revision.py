"""The compiled rasterizer against its version at another git revision: the same images, bit for
bit, on frames of built scenes, and the compositing time of both (calls interleaved, so a busy
machine slows both alike; the ratio of medians is the figure to read).

python -m bench.bench_raster_revision --against 5fc0ddc --scenes 10 --seed 0
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import typer

from mpa.render import _raster_kernel as K
from mpa.render.cameras import NUSCENES_RIG, rig_cameras
from mpa.render.observer import SceneRenderer
from mpa.render.splats import NUM_CLASSES
from mpa.scene.catalog import list_scenes
from mpa.scene.io import load_scene

KERNEL = "mpa/render/_raster_kernel.py"


def kernel_at(revision: str, folder: Path):
    """The rasterizer module as it was at ``revision`` (compiled afresh, not cached)."""
    source = subprocess.run(["git", "show", f"{revision}:{KERNEL}"], check=True, capture_output=True, text=True).stdout
    path = folder / "kernel_at_revision.py"
    path.write_text(source.replace("cache=True", "cache=False"))
    spec = importlib.util.spec_from_file_location("kernel_at_revision", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def tile_inputs(renderer, frames, width: int, height: int):
    rows, rows_sem, view_start = renderer._visible_rows(frames, width, height)
    start, lists = K.bin_tiles(view_start, rows, width, height)
    packed, packed_sem = np.empty((len(lists), K.ROW)), np.empty(len(lists), np.int64)
    K.pack(lists, rows, rows_sem, packed, packed_sem)
    return start, packed, packed_sem


def main(
    against: str = typer.Option(..., help="the git revision whose rasterizer to compare with"),
    scenes: int = typer.Option(10, help="built scenes to draw frames from"),
    frames_per_scene: int = typer.Option(4),
    repeats: int = typer.Option(5, help="timed calls of each version per frame"),
    seed: int = typer.Option(0, help="which scenes and frames"),
    out: Path = Path("bench/results_raster_revision.json"),
) -> None:
    built = [e for e in list_scenes() if (Path(e["path"]) / "splats.ply").is_file()]
    if not built:
        raise typer.BadParameter("no built scenes: run `mpa scenes build --seed 0` first")
    rng = np.random.default_rng(seed)
    picked = [built[i] for i in rng.choice(len(built), min(scenes, len(built)), replace=False)]
    times: dict[str, list[float]] = {"revision": [], "now": []}
    checked = 0
    with tempfile.TemporaryDirectory() as tmp:
        old = kernel_at(against, Path(tmp))
        for entry in picked:
            scene = load_scene(Path(entry["path"]))
            sr = SceneRenderer(scene)
            for t in rng.choice(scene.ego_log.shape[0], frames_per_scene, replace=False):
                dynamic = sr.dynamic(scene.agent_log[:, t], scene.agent_log_valid[:, t])
                for h, w in ((48, 84), (112, 200)):
                    cams = rig_cameras(np.asarray(scene.ego_log[t, :3], float), h, w, NUSCENES_RIG)
                    args = (*tile_inputs(sr.renderer, [(cams, dynamic)], w, h), len(cams), NUM_CLASSES, w, h)
                    args = (*args, sr.renderer.background)
                    for a, b in zip(old.rasterize(*args), K.rasterize(*args)):
                        if not (a.dtype == b.dtype and np.array_equal(a.view(np.uint8), b.view(np.uint8))):
                            raise SystemExit(f"{entry['id']} step {t} {h}x{w}: the images differ")
                    checked += 1
                    if h != 48:
                        continue
                    for _ in range(repeats):  # the policies' observation size
                        for name, fn in (("revision", old.rasterize), ("now", K.rasterize)):
                            t0 = time.perf_counter()
                            fn(*args)
                            times[name].append(time.perf_counter() - t0)
            print(f"{entry['id']}: identical", flush=True)
    med = {k: 1e3 * float(np.median(v)) for k, v in times.items()}
    result = {
        "against": against,
        "frames_identical": checked,
        "rasterize_48x84_six_cameras_median_ms": med,
        "speedup": med["revision"] / med["now"],
    }
    out.write_text(json.dumps(result, indent=1))
    print(json.dumps(result))


if __name__ == "__main__":
    typer.run(main)
