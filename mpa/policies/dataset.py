"""The expert dataset (zarr): six camera images, ego features, the expert's next 6 waypoints
and ground truth for auxiliary losses (BEV raster, agent boxes, lane pieces).

    DATA.zarr/
      images (N, 6, H, W, 3) uint8   ego (N, EGO_DIM) f4      target (N, 6, 2) f4
      bev (N, C, 32, 32) uint8        agents (N, 8, 7) f4      lanes (N, 8, 4, 2) f4
      scene (N,) i4  frame (N,) i4    attrs: scenes, split, image_hw, stride, seed
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from mpa.errors import FormatError, InputError
from mpa.policies import features as F

BEV_SIZE, BEV_RES = 32, 1.5


def drive_length(ego_log: np.ndarray) -> int:
    """Rows of the expert drive before the log is padded with its last row."""
    moved = np.any(np.abs(np.diff(ego_log, axis=0)) > 1e-9, axis=1)
    return int(np.flatnonzero(moved)[-1] + 2) if moved.any() else 1


def scene_samples(scene, image_hw=(48, 84), stride: int = 2):
    """Yield the samples of one scene (dicts of arrays)."""
    from mpa.render.observer import SceneRenderer
    from mpa.sim.engine import Engine
    from mpa.sim.observers import BEVRasterObserver

    eng = Engine(scene)
    bev_obs = BEVRasterObserver(BEV_SIZE, BEV_RES)
    renderer = SceneRenderer(scene) if scene.splats is not None else None
    lanes = F.lane_pieces(scene.lanes)
    log = scene.ego_log
    n = drive_length(log)
    dt = scene.dt
    state0 = eng.reset(1, seed=0)
    for t in range(0, n - 2 * F.HORIZON, stride):
        pose = log[t, :3]
        hist = np.stack([log[max(t - 2 * k, 0), :3] for k in range(F.HISTORY, 0, -1)] + [pose])
        v = log[t, 3]
        a = (log[t, 3] - log[max(t - 1, 0), 3]) / dt
        yr = np.angle(np.exp(1j * (log[t, 2] - log[max(t - 1, 0), 2]))) / dt
        ego = F.ego_features(hist, v, a, yr, scene.speed_limit, eng.ctx.route, eng.ctx.route_cum)
        future = log[t + 2 : t + 2 * F.HORIZON + 1 : 2, :2]
        from mpa.geometry import world_to_ego

        target = world_to_ego(future[None], pose[None])[0].astype(np.float32)
        agents_t = scene.agent_log[:, t]
        valid_t = scene.agent_log_valid[:, t]
        st = state0.replace(
            ego=np.array([[*pose, v, 0.0]]), agents=agents_t[None].copy(), agent_valid=valid_t[None].copy()
        )
        bev = bev_obs.observe(eng, st)
        boxes = (
            np.c_[agents_t[:, :3], eng.ctx.agents.length, eng.ctx.agents.width]
            if scene.num_agents
            else np.zeros((0, 5))
        )
        if renderer is not None:
            outs = renderer.render(log[t], agents_t, valid_t, *image_hw)
            images = np.stack([o.rgb for o in outs.values()])
        else:
            images = np.zeros((6, *image_hw, 3), np.uint8)
        yield {
            "images": images,
            "ego": ego,
            "target": target,
            "bev": bev,
            "agents": F.agent_targets(pose, boxes, valid_t),
            "lanes": F.lane_targets(pose, lanes),
            "frame": t,
        }


def build_dataset(
    scene_dirs: list[Path],
    out: str | Path,
    image_hw=(48, 84),
    stride: int = 2,
    seed: int = 0,
    split: str = "train",
    progress=None,
) -> Path:
    import zarr

    from mpa.scene.io import load_scene

    if not scene_dirs:
        raise InputError("no scenes to build a dataset from")
    out = Path(out)
    tmp = out.parent / f".tmp-{out.name}"
    shutil.rmtree(tmp, ignore_errors=True)
    root = zarr.open_group(str(tmp), mode="w")
    arrays = {}
    ids = []
    count = 0
    for si, folder in enumerate(scene_dirs):
        scene = load_scene(folder)
        ids.append(scene.id)
        rows = list(scene_samples(scene, image_hw, stride))
        if progress:
            progress()
        if not rows:
            continue
        batch = {k: np.stack([r[k] for r in rows]) for k in rows[0]}
        batch["scene"] = np.full(len(rows), si, np.int32)
        batch["frame"] = batch["frame"].astype(np.int32)
        for k, v in batch.items():
            if k not in arrays:
                arrays[k] = root.create_array(k, shape=(0, *v.shape[1:]), chunks=(256, *v.shape[1:]), dtype=v.dtype)
            arrays[k].append(v)
        count += len(rows)
    root.attrs.update(
        {
            "format": "mpa-expert-dataset/1",
            "scenes": ids,
            "split": split,
            "image_hw": list(image_hw),
            "stride": stride,
            "seed": seed,
            "samples": count,
        }
    )
    shutil.rmtree(out, ignore_errors=True)
    tmp.rename(out)
    return out


REQUIRED = ("images", "ego", "target", "bev", "agents", "lanes", "scene", "frame")


def load_dataset(path: str | Path) -> dict[str, np.ndarray]:
    import zarr

    path = Path(path)
    if not path.exists():
        raise FormatError(path, None, "dataset not found")
    try:
        root = zarr.open_group(str(path), mode="r")
    except Exception as exc:
        raise FormatError(path, None, f"not a zarr dataset ({exc})") from exc
    out = {}
    for k in REQUIRED:
        if k not in root:
            raise FormatError(path, k, "missing array")
        out[k] = np.asarray(root[k][:])
    if out["ego"].shape[1] != F.EGO_DIM:
        raise FormatError(path, "ego", f"expected {F.EGO_DIM} features, got {out['ego'].shape[1]}")
    out["attrs"] = dict(root.attrs)
    return out
