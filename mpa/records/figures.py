"""Bird's-eye PNG of an episode: map, route, ego and agent trails, plans, final boxes."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from mpa.geometry import box_corners, ego_to_world, planar_of
from mpa.records.episode import EpisodeRecord
from mpa.render.canvas import canvas, write_png
from mpa.scene.model import Scene


def _bgr(rgb: tuple[int, int, int]) -> tuple[int, int, int]:
    return rgb[::-1]  # OpenCV draws in BGR


BG = _bgr((240, 244, 246))
ROAD = _bgr((204, 210, 214))
LANE = _bgr((160, 165, 170))
ROUTE = _bgr((80, 170, 80))
EGO = _bgr((30, 90, 200))
PLAN = _bgr((60, 160, 230))
CAR = _bgr((200, 70, 60))
PED = _bgr((160, 60, 160))
COLLIDE = _bgr((20, 20, 20))


def render_episode_png(
    record: EpisodeRecord, scene: Scene, path: str | Path, px_per_m: float = 4.0, margin: float = 15.0
) -> Path:
    a = record.arrays
    ego = a.ego_state
    pts = [scene.route, ego[:, :2]]
    lo = np.min([p.min(0) for p in pts], 0) - margin
    hi = np.max([p.max(0) for p in pts], 0) + margin
    scale = px_per_m * (2 if ((hi - lo) * px_per_m).max() < 600 else 1)
    img, px = canvas(lo, hi, scale, BG)

    for poly in scene.drivable_area:
        cv2.fillPoly(img, [px(poly)], ROAD, cv2.LINE_AA)
    for lane in scene.lanes:
        cv2.polylines(img, [px(lane.centerline)], False, LANE, 1, cv2.LINE_AA)
    cv2.polylines(img, [px(scene.route)], False, ROUTE, 3, cv2.LINE_AA)
    valid = a.agent_valid.astype(bool)
    for j, name in enumerate(record.agent_names):
        tr = a.agent_boxes[valid[:, j], j, :2]
        if len(tr) > 1:
            cv2.polylines(img, [px(tr)], False, PED if name == "pedestrian" else CAR, 1, cv2.LINE_AA)
    step = max(len(ego) // 12, 1)
    for t in range(0, len(ego), step):
        world = ego_to_world(a.plan[t][None], ego[t, :3][None])[0]
        cv2.polylines(img, [px(np.vstack([ego[t, :2], world]))], False, PLAN, 1, cv2.LINE_AA)
    cv2.polylines(img, [px(ego[:, :2])], False, EGO, 2, cv2.LINE_AA)
    last = len(ego) - 1
    for j, name in enumerate(record.agent_names):
        if valid[last, j]:
            b = a.agent_boxes[last, j]
            cv2.fillPoly(
                img,
                [px(box_corners(planar_of(b)))],
                PED if name == "pedestrian" else CAR,
                cv2.LINE_AA,
            )
    eb = a.ego_box[last]
    colour = COLLIDE if a.collision[last] else EGO
    cv2.fillPoly(img, [px(box_corners(planar_of(eb)))], colour, cv2.LINE_AA)
    m = record.meta.get("metrics", {})
    lines = [
        f"{scene.id}  agent={record.meta.get('agent')}  seed={record.meta.get('seed')}"
        f"  {record.meta.get('termination')}",
        "  ".join(f"{k.upper()} {m[k]:.1f}" for k in ("rc", "nc", "dac", "ttc", "com", "hdscore") if k in m),
    ]
    for i, text in enumerate(lines):
        cv2.putText(img, text, (10, 22 + 20 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (40, 40, 40), 1, cv2.LINE_AA)
    return write_png(path, img, rgb=False)
