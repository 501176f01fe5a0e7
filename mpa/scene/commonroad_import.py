"""Import a CommonRoad scenario (commonroad-io) as an MPA scene.

lanelets -> lanes (centre line, width, successors) and the drivable area (their union);
dynamic obstacles -> agents replaying their recording, continued by IDM along their lanes
after it ends; static obstacles -> parked boxes; the planning problem (or a recorded vehicle
chosen with ``ego_obstacle``) -> ego route and start; everything resampled to 0.25 s and
re-centred near the origin (the offset is kept in ``scene.meta``). Splats are generated for
the imported road like for any scene, and the expert log is the route follower's drive (or
the chosen vehicle's recording).
"""

from __future__ import annotations

from collections import deque
from pathlib import Path

import numpy as np
import shapely

from mpa.errors import FormatError
from mpa.geometry import cumulative_length, polyline_interp, polyline_project
from mpa.scene.model import AgentSpec, Lane, Scene
from mpa.scene.roads import resample

DT = 0.25
LOG_STEPS = 201
KINDS = {
    "CAR": "car",
    "TAXI": "car",
    "PRIORITY_VEHICLE": "car",
    "TRUCK": "truck",
    "BUS": "bus",
    "BICYCLE": "cyclist",
    "MOTORCYCLE": "cyclist",
    "PEDESTRIAN": "pedestrian",
    "PARKED_VEHICLE": "car",
    "CONSTRUCTION_ZONE": "car",
    "ROAD_BOUNDARY": None,
    "BUILDING": None,
    "PILLAR": None,
    "MEDIAN_STRIP": None,
}


def _num(v) -> float:
    """A CommonRoad value that may be an Interval / AngleInterval: its midpoint."""
    if hasattr(v, "start") and hasattr(v, "end"):
        return 0.5 * (float(v.start) + float(v.end))
    return float(v)


def _pos(p) -> np.ndarray:
    if isinstance(p, np.ndarray):
        return p.astype(float)[:2]
    if hasattr(p, "center"):
        c = p.center
        return np.array([c.x, c.y]) if hasattr(c, "x") else np.asarray(c, float)[:2]
    if hasattr(p, "shapely_object"):
        c = p.shapely_object.centroid
        return np.array([c.x, c.y])
    raise TypeError(f"unsupported position type {type(p).__name__}")


def _box(shape, where: str, path: Path) -> tuple[float, float]:
    name = type(shape).__name__
    if hasattr(shape, "length") and hasattr(shape, "width"):
        return float(shape.length), float(shape.width)
    if hasattr(shape, "radius"):
        return 2 * float(shape.radius), 2 * float(shape.radius)
    if hasattr(shape, "shapely_object"):  # polygon / shape group: its minimum rotated rectangle
        rect = np.asarray(shape.shapely_object.minimum_rotated_rectangle.exterior.coords)[:4]
        e = np.linalg.norm(np.diff(rect[:3], axis=0), axis=1)
        return float(e.max()), float(e.min())
    raise FormatError(path, f"{where}.shape", f"unsupported obstacle shape {name}")


def _resample_track(times: np.ndarray, xy: np.ndarray, yaw: np.ndarray, v: np.ndarray, t_out: np.ndarray):
    yaw = np.unwrap(yaw)
    rows = np.stack(
        [
            np.interp(t_out, times, xy[:, 0]),
            np.interp(t_out, times, xy[:, 1]),
            np.interp(t_out, times, yaw),
            np.interp(t_out, times, v),
        ],
        -1,
    )
    rows[:, 2] = (rows[:, 2] + np.pi) % (2 * np.pi) - np.pi
    return rows


def _lane_path_from(net_lanes: dict, start: int, goal: set[int] | None, min_length: float) -> list[int]:
    """Lanelet ids from ``start``: a BFS path to a goal lanelet over successors (and
    same-direction neighbours), else the longest successor chain up to ``min_length``."""
    if goal:
        prev = {start: None}
        q = deque([start])
        while q:
            cur = q.popleft()
            if cur in goal:
                out = [cur]
                while prev[out[-1]] is not None:
                    out.append(prev[out[-1]])
                return out[::-1]
            ll = net_lanes[cur]
            nxt = list(ll.successor)
            for adj, same in ((ll.adj_left, ll.adj_left_same_direction), (ll.adj_right, ll.adj_right_same_direction)):
                if adj is not None and same:
                    nxt.append(adj)
            for n in nxt:
                if n in net_lanes and n not in prev:
                    prev[n] = cur
                    q.append(n)
    path, length = [start], 0.0
    while length < min_length:
        succ = [s for s in net_lanes[path[-1]].successor if s in net_lanes and s not in path]
        if not succ:
            break
        path.append(succ[0])
        length += cumulative_length(net_lanes[succ[0]].center_vertices)[-1]
    return path


def import_commonroad(xml: str | Path, ego_obstacle: int | None = None, town: str = "B", seed: int = 0) -> Scene:
    from commonroad.common.file_reader import CommonRoadFileReader

    path = Path(xml)
    if not path.is_file():
        raise FormatError(path, None, "CommonRoad file not found")
    try:
        scenario, problems = CommonRoadFileReader(str(path)).open()
    except Exception as exc:  # commonroad-io raises many kinds of errors on bad XML
        raise FormatError(path, None, f"cannot read CommonRoad scenario ({type(exc).__name__}: {exc})") from exc
    net = scenario.lanelet_network
    lanelets = {ll.lanelet_id: ll for ll in net.lanelets}
    if not lanelets:
        raise FormatError(path, "lanelet", "scenario has no lanelets")
    dt_in = float(scenario.dt)
    # --- ego start and route
    if ego_obstacle is not None:
        obs = scenario.obstacle_by_id(ego_obstacle)
        if obs is None or obs not in scenario.dynamic_obstacles:
            raise FormatError(path, f"dynamicObstacle[{ego_obstacle}]", "no dynamic obstacle with this id")
        states = [obs.initial_state] + list(obs.prediction.trajectory.state_list)
        start_xy, start_yaw, start_v = _pos(states[0].position), _num(states[0].orientation), _num(states[0].velocity)
        goal = None
    else:
        if not problems.planning_problem_dict:
            raise FormatError(path, "planningProblem", "missing (or pass a recorded vehicle as the ego)")
        pp = next(iter(problems.planning_problem_dict.values()))
        st = pp.initial_state
        start_xy, start_yaw, start_v = _pos(st.position), _num(st.orientation), _num(getattr(st, "velocity", 0.0))
        goal = set()
        lg = pp.goal.lanelets_of_goal_position
        if lg:
            for ids in lg.values():
                goal |= set(ids)
        else:
            for gs in pp.goal.state_list:
                if hasattr(gs, "position"):
                    goal |= set(net.find_lanelet_by_position([_pos(gs.position)])[0])
    start_ids = net.find_lanelet_by_position([start_xy])[0]
    if not start_ids:
        raise FormatError(
            path, "planningProblem.initialState.position", f"{start_xy.round(2).tolist()} is on no lanelet"
        )
    start_ids = sorted(
        start_ids, key=lambda i: abs(np.angle(np.exp(1j * (lanelets[i].orientation_by_position(start_xy) - start_yaw))))
    )
    lane_ids = _lane_path_from(lanelets, start_ids[0], goal or None, min_length=max(20.0 * max(start_v, 5.0), 120.0))
    centre = np.concatenate([lanelets[i].center_vertices for i in lane_ids])
    centre = centre[np.concatenate([[True], np.linalg.norm(np.diff(centre, axis=0), axis=1) > 1e-3])]
    full = resample(centre, 0.5)
    s0, _, _ = polyline_project(start_xy[None], full)
    cum = cumulative_length(full)
    s_end = min(cum[-1], s0[0] + max(22.0 * max(start_v, 4.0) / 0.9, 60.0))
    route = polyline_interp(full, cum, np.arange(s0[0], s_end, 1.0))[0]
    if len(route) < 10:
        raise FormatError(path, "planningProblem", "the ego's lanes leave less than 10 m of route")
    offset = np.round(start_xy)
    # --- lanes and drivable area
    lanes = []
    for ll in net.lanelets:
        w = float(np.mean(np.linalg.norm(ll.left_vertices - ll.right_vertices, axis=1)))
        if not np.isfinite(w) or w <= 0.5:
            raise FormatError(path, f"lanelet[{ll.lanelet_id}]", f"degenerate width {w:.2f} m")
        lanes.append(
            Lane(
                str(ll.lanelet_id),
                resample(ll.center_vertices - offset, 1.0),
                w,
                tuple(str(s) for s in ll.successor if s in lanelets),
                13.9,
            )
        )
    polys = [ll.polygon.shapely_object for ll in net.lanelets]
    area = shapely.union_all([p.buffer(0.05) for p in polys]).buffer(-0.05).buffer(0)
    area = shapely.transform(area, lambda c: c - offset)
    # --- agents
    t_out = np.arange(LOG_STEPS) * DT
    specs, rows, valid, parked = [], [], [], []
    for obs in scenario.dynamic_obstacles:
        if ego_obstacle is not None and obs.obstacle_id == ego_obstacle:
            continue
        where = f"dynamicObstacle[{obs.obstacle_id}]"
        kind = KINDS.get(obs.obstacle_type.name, "car")
        if kind is None:
            continue
        pred = obs.prediction
        if pred is not None and not hasattr(pred, "trajectory"):
            raise FormatError(
                path, f"{where}.prediction", f"{type(pred).__name__} is not supported (only trajectories)"
            )
        states = [obs.initial_state] + (list(pred.trajectory.state_list) if pred is not None else [])
        times = np.array([int(_num(s.time_step)) for s in states]) * dt_in
        xy = np.stack([_pos(s.position) for s in states]) - offset
        yaw = np.array([_num(getattr(s, "orientation", 0.0)) for s in states])
        v = np.array([_num(getattr(s, "velocity", 0.0)) for s in states])
        length, width = _box(obs.obstacle_shape, where, path)
        log = _resample_track(times, xy, yaw, v, t_out)
        ok = (t_out >= times[0] - 1e-9) & (t_out <= times[-1] + 1e-9)
        if not ok[0]:
            continue  # enters later than the start; not supported by IDM continuation
        recorded = int(ok.sum())
        lanes_of = net.find_lanelet_by_position([xy[-1] + offset])[0]
        params = {"source": "commonroad", "obstacle_id": int(obs.obstacle_id)}
        if kind == "pedestrian" or not lanes_of:
            controller = "log"
            log[~ok] = log[recorded - 1]
        else:
            # IDM takes over where the recording ends: a successor chain from that lanelet
            best = min(
                lanes_of,
                key=lambda i: abs(
                    np.angle(np.exp(1j * (lanelets[i].orientation_by_position(xy[-1] + offset) - yaw[-1])))
                ),
            )
            lane_chain = _lane_path_from(lanelets, best, None, 200.0)
            controller = "log_idm"
            params.update(lanes=[str(i) for i in lane_chain], log_steps=recorded, v0=float(max(v.max(), 3.0)))
        specs.append(
            AgentSpec(
                f"cr{obs.obstacle_id}", kind, length, width, 1.6 if kind != "pedestrian" else 1.75, controller, params
            )
        )
        rows.append(log)
        valid.append(np.ones(LOG_STEPS, bool) if controller != "log" or ok.all() else ok | (t_out > times[-1]))
    for obs in scenario.static_obstacles:
        kind = KINDS.get(obs.obstacle_type.name, "car")
        if kind is None:
            continue
        length, width = _box(obs.obstacle_shape, f"staticObstacle[{obs.obstacle_id}]", path)
        xy = _pos(obs.initial_state.position) - offset
        yaw = _num(getattr(obs.initial_state, "orientation", 0.0))
        specs.append(
            AgentSpec(
                f"static{obs.obstacle_id}",
                "car",
                length,
                width,
                1.6,
                "constant_velocity",
                {"parked": True, "source": "commonroad"},
            )
        )
        rows.append(np.tile([xy[0], xy[1], yaw, 0.0], (LOG_STEPS, 1)))
        valid.append(np.ones(LOG_STEPS, bool))
        parked.append((np.array([xy[0], xy[1], yaw]), (length, width, 1.6)))
    return _finish(
        path,
        scenario,
        town,
        seed,
        dict(
            lanes=lanes,
            area=area,
            route=route - offset,
            start=(start_xy - offset, start_yaw, start_v),
            specs=specs,
            rows=rows,
            valid=valid,
            parked=parked,
            offset=offset,
            ego_obstacle=ego_obstacle,
        ),
    )


def _finish(path, scenario, town, seed, parts: dict):
    """Splats, the Scene and the route follower's expert drive for an imported scenario."""
    lanes, area, route, specs, rows = parts["lanes"], parts["area"], parts["route"], parts["specs"], parts["rows"]
    valid, parked, offset, ego_obstacle = parts["valid"], parts["parked"], parts["offset"], parts["ego_obstacle"]
    start_xy, start_yaw, start_v = parts["start"]
    from mpa.render.splats import GaussianCloud
    from mpa.scene.generator import _drive, _near_route, _pad_rows
    from mpa.scene.splatting import TOWNS, road_splats, roadside_splats

    style = TOWNS[town]
    rng = np.random.default_rng(seed)
    markings = []
    for ll in scenario.lanelet_network.lanelets:
        for side, adj, same in (
            ("left", ll.adj_left, ll.adj_left_same_direction),
            ("right", ll.adj_right, ll.adj_right_same_direction),
        ):
            verts = (ll.left_vertices if side == "left" else ll.right_vertices) - offset
            if adj is None:
                markings.append((verts, "solid"))
            elif side == "left":  # each shared boundary once
                markings.append((verts, "dashed" if same else "centre"))
    splats = GaussianCloud.concat(road_splats(area, markings, style, rng) + roadside_splats(area, style, rng, parked))
    splats = _near_route(splats, route, 70.0)
    a = len(specs)
    ego0 = np.array([start_xy[0], start_xy[1], start_yaw, start_v])
    scene = Scene(
        id=path.stem,
        lanes=tuple(lanes),
        drivable_area=tuple(np.asarray(g.exterior.coords)[:-1] for g in getattr(area, "geoms", [area])),
        route=route,
        ego_log=np.tile(ego0, (LOG_STEPS, 1)),
        agents=tuple(specs),
        agent_log=np.stack(rows) if a else np.zeros((0, LOG_STEPS, 4)),
        agent_log_valid=np.stack(valid) if a else np.zeros((0, LOG_STEPS), bool),
        ground_points=splats.points_of((0, 1)),
        obstacle_points=splats.points_of((3, 4, 5, 6, 7)),
        dt=DT,
        speed_limit=13.9 if start_v < 16 else 33.3,
        town=town,
        split="commonroad",
        description=f"CommonRoad {path.name}",
        splats=splats,
        meta={
            "layout": "commonroad",
            "source": path.name,
            "offset": offset.tolist(),
            "ego_obstacle": ego_obstacle,
            "seed": seed,
        },
    )
    ego_log, *_ = _drive(scene, naive=False)
    from dataclasses import replace

    return replace(scene, ego_log=_pad_rows(ego_log)[:, :4])
