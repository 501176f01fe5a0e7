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

from mpa.errors import FormatError, InputError, MPAError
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


MAX_FILE_BYTES = 256 * 2**20
MAX_COORD = 1e7  # [m] |x|, |y| of any point (UTM coordinates stay below)
MAX_EXTENT = 2000.0  # [m] side of the lanelet network's bounding box (splats fill it on a grid)
MAX_LANE_LENGTH = 100_000.0  # [m] all lanelet centre lines together
MAX_OUTSIDE = 1000.0  # [m] how far outside the lanelet network's bounding box a state may lie
MAX_SPEED = 100.0  # [m/s]
MAX_TIME_STEP = 1_000_000
MAX_OBSTACLE_SIZE = 100.0  # [m]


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
        size = float(shape.length), float(shape.width)
    elif hasattr(shape, "radius"):
        size = 2 * float(shape.radius), 2 * float(shape.radius)
    elif hasattr(shape, "shapely_object"):  # polygon / shape group: its minimum rotated rectangle
        rect = np.asarray(shape.shapely_object.minimum_rotated_rectangle.exterior.coords)[:4]
        if len(rect) < 3:
            raise FormatError(path, f"{where}.shape", f"degenerate {name}")
        e = np.linalg.norm(np.diff(rect[:3], axis=0), axis=1)
        size = float(e.max()), float(e.min())
    else:
        raise FormatError(path, f"{where}.shape", f"unsupported obstacle shape {name}")
    if not all(np.isfinite(v) and 0.0 < v <= MAX_OBSTACLE_SIZE for v in size):
        raise FormatError(path, f"{where}.shape", f"size {size} m: expected positive sizes up to {MAX_OBSTACLE_SIZE} m")
    return size


def _finite(values, path: Path, field: str, what: str, lo: float = -np.inf, hi: float = np.inf) -> np.ndarray:
    """``values`` as floats, all finite and within [lo, hi]; a FormatError naming the field otherwise."""
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError) as exc:
        raise FormatError(path, field, f"{what} is not numeric ({exc})") from exc
    bad = ~np.isfinite(arr) | (arr < lo) | (arr > hi)
    if bad.any():
        at = np.argwhere(bad)[0] if arr.ndim else ()
        index = f" (at index {at[0]})" if arr.ndim else ""
        problem = "is NaN or infinite" if not np.isfinite(arr[tuple(at)]) else f"is outside [{lo:g}, {hi:g}]"
        raise FormatError(path, field, f"{what} {arr[tuple(at)]:g}{index} {problem}")
    return arr


def _check_state(state, path: Path, field: str, box: np.ndarray, time_step: bool = True) -> None:
    """A CommonRoad state: position inside the map's (padded) bounds, finite orientation,
    velocity and time step (interval values are checked at their midpoints)."""
    try:
        xy = _pos(state.position)
    except (TypeError, AttributeError, ValueError) as exc:
        raise FormatError(path, f"{field}.position", f"unsupported position ({exc})") from exc
    _finite(xy, path, f"{field}.position", "position")
    lo, hi = box[0] - MAX_OUTSIDE, box[1] + MAX_OUTSIDE
    if (xy < lo).any() or (xy > hi).any():
        raise FormatError(
            path,
            f"{field}.position",
            f"{xy.round(2).tolist()} lies more than {MAX_OUTSIDE:g} m outside the lanelet network "
            f"({lo.round(1).tolist()} .. {hi.round(1).tolist()})",
        )
    checks = [("orientation", -100.0, 100.0), ("velocity", -MAX_SPEED, MAX_SPEED)]
    for name, lo_v, hi_v in checks + ([("time_step", 0, MAX_TIME_STEP)] if time_step else []):
        raw = getattr(state, name, None)
        if raw is None and name != "time_step":
            continue
        try:
            value = _num(raw)
        except (TypeError, ValueError, AttributeError) as exc:
            raise FormatError(path, f"{field}.{name}", f"not a number ({exc})") from exc
        _finite(value, path, f"{field}.{name}", name.replace("_", " "), lo_v, hi_v)


def _check_scenario(path: Path, scenario, problems) -> None:
    """Every number the import uses, before anything is built: finite coordinates inside a
    bounded map, finite bounded states and time step, lanelet polylines of >= 2 points."""
    _finite(scenario.dt, path, "timeStepSize", "time step size", 1e-4, 10.0)
    lanelets = scenario.lanelet_network.lanelets
    if not lanelets:
        raise FormatError(path, "lanelet", "scenario has no lanelets")
    total = 0.0
    lows, highs = [], []
    for ll in lanelets:
        where = f"lanelet[{ll.lanelet_id}]"
        for side in ("left_vertices", "right_vertices", "center_vertices"):
            v = _finite(getattr(ll, side), path, f"{where}.{side}", "a point", -MAX_COORD, MAX_COORD)
            if v.ndim != 2 or v.shape[1] != 2 or len(v) < 2:
                raise FormatError(path, f"{where}.{side}", f"{len(v)} points: a lanelet bound needs at least 2")
            lows.append(v.min(0))
            highs.append(v.max(0))
        total += float(np.linalg.norm(np.diff(ll.center_vertices, axis=0), axis=1).sum())
    box = np.array([np.min(lows, 0), np.max(highs, 0)])
    extent = box[1] - box[0]
    if (extent > MAX_EXTENT).any():
        raise FormatError(
            path, "lanelet", f"the lanelet network spans {extent.round(1).tolist()} m; at most {MAX_EXTENT:g} m a side"
        )
    if total > MAX_LANE_LENGTH:
        raise FormatError(path, "lanelet", f"{total:.0f} m of lanelets; at most {MAX_LANE_LENGTH:g} m")
    for kind, obstacles in (
        ("dynamicObstacle", scenario.dynamic_obstacles),
        ("staticObstacle", scenario.static_obstacles),
    ):
        for obs in obstacles:
            where = f"{kind}[{obs.obstacle_id}]"
            _check_state(obs.initial_state, path, f"{where}.initialState", box)
            pred = getattr(obs, "prediction", None)
            for j, st in enumerate(getattr(getattr(pred, "trajectory", None), "state_list", None) or []):
                _check_state(st, path, f"{where}.trajectory.state[{j}]", box)
    for pid, pp in problems.planning_problem_dict.items():
        _check_state(pp.initial_state, path, f"planningProblem[{pid}].initialState", box, time_step=False)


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

    from mpa.storage.names import check_name

    path = Path(xml)
    if ego_obstacle is not None and (isinstance(ego_obstacle, bool) or not isinstance(ego_obstacle, int)):
        raise InputError(f"ego_obstacle must be an obstacle id (an integer), got {ego_obstacle!r}")
    if not path.is_file():
        raise FormatError(path, None, "CommonRoad file not found")
    check_name(path.stem, "scene id (the file name without .xml)", path, "file name")
    if path.stat().st_size > MAX_FILE_BYTES:
        raise FormatError(path, None, f"{path.stat().st_size} bytes: larger than {MAX_FILE_BYTES} for a scenario")
    try:
        scenario, problems = CommonRoadFileReader(str(path)).open()
    except Exception as exc:  # commonroad-io raises many kinds of errors on bad XML
        raise FormatError(path, None, f"cannot read CommonRoad scenario ({type(exc).__name__}: {exc})") from exc
    _check_scenario(path, scenario, problems)
    try:
        return _import(path, scenario, problems, ego_obstacle, town, seed)
    except MPAError:
        raise
    except (ValueError, IndexError, shapely.errors.GEOSException) as exc:  # geometry the checks did not foresee
        raise FormatError(path, None, f"cannot build a scene from it ({type(exc).__name__}: {exc})") from exc


def _import(path: Path, scenario, problems, ego_obstacle: int | None, town: str, seed: int) -> Scene:
    net = scenario.lanelet_network
    lanelets = {ll.lanelet_id: ll for ll in net.lanelets}
    dt_in = float(scenario.dt)
    # --- ego start and route
    if ego_obstacle is not None:
        obs = scenario.obstacle_by_id(ego_obstacle)
        field = f"dynamicObstacle[{ego_obstacle}]"
        if obs is None:
            raise FormatError(path, field, "no dynamic obstacle with this id (--ego-obstacle)")
        if obs not in scenario.dynamic_obstacles:
            raise FormatError(
                path, field, f"obstacle {ego_obstacle} is a {type(obs).__name__}: the ego must be a dynamic obstacle"
            )
        if not hasattr(obs.prediction, "trajectory"):
            raise FormatError(path, f"{field}.prediction", "the ego vehicle needs a recorded trajectory")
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
            for j, gs in enumerate(pp.goal.state_list):
                if hasattr(gs, "position"):
                    try:
                        gxy = _pos(gs.position)
                    except (TypeError, AttributeError) as exc:
                        raise FormatError(path, f"planningProblem.goalState[{j}].position", str(exc)) from exc
                    _finite(gxy, path, f"planningProblem.goalState[{j}].position", "position", -MAX_COORD, MAX_COORD)
                    goal |= set(net.find_lanelet_by_position([gxy])[0])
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
    if not specs:
        raise FormatError(
            path,
            "dynamicObstacle",
            "no obstacle to import: the scenario has no dynamic or static obstacle present at its start "
            "(a scene needs at least one agent besides the ego)",
        )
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
    from mpa.scene.splatting import TOWNS, road_splats, roadside_splats
    from mpa.suite.generator import _drive, _near_route, _pad_rows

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
