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
CHOSEN_COLOR = (0, 230, 120)  # the best candidate under the current weights
PREVIOUS_COLOR = (0, 200, 255)  # the best one before the last weight change moved it
EXECUTED_COLOR = EGO_COLOR  # what the agent drove at this step, where the choice differs
MAX_SPLATS = 400_000


# candidate ramp, worst -> best: navy, violet, pink (none of the marker colours: white base,
# green choice, cyan previous choice, orange executed, yellow inspected)
RANK_RAMP = np.array([(40, 50, 120), (150, 60, 190), (255, 90, 170)], float)


def rank_colors(totals: np.ndarray) -> np.ndarray:
    """(K, 3) uint8 colours of candidates by their rank among this step's totals (worst navy,
    best pink; equal totals share a colour). By rank, not value: one candidate far below the
    rest cannot squeeze the others into one colour, and any change of order shows."""
    t = np.asarray(totals, float)
    if len(t) == 0:
        return np.zeros((0, 3), np.uint8)
    order = np.sort(t)
    # the mean rank of equal values (ties share a colour), scaled to [0, 1]
    lo, hi = np.searchsorted(order, t, "left"), np.searchsorted(order, t, "right") - 1
    x = (lo + hi) / 2 / max(len(t) - 1, 1) if len(t) > 1 else np.full(1, 1.0)
    return ramp_colors(x)


def ramp_colors(x: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 colours of positions x in [0, 1] along RANK_RAMP."""
    x = np.clip(np.asarray(x, float), 0.0, 1.0) * (len(RANK_RAMP) - 1)
    i = np.minimum(x.astype(int), len(RANK_RAMP) - 2)
    f = (x - i)[:, None]
    return np.round(RANK_RAMP[i] * (1 - f) + RANK_RAMP[i + 1] * f).astype(np.uint8)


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
PLAN_Z = 0.3


def _marker(server, name: str, frame: Frame, index: int, color, thickness: float, dz: float) -> None:
    """One candidate drawn over the others (hidden when ``index`` names none)."""
    if 0 <= index < len(frame.candidates_world):
        segs, visible = polyline_segments(frame.candidates_world[index], PLAN_Z + dz), True
    else:
        segs, visible, thickness = np.zeros((1, 2, 3)), False, 0.01
    server.scene.add_line_segments(name, segs.astype(np.float32), color, thickness=thickness, visible=visible)


def update_plans(server, frame: Frame, shown: int | None = None, inspected: int = -1, previous: int = -1) -> None:
    """Base plan (white), candidates coloured by rank under the current weights, the best one
    (green; ``shown`` overrides), the best one before the last weight change (``previous``,
    cyan), the executed one where it is not the best (orange), the inspected one (yellow), and
    the ego's trail."""
    server.scene.add_line_segments(
        "/episode/plans/base",
        polyline_segments(frame.base_world, PLAN_Z).astype(np.float32),
        BASE_COLOR,
        thickness=0.12,
    )
    best = frame.best if shown is None else shown
    if len(frame.candidates_world):
        colors = rank_colors(frame.totals)
        segs = np.concatenate([polyline_segments(c, PLAN_Z - 0.05) for c in frame.candidates_world])
        seg_colors = np.repeat(colors, frame.candidates_world.shape[1] - 1, axis=0)[:, None].repeat(2, 1)
        server.scene.add_line_segments("/episode/plans/candidates", segs.astype(np.float32), seg_colors, thickness=0.07)
    executed = frame.chosen if frame.chosen != best else -1
    _marker(server, "/episode/plans/chosen", frame, best, CHOSEN_COLOR, 0.2, 0.05)
    _marker(server, "/episode/plans/previous", frame, previous if previous != best else -1, PREVIOUS_COLOR, 0.16, 0.03)
    _marker(server, "/episode/plans/executed", frame, executed, EXECUTED_COLOR, 0.14, 0.02)
    _marker(server, "/episode/plans/inspected", frame, inspected, INSPECT_COLOR, 0.18, 0.1)
    if len(frame.trail) > 1:
        server.scene.add_line_segments(
            "/episode/trail", polyline_segments(frame.trail, 0.1).astype(np.float32), EGO_COLOR, thickness=0.1
        )


def draw_frame(server, frame: Frame, shown: int | None = None, inspected: int = -1, previous: int = -1) -> None:
    """All per-step layers in one atomic update (no half-drawn frames in the browser)."""
    with server.atomic():
        update_boxes(server, frame)
        update_plans(server, frame, shown, inspected, previous)


TERMINATION_COLOR = (230, 30, 30)


def mark_termination(server, ego_box: np.ndarray | None, text: str = "") -> None:
    """Where the episode ended (a red sphere and a label at the ego's last box), or hide the
    marker for ``None``."""
    if ego_box is None or not np.isfinite(np.asarray(ego_box[:2], float)).all():
        server.scene.add_icosphere("/episode/termination", radius=0.01, visible=False)
        server.scene.add_label("/episode/termination/label", "", visible=False)
        return
    x, y = float(ego_box[Box.X]), float(ego_box[Box.Y])
    server.scene.add_icosphere(
        "/episode/termination", radius=2.0, color=TERMINATION_COLOR, opacity=0.45, position=(x, y, 1.0)
    )
    server.scene.add_label("/episode/termination/label", text, position=(0.0, 0.0, 2.5), anchor="bottom-center")


def colorbar_image(height: int = 16, width: int = 256) -> np.ndarray:
    """The candidates' colour scale (worst -> best rank) as an image for the GUI."""
    row = ramp_colors(np.linspace(0, 1, width))
    return np.repeat(row[None], height, axis=0)
