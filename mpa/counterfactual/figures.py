"""Counterfactual fans (reference in red, branches in orange, other agents in blue) and
dataset statistics (counts per mode, return histograms, rejections per filter) as PNGs."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from mpa.counterfactual.shards import load_manifest, read_shard
from mpa.errors import InputError, MPAError
from mpa.geometry import box_corners, ego_to_world
from mpa.render.canvas import canvas, write_png


def scene_for_shard(data_dir: str | Path, sid: str, entry: dict | None = None):
    """(scene, None) for the shard of scene ``sid``, or (None, why) when it cannot be found.

    From the dataset's provenance: the scene folder recorded in the manifest (or in the shard),
    if it still holds the scene of this id; otherwise the bundled scene of this id."""
    from mpa.scene.catalog import list_scenes
    from mpa.scene.io import load_scene

    if entry is None:
        entry = load_manifest(data_dir)["shards"].get(sid, {})
    candidates, why = [], []
    if isinstance(entry.get("scene_dir"), str):
        candidates.append(Path(entry["scene_dir"]))
    else:
        try:
            attrs, _ = read_shard(data_dir, sid, names=())
            if isinstance(attrs.get("scene_dir"), str):
                candidates.append(Path(attrs["scene_dir"]))
        except MPAError as exc:
            why.append(str(exc))
    try:
        candidates += [Path(e["path"]) for e in list_scenes() if e["id"] == sid]
    except (MPAError, OSError) as exc:
        why.append(f"bundled scenes unavailable ({exc})")
    for folder in candidates:
        if not (folder / "scene.json").is_file():
            why.append(f"{folder}: no scene folder there")
            continue
        try:
            scene = load_scene(folder)
        except MPAError as exc:
            why.append(str(exc))
            continue
        if scene.id != sid:
            why.append(f"{folder} now holds scene {scene.id!r}")
            continue
        return scene, None
    return None, "; ".join(why) or "no scene folder recorded and no bundled scene of this id"


def fan(data_dir: str | Path, scene, out: str | Path, frame: int | None = None, px_per_m: float = 6.0) -> Path:
    names = ("states/ego",) + tuple(f"transitions/{k}" for k in ("state", "plan", "frame", "collided"))
    _, arrays = read_shard(data_dir, scene.id, names=names)
    tr = {k: arrays[f"transitions/{k}"] for k in ("state", "plan", "frame", "collided")}
    ego = arrays["states/ego"]
    frames = np.unique(tr["frame"])
    if not len(frames):
        raise InputError(f"the shard of scene {scene.id!r} holds no transitions: no fan to draw")
    if frame is not None and frame not in frames:
        raise InputError(f"frame {frame} of scene {scene.id!r} is not a reference frame ({frames.tolist()})")
    f0 = int(frames[0] if frame is None else frame)
    if f0 >= len(scene.ego_log):
        raise InputError(f"frame {f0} lies beyond the drive of scene {scene.id!r}: is this the shard's scene?")
    sel = tr["frame"] == f0
    poses = ego[tr["state"][sel], :3]
    worlds = ego_to_world(tr["plan"][sel], poses)
    pts = np.concatenate([worlds.reshape(-1, 2), scene.ego_log[f0 : f0 + 16, :2]])
    img, px = canvas(pts.min(0) - 12.0, pts.max(0) + 12.0, px_per_m)

    for poly in scene.drivable_area:
        cv2.fillPoly(img, [px(poly)], (210, 210, 214), cv2.LINE_AA)
    for w, pose, hit in zip(worlds, poses, tr["collided"][sel]):
        cv2.polylines(
            img, [px(np.vstack([pose[:2], w]))], False, (150, 60, 60) if hit else (250, 150, 40), 1, cv2.LINE_AA
        )
    cv2.polylines(img, [px(scene.ego_log[f0 : f0 + 16, :2])], False, (220, 30, 30), 3, cv2.LINE_AA)
    for i, a in enumerate(scene.agents):
        if scene.agent_log_valid[i, f0]:
            r = scene.agent_log[i, f0]
            cv2.fillPoly(
                img, [px(box_corners(np.array([r[0], r[1], r[2], a.length, a.width])))], (40, 90, 220), cv2.LINE_AA
            )
    cv2.putText(
        img,
        f"{scene.id} frame {f0}: {int(sel.sum())} branches",
        (8, 18),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.45,
        (30, 30, 30),
        1,
        cv2.LINE_AA,
    )
    return write_png(Path(out), img)


def statistics(data_dir: str | Path, out: str | Path) -> dict:
    """Counts per mode, the histogram of the summed returns and rejections per filter; PNG + dict."""
    from mpa.counterfactual.shards import load_shards

    data_dir = Path(data_dir)
    m = load_manifest(data_dir)
    d = load_shards(data_dir)
    mode = d["mode"].astype(np.int64)
    top = mode.max(0) + 1 if len(mode) else (0, 0)
    counts = np.zeros((max(3, int(top[0])), max(7, int(top[1]))), np.int64)
    np.add.at(counts, (mode[:, 0], mode[:, 1]), 1)
    totals = d["returns"].sum(1)
    hist, edges = np.histogram(totals, bins=24)
    rej_lat = sum(v["rejected_lateral"] for v in m["shards"].values())
    rej_rew = sum(v["rejected_reward"] for v in m["shards"].values())
    collided = int(d["collided"].sum())
    augment = m.get("config", {}).get("augment", {})
    rotations = augment.get("rotations_deg", [-5.0, 0.0, 5.0])
    scales = augment.get("scales", [0.1, 0.4, 0.7, 1.0, 1.3, 1.6, 2.0])
    _statistics_figure(counts, rotations, scales, hist, edges, len(totals), (rej_lat, rej_rew, collided), Path(out))
    return {
        "per_mode": counts.tolist(),
        "return_hist": hist.tolist(),
        "return_edges": edges.tolist(),
        "rejected_lateral": rej_lat,
        "rejected_reward": rej_rew,
        "collided": collided,
        "transitions": int(len(totals)),
    }


def _statistics_figure(counts, rotations, scales, hist, edges, n, rejected, out: Path):
    """The PNG of :func:`statistics`: transitions per augmentation (rotation x scale, with their
    values as ticks; an on-policy dataset's own candidates, labelled apart, are counted in the
    caption) and the histogram of the summed T-step returns, on labelled axes."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from mpa.storage.atomic import atomic_path

    grid = counts[: len(rotations), : len(scales)]
    others = int(counts.sum() - grid.sum())  # an agent's own candidates (mpa.counterfactual.onpolicy)
    fig = Figure(figsize=(9.0, 3.4), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    left, right = fig.subplots(1, 2)
    image = left.imshow(grid, cmap="Blues", aspect="auto", vmin=0)
    for (r, c), v in np.ndenumerate(grid):
        dark = v > 0.6 * max(grid.max(), 1)
        left.text(c, r, str(v), ha="center", va="center", fontsize=8, color="white" if dark else "black")
    left.set_xticks(range(len(scales)), [f"{x:g}" for x in scales], fontsize=8)
    left.set_yticks(range(len(rotations)), [f"{x:+g}" for x in rotations], fontsize=8)
    left.set_xlabel("scale of the base plan")
    left.set_ylabel("rotation [deg]")
    left.set_title("transitions per augmentation", fontsize=10)
    fig.colorbar(image, ax=left, shrink=0.8)
    right.stairs(hist, edges, fill=True, color="#f0962a")
    right.set_xlabel("sum of the four principles' T-step returns")
    right.set_ylabel("transitions")
    right.set_title("returns", fontsize=10)
    right.grid(alpha=0.3)
    lateral, reward, collided = rejected
    caption = f"{n} transitions; rejected: lateral {lateral}, reward {reward}; kept colliding {collided}"
    if others:
        caption += f"; {others} of the agent's own candidates (not augmentations)"
    fig.supxlabel(caption, fontsize=9)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png")
    return fig
