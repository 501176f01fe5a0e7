"""Hand-built demo scenes (the procedural suite comes with the scene-suite issue)."""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import Polygon, box
from shapely.ops import unary_union

from mpa.geometry import cumulative_length, polyline_interp
from mpa.scene.model import AgentSpec, Lane, Scene

DT = 0.25
CAR = (4.5, 1.9, 1.6)
PED = (0.6, 0.6, 1.8)


def resample(points: np.ndarray, spacing: float = 1.0) -> np.ndarray:
    points = np.asarray(points, float)
    cum = cumulative_length(points)
    s = np.linspace(0.0, cum[-1], max(int(np.ceil(cum[-1] / spacing)) + 1, 2))
    return polyline_interp(points, cum, s)[0]


def arc(center, radius, a0, a1, n=24) -> np.ndarray:
    a = np.linspace(a0, a1, n)
    return np.stack([center[0] + radius * np.cos(a), center[1] + radius * np.sin(a)], -1)


def ground_grid(area, spacing: float = 0.4) -> np.ndarray:
    """Ground points on a regular grid inside the drivable area (z = 0)."""
    minx, miny, maxx, maxy = area.bounds
    xs = np.arange(minx + spacing / 2, maxx, spacing)
    ys = np.arange(miny + spacing / 2, maxy, spacing)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    gx, gy = gx.ravel(), gy.ravel()
    inside = shapely.contains_xy(area, gx, gy)
    return np.stack([gx[inside], gy[inside], np.zeros(inside.sum())], -1)


def wall(p0, p1, height: float = 3.0, spacing: float = 0.3) -> np.ndarray:
    """Static obstacle points on a vertical wall from p0 to p1 (buildings, fences)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    n = max(int(np.linalg.norm(p1 - p0) / spacing), 2)
    t = np.linspace(0, 1, n)
    z = np.arange(0.2, height, spacing)
    xy = p0 + t[:, None] * (p1 - p0)
    pts = np.repeat(xy, len(z), 0)
    return np.concatenate([pts, np.tile(z, n)[:, None]], 1)


def drive_log(path: np.ndarray, speeds: np.ndarray, steps: int, s0: float = 0.0) -> np.ndarray:
    """(steps, 4) rows (x, y, yaw, v) moving along ``path`` with per-point speed limits."""
    cum = cumulative_length(path)
    s, rows = s0, []
    for _ in range(steps):
        v = float(np.interp(s, cum, speeds))
        p, h = polyline_interp(path, cum, np.array(s))
        rows.append([p[0], p[1], h, v])
        s = min(s + v * DT, cum[-1])
    return np.asarray(rows)


def markings_from_lanes(lanes) -> list[tuple[np.ndarray, str]]:
    """Boundary lines of the lanes: a left boundary shared with an opposite lane is the centre
    line, every other boundary is solid."""
    from mpa.scene.roads import offset_line

    out = []
    lefts = [offset_line(ln.centerline, ln.width / 2) for ln in lanes]
    for i, ln in enumerate(lanes):
        out.append((offset_line(ln.centerline, -ln.width / 2), "solid"))
        shared = False
        for j, other in enumerate(lanes):
            if (
                j != i
                and len(lefts[j])
                and np.min(np.linalg.norm(lefts[j][:, None] - lefts[i][None, ::5], axis=-1), axis=0).mean() < 0.3
            ):
                shared = True
        if not shared:
            out.append((lefts[i], "solid"))
        else:
            out.append((lefts[i], "centre"))
    return out


def with_splats(scene: Scene, town: str = "B", seed: int = 0) -> Scene:
    """Replace hand-made ground / obstacle points by a splat world derived from the map."""
    from dataclasses import replace

    from mpa.render.splats import GROUND_CLASSES, OBSTACLE_CLASSES, GaussianCloud
    from mpa.scene.splatting import TOWNS, road_splats, roadside_splats

    rng = np.random.default_rng(seed)
    style = TOWNS[town]
    area = unary_union([Polygon(p) for p in scene.drivable_area]).buffer(0)
    parked = [
        (scene.agent_log[i, 0, :3], (a.length, a.width, a.height))
        for i, a in enumerate(scene.agents)
        if a.params.get("parked")
    ]
    splats = GaussianCloud.concat(
        road_splats(area, markings_from_lanes(scene.lanes), style, rng) + roadside_splats(area, style, rng, parked)
    )
    return replace(
        scene,
        splats=splats,
        ground_points=splats.points_of(GROUND_CLASSES),
        obstacle_points=splats.points_of(OBSTACLE_CLASSES),
    )


def _polygons(area) -> tuple[np.ndarray, ...]:
    geoms = getattr(area, "geoms", [area])
    return tuple(np.asarray(g.exterior.coords)[:-1] for g in geoms)


def straight_lead_car(steps: int = 120) -> Scene:
    """Straight road, one lane each way; a slower lead car ahead, an oncoming car, a pedestrian
    walking along the kerb (ignored by NC as in HUGSIM), a parked van behind a wall gap."""
    east = Lane("east", resample([[-20, -1.75], [260, -1.75]], 2.0), 3.5, (), 13.9)
    west = Lane("west", resample([[260, 1.75], [-20, 1.75]], 2.0), 3.5, (), 13.9)
    area = box(-20, -3.5, 260, 3.5)
    route = resample([[0, -1.75], [180, -1.75]], 1.0)
    ego_log = drive_log(route, np.full(len(route), 8.0), steps)
    lead_path = east.centerline
    agents = [
        AgentSpec("lead", "car", *CAR, "idm", {"lanes": ["east"], "v0": 6.0}),
        AgentSpec("oncoming", "car", *CAR, "idm", {"lanes": ["west"], "v0": 10.0}),
        AgentSpec("walker", "pedestrian", *PED, "pedestrian", {"path": [[30, -4.5], [120, -4.5]], "speed": 1.4}),
    ]
    logs = np.stack(
        [
            drive_log(lead_path, np.full(len(lead_path), 6.0), steps, s0=45.0),
            drive_log(west.centerline, np.full(len(west.centerline), 10.0), steps, s0=40.0),
            drive_log(np.array([[30, -4.5], [120, -4.5]]), np.full(2, 1.4), steps),
        ]
    )
    obstacles = np.concatenate([wall([-20, -7], [260, -7]), wall([-20, 7], [260, 7])])
    return Scene(
        id="straight_lead",
        lanes=(east, west),
        drivable_area=_polygons(area),
        route=route,
        ego_log=ego_log,
        agents=tuple(agents),
        agent_log=logs,
        agent_log_valid=np.ones(logs.shape[:2], bool),
        ground_points=ground_grid(area),
        obstacle_points=obstacles,
        dt=DT,
        speed_limit=13.9,
        description="Straight two-lane road: follow a slower lead car; oncoming traffic; kerb pedestrian.",
    )


def intersection_left_turn(steps: int = 120) -> Scene:
    """4-way intersection (right-hand traffic): the ego turns left from the south arm to the
    west arm while an oncoming car goes straight through from the north."""
    h = 1.75
    r = 7.0 + h  # turn radius around the corner at (-7, -7)
    lanes = (
        Lane("s_in", resample([[h, -80], [h, -7]], 2.0), 3.5, ("left_turn", "n_straight")),
        Lane("left_turn", arc((-7, -7), r, 0.0, np.pi / 2), 3.5, ("w_out",), 8.0),
        Lane("n_straight", resample([[h, -7], [h, 7]], 1.0), 3.5, ("n_out",)),
        Lane("n_out", resample([[h, 7], [h, 80]], 2.0), 3.5, ()),
        Lane("w_out", resample([[-7, h], [-80, h]], 2.0), 3.5, ()),
        Lane("n_in", resample([[-h, 80], [-h, 7]], 2.0), 3.5, ("s_straight",)),
        Lane("s_straight", resample([[-h, 7], [-h, -7]], 1.0), 3.5, ("s_out",)),
        Lane("s_out", resample([[-h, -7], [-h, -80]], 2.0), 3.5, ()),
        Lane("e_in", resample([[80, -h], [7, -h]], 2.0), 3.5, ()),
        Lane("w_in", resample([[-80, -h], [-7, -h]], 2.0), 3.5, ()),
    )
    area = unary_union([box(-3.5, -80, 3.5, 80), box(-80, -3.5, 80, 3.5)])
    area = unary_union([area, Polygon(arc((-7, -7), r + h, 0, np.pi / 2).tolist() + [[-7, -7]]).buffer(0)])
    route_pts = np.concatenate(
        [np.array([[h, -45], [h, -7]]), arc((-7, -7), r, 0.0, np.pi / 2, 30)[1:], np.array([[-50, h]])]
    )
    route = resample(route_pts, 1.0)
    cum = cumulative_length(route)
    turn_start, turn_end = 38.0, 38.0 + r * np.pi / 2
    speeds = np.where((cum > turn_start - 8) & (cum < turn_end), 5.0, 8.0)
    ego_log = drive_log(route, speeds, steps)
    oncoming_path = np.concatenate([lanes[5].centerline, lanes[6].centerline[1:], lanes[7].centerline[1:]])
    agents = (
        AgentSpec("oncoming", "car", *CAR, "idm", {"lanes": ["n_in", "s_straight", "s_out"], "v0": 9.0}),
        AgentSpec(
            "cross_walker",
            "pedestrian",
            *PED,
            "pedestrian",
            {"path": [[-12, 9], [-12, -9]], "speed": 1.2, "start_time": 4.0},
        ),
    )
    logs = np.stack(
        [
            drive_log(oncoming_path, np.full(len(oncoming_path), 9.0), steps, s0=25.0),
            np.concatenate(
                [
                    np.tile([[-12, 9, -np.pi / 2, 0.0]], (16, 1)),
                    drive_log(np.array([[-12, 9], [-12, -9]]), np.full(2, 1.2), steps - 16),
                ]
            ),
        ]
    )
    corners = [(-7, -7), (7, -7), (7, 7), (-7, 7)]
    obstacles = np.concatenate(
        [
            wall([cx + 3 * np.sign(cx), cy + 3 * np.sign(cy)], [cx + 60 * np.sign(cx), cy + 3 * np.sign(cy)])
            for cx, cy in corners
        ]
        + [
            wall([cx + 3 * np.sign(cx), cy + 3 * np.sign(cy)], [cx + 3 * np.sign(cx), cy + 60 * np.sign(cy)])
            for cx, cy in corners
        ]
    )
    return Scene(
        id="intersection_left",
        lanes=lanes,
        drivable_area=_polygons(area),
        route=route,
        ego_log=ego_log,
        agents=agents,
        agent_log=logs,
        agent_log_valid=np.ones(logs.shape[:2], bool),
        ground_points=ground_grid(area),
        obstacle_points=obstacles,
        dt=DT,
        speed_limit=13.9,
        description="4-way intersection: unprotected left turn with an oncoming car and a crossing pedestrian.",
    )


BUILDERS = {
    "straight_lead": lambda steps=120: with_splats(straight_lead_car(steps)),
    "intersection_left": lambda steps=120: with_splats(intersection_left_turn(steps)),
}
