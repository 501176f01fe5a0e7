"""Scene-building functions: each takes the viser server and (re)draws one layer under a
hierarchical node name (``/world/...`` for the static scene, ``/episode/...`` per step)."""

from __future__ import annotations

import numpy as np

from mpa.errors import InputError
from mpa.geometry import Box
from mpa.render.splats import GaussianCloud, covariances
from mpa.scene.model import Scene
from mpa_viz.frames import Frame

CLASS_COLORS = {
    "car": (60, 110, 230),
    "truck": (40, 80, 180),
    "bus": (40, 80, 180),
    "cyclist": (230, 160, 40),
    "pedestrian": (220, 60, 160),
}
EGO_COLOR = (240, 120, 20)
ROUTE_COLOR = (220, 30, 30)
LANE_COLOR = (150, 150, 160)
BASE_COLOR = (255, 255, 255)
CHOSEN_COLOR = (0, 230, 120)
MAX_SPLATS = 400_000


def score_colors(totals: np.ndarray) -> np.ndarray:
    """(K, 3) uint8 colours from low (red) through yellow to high (green) weighted scores."""
    if len(totals) == 0:
        return np.zeros((0, 3), np.uint8)
    t = np.asarray(totals, float)
    span = t.max() - t.min()
    x = (t - t.min()) / span if span > 1e-12 else np.full(len(t), 0.5)
    r = np.where(x < 0.5, 1.0, 2.0 * (1.0 - x))
    g = np.where(x < 0.5, 2.0 * x, 1.0)
    return (np.stack([r, g, np.full_like(x, 0.15)], -1) * 255).astype(np.uint8)


def yaw_wxyz(yaw: float) -> tuple[float, float, float, float]:
    return (float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2)))


def polyline_segments(line: np.ndarray, z: float) -> np.ndarray:
    """(N, 2) polyline -> (N-1, 2, 3) segments at height z (viser line segments)."""
    p = np.concatenate([line, np.full((len(line), 1), z)], 1)
    return np.stack([p[:-1], p[1:]], 1)


def splat_arrays(cloud: GaussianCloud, source: str = "splats") -> dict[str, np.ndarray]:
    """The arrays viser draws, checked: (N, 3) finite centers, (N, 3, 3) covariances, colours and
    opacities (an InputError naming ``source`` instead of NaN in the browser or a shape error)."""
    n = len(cloud)
    shapes = {"means": (n, 3), "scales": (n, 3), "quats": (n, 4), "opacity": (n,), "colors": (n, 3)}
    for key, shape in shapes.items():
        a = np.asarray(getattr(cloud, key))
        if a.shape != shape or not np.issubdtype(a.dtype, np.number):
            raise InputError(f"{source}: splat {key} of shape {a.shape} {a.dtype}, expected {shape} numbers")
    if len(cloud) > MAX_SPLATS:  # keep the browser responsive: a deterministic subsample
        cloud = cloud.select(np.linspace(0, len(cloud) - 1, MAX_SPLATS).astype(np.int64))
    with np.errstate(all="ignore"):
        out = {
            "centers": cloud.means.astype(np.float32),
            "covariances": covariances(cloud).astype(np.float32),
            "rgbs": np.clip(cloud.colors, 0.0, 1.0).astype(np.float32),
            "opacities": np.clip(cloud.opacity, 0.0, 1.0)[:, None].astype(np.float32),
        }
    for key, a in out.items():
        bad = int((~np.isfinite(a.reshape(len(a), -1))).any(1).sum())
        if bad:
            raise InputError(f"{source}: {bad} of {len(a)} splats have NaN or infinite {key}")
    return out


def add_splats(server, cloud: GaussianCloud, name: str = "/world/splats", source: str = "splats") -> None:
    server.scene.add_gaussian_splats(name, **splat_arrays(cloud, source))


#: how many of a scene's splats the browser draws: the browser renders every splat every frame,
#: and in software WebGL (no GPU) 90k splats made a Step take 16 s to show, 4k about 1.5 s
#: (docs/benchmarks.md); "full" is for a browser with a GPU
SPLAT_LEVELS = {"preview": 4_000, "full": None, "off": 0}


def preview_splats(cloud: GaussianCloud, count: int | None) -> GaussianCloud:
    """The ``count`` splats that cover most of the view (opacity x largest scale), in their
    original order; the whole cloud when ``count`` is None or not smaller."""
    if count is None or len(cloud) <= count:
        return cloud
    size = np.asarray(cloud.opacity, float).reshape(-1) * np.abs(np.asarray(cloud.scales, float)).max(-1)
    keep = np.sort(np.argsort(-size, kind="stable")[:count])
    return cloud.select(keep)


def add_static_scene(server, scene: Scene, show_splats: bool = True, splats: str = "preview") -> None:
    """Splats (a preview subset, all, or none: ``splats``; ground points without them), lanes and
    the route of a scene."""
    count = SPLAT_LEVELS[splats]
    if show_splats and scene.splats is not None and count != 0:
        add_splats(server, preview_splats(scene.splats, count))
    elif len(scene.ground_points):
        server.scene.add_point_cloud(
            "/world/ground", scene.ground_points[::4].astype(np.float32), (190, 190, 190), point_size=0.15
        )
    segs = [polyline_segments(lane.centerline, 0.05) for lane in scene.lanes]
    if segs:
        server.scene.add_line_segments(
            "/world/lanes", np.concatenate(segs).astype(np.float32), LANE_COLOR, thickness=0.08
        )
    server.scene.add_line_segments(
        "/world/route", polyline_segments(scene.route, 0.08).astype(np.float32), ROUTE_COLOR, thickness=0.25
    )


def update_boxes(server, frame: Frame) -> None:
    e = frame.ego_box
    server.scene.add_box(
        "/episode/ego",
        color=EGO_COLOR,
        dimensions=(e[4], e[3], e[5]),
        position=(e[0], e[1], e[5] / 2),
        wxyz=yaw_wxyz(e[6]),
    )
    for i, (box, ok) in enumerate(zip(frame.agent_boxes, frame.agent_valid)):
        name = f"/episode/agents/{i:03d}"
        if not ok:
            server.scene.add_box(name, dimensions=(0.01, 0.01, 0.01), visible=False)
            continue
        color = CLASS_COLORS.get(frame.agent_names[i], (120, 120, 120))
        server.scene.add_box(
            name,
            color=color,
            dimensions=(box[Box.L], box[Box.W], box[Box.H]),
            position=(box[Box.X], box[Box.Y], box[Box.H] / 2),
            wxyz=yaw_wxyz(box[Box.YAW]),
        )


INSPECT_COLOR = (255, 220, 0)


def update_plans(server, frame: Frame, shown: int | None = None, inspected: int = -1) -> None:
    """Base plan (white), candidates coloured by weighted score, the executed / best one
    highlighted, and the ego's trail."""
    z = 0.3
    server.scene.add_line_segments(
        "/episode/plans/base", polyline_segments(frame.base_world, z).astype(np.float32), BASE_COLOR, thickness=0.12
    )
    if len(frame.candidates_world):
        colors = score_colors(frame.totals)
        segs = np.concatenate([polyline_segments(c, z - 0.05) for c in frame.candidates_world])
        seg_colors = np.repeat(colors, frame.candidates_world.shape[1] - 1, axis=0)[:, None].repeat(2, 1)
        server.scene.add_line_segments("/episode/plans/candidates", segs.astype(np.float32), seg_colors, thickness=0.07)
        best = frame.chosen if frame.chosen >= 0 else frame.best
        if shown is not None and 0 <= shown < len(frame.candidates_world):
            best = shown
        server.scene.add_line_segments(
            "/episode/plans/chosen",
            polyline_segments(frame.candidates_world[best], z + 0.05).astype(np.float32),
            CHOSEN_COLOR,
            thickness=0.2,
        )
    if 0 <= inspected < len(frame.candidates_world):
        server.scene.add_line_segments(
            "/episode/plans/inspected",
            polyline_segments(frame.candidates_world[inspected], z + 0.1).astype(np.float32),
            INSPECT_COLOR,
            thickness=0.18,
        )
    else:
        server.scene.add_line_segments(
            "/episode/plans/inspected", np.zeros((1, 2, 3), np.float32), INSPECT_COLOR, thickness=0.01, visible=False
        )
    if len(frame.trail) > 1:
        server.scene.add_line_segments(
            "/episode/trail", polyline_segments(frame.trail, 0.1).astype(np.float32), EGO_COLOR, thickness=0.1
        )


def draw_frame(server, frame: Frame, shown: int | None = None, inspected: int = -1) -> None:
    """All per-step layers in one atomic update (no half-drawn frames in the browser)."""
    with server.atomic():
        update_boxes(server, frame)
        update_plans(server, frame, shown, inspected)


def colorbar_image(height: int = 16, width: int = 256) -> np.ndarray:
    """The candidates' colour scale (low -> high) as an image for the GUI."""
    row = score_colors(np.linspace(0, 1, width))
    return np.repeat(row[None], height, axis=0)
