"""Counterfactual fans (reference in red, branches in orange, other agents in blue) and
dataset statistics (counts per mode, return histograms, rejections per filter) as PNGs."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from mpa.counterfactual.generate import SHARDS
from mpa.geometry import box_corners, ego_to_world
from mpa.records.canvas import canvas, write_png


def fan(data_dir: str | Path, scene, out: str | Path, frame: int | None = None, px_per_m: float = 6.0) -> Path:
    import zarr

    root = zarr.open_group(str(Path(data_dir) / SHARDS / scene.id), mode="r")
    tr = {k: np.asarray(root[f"transitions/{k}"][:]) for k in ("state", "plan", "frame", "collided")}
    ego = np.asarray(root["states/ego"][:])
    frames = np.unique(tr["frame"])
    f0 = frames[0] if frame is None else frame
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
    """Counts per mode, weighted-return histogram and rejections per filter; PNG + dict."""
    from mpa.counterfactual.generate import load_shards

    data_dir = Path(data_dir)
    m = json.loads((data_dir / "manifest.json").read_text())
    d = load_shards(data_dir)
    counts = np.zeros((3, 7), np.int64)
    for r, s in d["mode"]:
        counts[r, s] += 1
    totals = d["returns"].sum(1)
    hist, edges = np.histogram(totals, bins=24)
    rej_lat = sum(v["rejected_lateral"] for v in m["shards"].values())
    rej_rew = sum(v["rejected_reward"] for v in m["shards"].values())
    collided = int(d["collided"].sum())
    w, h = 760, 300
    img = np.full((h, w, 3), 255, np.uint8)
    cmax = counts.max() or 1
    for r in range(3):
        for s in range(7):
            x0, y0 = 20 + s * 44, 40 + r * 70
            v = int(200 * (1 - counts[r, s] / cmax)) + 40
            cv2.rectangle(img, (x0, y0), (x0 + 40, y0 + 60), (v, v, 255), -1)
            cv2.putText(
                img, str(counts[r, s]), (x0 + 3, y0 + 35), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1, cv2.LINE_AA
            )
    cv2.putText(
        img,
        "count per mode (rows: rotation -5/0/+5 deg; cols: scale 0.1..2.0)",
        (20, 25),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.38,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    hmax = hist.max() or 1
    for i, c in enumerate(hist):
        x0 = 360 + i * 15
        cv2.rectangle(img, (x0, 250 - int(190 * c / hmax)), (x0 + 12, 250), (240, 150, 40), -1)
    cv2.putText(
        img,
        f"weighted T-step return: {edges[0]:.1f} .. {edges[-1]:.1f}",
        (360, 25),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.38,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    cv2.putText(
        img,
        f"rejected: lateral {rej_lat}, reward {rej_rew}; kept colliding {collided}; transitions {len(totals)}",
        (20, 285),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.42,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    write_png(Path(out), img)
    return {
        "per_mode": counts.tolist(),
        "return_hist": hist.tolist(),
        "return_edges": edges.tolist(),
        "rejected_lateral": rej_lat,
        "rejected_reward": rej_rew,
        "collided": collided,
        "transitions": int(len(totals)),
    }
