"""Scene pictures for people: a top view (lanes, reference route in red, agents in blue) and
a contact sheet of the six camera views at the start of the expert drive."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from mpa.geometry import box_corners
from mpa.render.canvas import canvas, write_png
from mpa.scene.model import Scene


def top_view(scene: Scene, path: str | Path, px_per_m: float = 3.0, margin: float = 25.0) -> Path:
    img, px = canvas(scene.route.min(0) - margin, scene.route.max(0) + margin, px_per_m)
    size = np.array([img.shape[1], img.shape[0]])

    for poly in scene.drivable_area:
        cv2.fillPoly(img, [px(poly)], (205, 205, 210), cv2.LINE_AA)
    if scene.splats is not None:  # buildings, vegetation, poles as dots
        from mpa.render.splats import SEMANTIC_COLORS, Semantic

        for cls in (Semantic.SIDEWALK, Semantic.BUILDING, Semantic.VEGETATION, Semantic.POLE, Semantic.PARKED_CAR):
            pts = px(scene.splats.means[scene.splats.semantic == cls][:, :2])
            ok = (pts[:, 0] >= 0) & (pts[:, 0] < size[0]) & (pts[:, 1] >= 0) & (pts[:, 1] < size[1])
            img[pts[ok, 1], pts[ok, 0]] = SEMANTIC_COLORS[cls]
    for lane in scene.lanes:
        cv2.polylines(img, [px(lane.centerline)], False, (150, 150, 155), 1, cv2.LINE_AA)
    cv2.polylines(img, [px(scene.route)], False, (220, 30, 30), 3, cv2.LINE_AA)
    for i, a in enumerate(scene.agents):
        if scene.agent_log_valid[i, 0]:
            r = scene.agent_log[i, 0]
            cv2.fillPoly(
                img, [px(box_corners(np.array([r[0], r[1], r[2], a.length, a.width])))], (40, 90, 220), cv2.LINE_AA
            )
    e = scene.ego_log[0]
    cv2.fillPoly(img, [px(box_corners(np.array([e[0], e[1], e[2], 3.0, 1.6])))], (20, 20, 20), cv2.LINE_AA)
    cv2.putText(
        img, f"{scene.id}: {scene.description}", (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (30, 30, 30), 1, cv2.LINE_AA
    )
    return write_png(Path(path), img)


def camera_sheet(scene: Scene, path: str | Path, height: int = 225, width: int = 400, step: int = 0) -> Path:
    """The six camera views of the ego at ``step`` of the expert log, in the rig's 2 x 3 layout."""
    from mpa.render.observer import SceneRenderer

    sr = SceneRenderer(scene)
    t = min(step, len(scene.ego_log) - 1)
    outs = sr.render(scene.ego_log[t], scene.agent_log[:, t], scene.agent_log_valid[:, t], height, width)
    order = [["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"], ["CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"]]
    rows = []
    for row in order:
        tiles = []
        for name in row:
            tile = outs[name].rgb.copy()
            cv2.putText(tile, name, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
            tiles.append(tile)
        rows.append(np.concatenate(tiles, 1))
    return write_png(Path(path), np.concatenate(rows, 0))
