"""Procedural benchmark scenes, deterministic from a seed.

A scene = a road network (one of the layouts), traffic (IDM vehicles, log-replay vehicles,
parked cars, walkers), optionally an adversarial agent (safety-critical scenes), the static
gaussian splats of its world, and an expert log: the privileged route follower driving it in
closed loop. A candidate that the route follower cannot finish (or, for a safety-critical
scene, that a driver ignoring other agents does not crash in) is redrawn from the next
sub-seed, so every published scene is feasible and every safety-critical one is critical.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely

from mpa.config import SimConfig
from mpa.errors import InputError
from mpa.geometry import cumulative_length, polyline_interp, polyline_project
from mpa.render.splats import GaussianCloud
from mpa.scene.model import AgentSpec, Lane, Scene
from mpa.scene.roads import RoadNetwork, arc, bezier, lane_route, resample
from mpa.scene.splatting import TOWNS, TownStyle, road_splats, roadside_splats

LAYOUTS = ("straight", "curve", "s_curve", "intersection", "t_junction", "merge")
SAFETY_KINDS = ("sudden_brake", "cut_in", "oncoming_turn", "pedestrian_step_out", "attacker")
SAFETY_LAYOUTS = {
    "sudden_brake": ("straight", "curve", "s_curve"),
    "cut_in": ("straight",),
    "oncoming_turn": ("intersection",),
    "pedestrian_step_out": ("straight", "curve"),
    "attacker": ("straight",),
}
CAR = (4.5, 1.9, 1.6)
PED = (0.6, 0.6, 1.75)
DT = 0.25
LOG_STEPS = 201  # covers the 200-step episode limit
DRIVE_SECONDS = 20.0


@dataclass
class Layout:
    net: RoadNetwork
    ego_lanes: list[str]
    traffic: list[tuple[list[str], str]] = field(default_factory=list)  # (lane path, role)
    parking: list[np.ndarray] = field(default_factory=list)  # centre lines of parking strips
    maneuver: str = "straight"
    ego_start: float = 15.0


# ----------------------------------------------------------------------------- layouts
def _straight(rng, w) -> Layout:
    net = RoadNetwork(w)
    n_fwd = int(rng.integers(1, 3))
    ref = np.array([[-40.0, 0.0], [320.0, 0.0]])
    net.add_road("main", ref, n_fwd, n_fwd, parking=2.4)
    ego = f"main_f{int(rng.integers(n_fwd))}"
    traffic = [([f"main_f{i}"], "same") for i in range(n_fwd)] + [([f"main_b{i}"], "oncoming") for i in range(n_fwd)]
    parking = [
        np.array([[-40.0, -(n_fwd * w + 1.2)], [320.0, -(n_fwd * w + 1.2)]]),
        np.array([[-40.0, n_fwd * w + 1.2], [320.0, n_fwd * w + 1.2]]),
    ]
    return Layout(net, [ego], traffic, parking)


def _curve(rng, w) -> Layout:
    net = RoadNetwork(w)
    r = rng.uniform(60.0, 120.0)
    sign = rng.choice([-1.0, 1.0])
    theta = min(230.0 / r, 2.2)
    start = np.array([[-40.0, 0.0], [30.0, 0.0]])
    a = arc((30.0, sign * r), r, -sign * np.pi / 2, -sign * np.pi / 2 + sign * theta)
    end_dir = np.array([np.cos(sign * theta), np.sin(sign * theta)])
    ref = np.concatenate([start, a[1:], [a[-1] + 80.0 * end_dir]])
    net.add_road("main", resample(ref, 1.0), 1, 1, parking=2.4)
    parking = [_offset(ref, -(w + 1.2)), _offset(ref, w + 1.2)]
    return Layout(net, ["main_f0"], [(["main_f0"], "same"), (["main_b0"], "oncoming")], parking)


def _s_curve(rng, w) -> Layout:
    net = RoadNetwork(w)
    r1, r2 = rng.uniform(50.0, 80.0), rng.uniform(50.0, 80.0)
    th = rng.uniform(0.6, 1.0)
    p = [np.array([[-40.0, 0.0], [20.0, 0.0]])]
    a1 = arc((20.0, r1), r1, -np.pi / 2, -np.pi / 2 + th)
    d = np.array([np.cos(th), np.sin(th)])
    c2 = a1[-1] - r2 * np.array([-d[1], d[0]])
    a2 = arc(c2, r2, np.pi / 2 + th, np.pi / 2)
    p += [a1[1:], a2[1:], [a2[-1] + np.array([120.0, 0.0])]]
    ref = resample(np.concatenate(p), 1.0)
    net.add_road("main", ref, 1, 1, parking=0.0)
    return Layout(net, ["main_f0"], [(["main_f0"], "same"), (["main_b0"], "oncoming")])


def _offset(line, off):
    from mpa.scene.roads import offset_line

    return offset_line(resample(line, 1.0), off)


def _junction(net: RoadNetwork, arms: dict[str, float], h: float, length: float) -> None:
    """Arms by name -> direction angle (pointing away from the centre); one lane each way,
    connectors from every incoming lane to every other arm's outgoing lane."""
    w = net.lane_width
    for name, ang in arms.items():
        d = np.array([np.cos(ang), np.sin(ang)])
        ref = np.array([d * (h + length), d * h])  # towards the centre
        net.add_road(name, ref, 1, 1, parking=0.0)
    net.add_surface(shapely.box(-h, -h, h, h))
    for a, ang_a in arms.items():
        for b, ang_b in arms.items():
            if a == b:
                continue
            p0 = net.lanes[f"{a}_f0"].centerline[-1]
            p3 = net.lanes[f"{b}_b0"].centerline[0]
            da = -np.array([np.cos(ang_a), np.sin(ang_a)])
            db = np.array([np.cos(ang_b), np.sin(ang_b)])
            k = 0.55 * np.linalg.norm(p3 - p0)
            conn = f"{a}_to_{b}"
            net.add_lane(conn, bezier(p0, p0 + da * k, p3 - db * k, p3), successors=(f"{b}_b0",), speed_limit=8.0)
            net.link(f"{a}_f0", conn)
    del w


def _turn_name(ang_from: float, ang_to: float) -> str:
    rel = (ang_to - (ang_from + np.pi) + np.pi) % (2 * np.pi) - np.pi  # heading change
    return "straight" if abs(rel) < 0.3 else ("left" if rel > 0 else "right")


def _intersection(rng, w) -> Layout:
    net = RoadNetwork(w)
    arms = {"south": -np.pi / 2, "east": 0.0, "north": np.pi / 2, "west": np.pi}
    h = w + 4.0
    _junction(net, arms, h, 140.0)
    maneuver = str(rng.choice(["left", "straight", "right"]))
    out = {"left": "west", "straight": "north", "right": "east"}[maneuver]
    ego = ["south_f0", f"south_to_{out}", f"{out}_b0"]
    traffic = [
        (["north_f0", "north_to_south", "south_b0"], "oncoming"),
        (["east_f0", "east_to_west", "west_b0"], "cross"),
        (["west_f0", "west_to_east", "east_b0"], "cross"),
        (["south_f0", "south_to_north", "north_b0"], "same"),
    ]
    return Layout(net, ego, traffic, maneuver=maneuver, ego_start=60.0)


def _t_junction(rng, w) -> Layout:
    net = RoadNetwork(w)
    arms = {"south": -np.pi / 2, "east": 0.0, "west": np.pi}
    _junction(net, arms, w + 4.0, 140.0)
    maneuver = str(rng.choice(["left", "right"]))
    out = "west" if maneuver == "left" else "east"
    traffic = [(["east_f0", "east_to_west", "west_b0"], "cross"), (["west_f0", "west_to_east", "east_b0"], "cross")]
    return Layout(net, ["south_f0", f"south_to_{out}", f"{out}_b0"], traffic, maneuver=maneuver, ego_start=60.0)


def _merge(rng, w) -> Layout:
    net = RoadNetwork(w)
    net.add_road("up", np.array([[-60.0, 0.0], [60.0, 0.0]]), 1, 1)
    net.add_road("down", np.array([[60.0, 0.0], [320.0, 0.0]]), 1, 1)
    net.link("up_f0", "down_f0")
    net.link("down_b0", "up_b0")
    p3 = net.lanes["down_f0"].centerline[0]
    ramp = bezier([-40.0, -40.0], [10.0, -40.0], [20.0, -w / 2], p3)
    net.add_lane("ramp", ramp, successors=("down_f0",))
    net.add_surface(shapely.LineString(ramp).buffer(w / 2, cap_style="flat"))
    traffic = [(["up_f0", "down_f0"], "same"), (["ramp", "down_f0"], "merge"), (["down_b0", "up_b0"], "oncoming")]
    return Layout(net, ["up_f0", "down_f0"], traffic, ego_start=20.0)


LAYOUT_BUILDERS = {
    "straight": _straight,
    "curve": _curve,
    "s_curve": _s_curve,
    "intersection": _intersection,
    "t_junction": _t_junction,
    "merge": _merge,
}


def mirror(layout: Layout) -> Layout:
    """Left-hand traffic twin: reflect y; lane directions stay, so traffic keeps left."""
    net = layout.net
    flip = np.array([1.0, -1.0])
    lanes = {k: Lane(v.id, v.centerline * flip, v.width, v.successors, v.speed_limit) for k, v in net.lanes.items()}
    surfaces = [shapely.transform(s, lambda c: c * flip) for s in net.surfaces]
    m = RoadNetwork(
        net.lane_width, lanes, surfaces, [e * flip for e in net.edges], [(line * flip, k) for line, k in net.markings]
    )
    swap = {"left": "right", "right": "left"}.get(layout.maneuver, layout.maneuver)
    return Layout(m, layout.ego_lanes, layout.traffic, [p * flip for p in layout.parking], swap, layout.ego_start)


# ----------------------------------------------------------------------------- traffic
@dataclass
class Draft:
    """A scene under construction: agents with their first log rows (or full logs)."""

    specs: list[AgentSpec] = field(default_factory=list)
    rows: list[np.ndarray] = field(default_factory=list)  # (LOG_STEPS, 4) each
    parked: list[tuple[np.ndarray, tuple]] = field(default_factory=list)

    def add(self, spec: AgentSpec, first_or_log: np.ndarray) -> None:
        log = np.asarray(first_or_log, float)
        if log.ndim == 1:
            log = np.tile(log, (LOG_STEPS, 1))
        self.specs.append(spec)
        self.rows.append(log)


def _path(net: RoadNetwork, lane_ids):
    return lane_route(net, lane_ids)


def _pose_on(path: np.ndarray, s: float, v: float) -> np.ndarray:
    cum = cumulative_length(path)
    p, h = polyline_interp(path, cum, np.array(s))
    return np.array([p[0], p[1], float(h), v])


def populate(layout: Layout, style: TownStyle, rng, draft: Draft, route: np.ndarray, density: float = 1.0) -> None:
    net = layout.net
    vlim = style.speed_limit
    ego_xy = route[0]
    for k, (lanes, role) in enumerate(layout.traffic):
        path = _path(net, lanes)
        total = cumulative_length(path)[-1]
        s_ego, lat, _ = polyline_project(ego_xy[None], path)
        s = float(rng.uniform(10.0, 40.0))
        while s < total - 60.0:
            on_ego_lane = abs(lat[0]) < 1.0
            if not (on_ego_lane and -20.0 < s - s_ego[0] < 30.0) and rng.uniform() < 0.55 * density:
                v0 = float(rng.uniform(0.6, 0.95) * vlim)
                if role == "cross":
                    v0 = 0.5 * v0
                spec = AgentSpec(f"veh{k}_{int(s)}", "car", *CAR, "idm", {"lanes": list(lanes), "v0": v0})
                draft.add(spec, _pose_on(path, s, v0))
            s += float(rng.uniform(25.0, 60.0))
    for strip in layout.parking:
        cum = cumulative_length(strip)
        s = float(rng.uniform(0.0, 10.0))
        while s < cum[-1] - 5.0:
            if rng.uniform() < 0.35 * density:
                p, h = polyline_interp(strip, cum, np.array(s))
                pose = np.array([p[0], p[1], float(h) + (np.pi if rng.uniform() < 0.5 else 0.0), 0.0])
                draft.add(
                    AgentSpec(f"parked{len(draft.specs)}", "car", *CAR, "constant_velocity", {"parked": True}), pose
                )
                draft.parked.append((pose[:3], CAR))
            s += float(rng.uniform(6.5, 12.0))
    # walkers on the sidewalks
    road = net.drivable()
    rings = [
        np.asarray(g.exterior.coords)
        for g in getattr(road.buffer(style.sidewalk / 2), "geoms", [road.buffer(style.sidewalk / 2)])
    ]
    for ring in rings:
        ring_cum = cumulative_length(ring)
        for _ in range(int(rng.integers(2, 6) * density)):
            s0 = float(rng.uniform(0, ring_cum[-1] - 60.0))
            seg = polyline_interp(ring, ring_cum, np.linspace(s0, s0 + 60.0, 31))[0]
            speed = float(rng.uniform(1.0, 1.6))
            start = _pose_on(seg, 0.0, 0.0)
            draft.add(
                AgentSpec(
                    f"walker{len(draft.specs)}",
                    "pedestrian",
                    *PED,
                    "pedestrian",
                    {"path": seg.round(3).tolist(), "speed": speed},
                ),
                start,
            )


# ----------------------------------------------------------------------------- safety
def _route_frame(route: np.ndarray, s: np.ndarray, lateral: np.ndarray | float = 0.0):
    cum = cumulative_length(route)
    p, h = polyline_interp(route, cum, np.asarray(s, float))
    n = np.stack([-np.sin(h), np.cos(h)], -1)
    return p + np.asarray(lateral)[..., None] * n, h


def add_adversary(
    kind: str, layout: Layout, style: TownStyle, rng, draft: Draft, route: np.ndarray, naive_s: np.ndarray
) -> None:
    """Add the adversarial agent of ``kind``, timed against the naive drive s(t) along the route."""
    t = np.arange(LOG_STEPS) * DT
    w = layout.net.lane_width
    v_nom = (
        float(naive_s[min(20, len(naive_s) - 1)] - naive_s[min(16, len(naive_s) - 1)]) / (4 * DT)
        or 0.8 * style.speed_limit
    )
    side = 1.0 if not style.left_hand else -1.0  # the other same-direction lane is on this side
    if kind == "sudden_brake":
        # brakes hard to a stop, waits, then drives on
        t_b = float(rng.uniform(2.5, 4.0))
        v0 = v_nom + 0.5
        t_stop = t_b + v0 / 4.0
        t_go = t_stop + float(rng.uniform(1.5, 3.0))
        v = np.where(t < t_b, v0, np.maximum(v0 - 4.0 * (t - t_b), 0.0))
        v = np.where(t > t_go, np.minimum(1.5 * (t - t_go), v0), v)
        s = naive_s[0] + 30.0 + np.concatenate([[0.0], np.cumsum(v[:-1] * DT)])
        xy, h = _route_frame(route, s)
        draft.add(AgentSpec("adv_brake", "car", *CAR, "log", {"adversary": kind}), np.column_stack([xy, h, v]))
    elif kind == "cut_in":
        t_c = float(rng.uniform(1.5, 2.5))
        v = np.where(t < t_c, v_nom + 1.5, np.maximum(v_nom - 3.0, 2.0))
        s = naive_s[0] + 4.0 + np.concatenate([[0.0], np.cumsum(v[:-1] * DT)])
        x = np.clip((t - t_c) / 2.0, 0.0, 1.0)
        lat = side * w * (1.0 - x * x * (3 - 2 * x))
        xy, h = _route_frame(route, s, lat)
        heading = np.arctan2(np.gradient(xy[:, 1]), np.gradient(xy[:, 0]))
        draft.add(AgentSpec("adv_cut_in", "car", *CAR, "log", {"adversary": kind}), np.column_stack([xy, heading, v]))
    elif kind == "oncoming_turn":
        path = _path(layout.net, ["north_f0", "north_to_south", "south_b0"])
        # conflict: the route point closest to the oncoming path inside the junction
        cum = cumulative_length(route)
        s_path, lat, _ = polyline_project(route, path)
        k = int(np.argmin(np.where(cum > naive_s[0] + 20, np.abs(lat), np.inf)))
        t_e = float(np.interp(cum[k], naive_s, t[: len(naive_s)]))
        v_o = float(rng.uniform(8.0, 11.0))
        s0 = s_path[k] - v_o * t_e
        s = s0 + v_o * t
        xy, h = _route_frame(path, np.maximum(s, 0.0))
        draft.add(
            AgentSpec("adv_oncoming", "car", *CAR, "log", {"adversary": kind}),
            np.column_stack([xy, h, np.full(LOG_STEPS, v_o)]),
        )
    elif kind == "pedestrian_step_out":
        v_p = float(rng.uniform(1.2, 1.6))
        d0 = -side * (w / 2 + 2.4 + 0.6)  # from the kerb side, between parked cars
        t_arr = abs(d0) / v_p + float(rng.uniform(0.5, 1.5))
        s_cross = float(np.interp(t_arr, t[: len(naive_s)], naive_s))
        a, _ = _route_frame(route, np.array([s_cross]), np.array([d0]))
        b, _ = _route_frame(route, np.array([s_cross]), np.array([-d0 + side * w]))  # across the road
        path = np.stack([a[0], b[0]])
        start = np.array([a[0][0], a[0][1], np.arctan2(*(b[0] - a[0])[::-1]), 0.0])
        draft.add(
            AgentSpec(
                "adv_pedestrian",
                "pedestrian",
                *PED,
                "pedestrian",
                {"path": path.round(3).tolist(), "speed": v_p, "adversary": kind},
            ),
            start,
        )
    elif kind == "attacker":
        xy, h = _route_frame(route, np.array([naive_s[0] + float(rng.uniform(12.0, 20.0))]), np.array([side * w]))
        start = np.array([xy[0][0], xy[0][1], float(h[0]), v_nom])
        draft.add(
            AgentSpec(
                "adv_attacker",
                "car",
                *CAR,
                "attacker",
                {"v_max": v_nom + 4.0, "attack_until": float(rng.uniform(3.0, 4.5)), "adversary": kind},
            ),
            start,
        )
    else:
        raise InputError(f"unknown safety-critical kind {kind!r}; known: {', '.join(SAFETY_KINDS)}")


# ----------------------------------------------------------------------------- assembly
def _scene_from(
    layout: Layout,
    style: TownStyle,
    draft: Draft,
    route: np.ndarray,
    ego_log: np.ndarray,
    scene_id: str,
    split: str,
    meta: dict,
    splats,
) -> Scene:
    net = layout.net
    road = net.drivable()
    polys = tuple(np.asarray(g.exterior.coords)[:-1] for g in getattr(road, "geoms", [road]))
    a = len(draft.specs)
    logs = np.stack(draft.rows) if a else np.zeros((0, LOG_STEPS, 4))
    return Scene(
        id=scene_id,
        lanes=tuple(net.lanes.values()),
        drivable_area=polys,
        route=route,
        ego_log=ego_log,
        agents=tuple(draft.specs),
        agent_log=logs,
        agent_log_valid=np.ones((a, LOG_STEPS), bool),
        ground_points=splats.points_of((0, 1)) if splats is not None else np.zeros((0, 3)),
        obstacle_points=splats.points_of((3, 4, 5, 6, 7)) if splats is not None else np.zeros((0, 3)),
        dt=DT,
        speed_limit=style.speed_limit,
        town=style.name,
        split=split,
        description=f"{meta['layout']} ({meta.get('maneuver', '')}) town {style.name}"
        + (f", safety-critical: {meta['safety']}" if meta.get("safety") else ""),
        splats=splats,
        meta=meta,
    )


def _drive(scene: Scene, naive: bool, steps: int = LOG_STEPS - 1):
    """Closed-loop drive of the route follower (or of a driver ignoring agents), with the
    simulator's default configuration at seed 0, as ``mpa sim run`` drives it."""
    from mpa.agents.route_follower import RouteFollower
    from mpa.sim.engine import Engine

    eng = Engine(scene, SimConfig(max_steps=steps))
    st = eng.reset(1, seed=0)
    driver = RouteFollower(ignore_agents=naive)
    driver.reset(eng, st)
    ego, agents, valid = [st.ego[0]], [st.agents[0]], [st.agent_valid[0]]
    out = None
    while not st.done[0]:
        st, out = eng.step_plans(st, driver.plan_batch(eng, st))
        ego.append(st.ego[0])
        agents.append(st.agents[0])
        valid.append(st.agent_valid[0])
    outcome = (
        "collision"
        if out is not None and out.collision[0]
        else ("complete" if out is not None and out.route_complete[0] else "other")
    )
    return np.asarray(ego), np.asarray(agents), np.asarray(valid), outcome


def build_scene(
    seed: int,
    town: str = "A",
    layout: str | None = None,
    safety: str | None = None,
    split: str = "train",
    max_tries: int = 12,
) -> Scene:
    """One scene, deterministic from (seed, town, layout, safety)."""
    if town not in TOWNS:
        raise InputError(f"unknown town {town!r}; known: A, B")
    if safety is not None and safety not in SAFETY_KINDS:
        raise InputError(f"unknown safety-critical kind {safety!r}; known: {', '.join(SAFETY_KINDS)}")
    style = TOWNS[town]
    for attempt in range(max_tries):
        rng = np.random.default_rng([seed, attempt, ord(town)])
        lay_name = layout or (str(rng.choice(SAFETY_LAYOUTS[safety])) if safety else str(rng.choice(LAYOUTS)))
        if lay_name not in LAYOUT_BUILDERS:
            raise InputError(f"unknown layout {lay_name!r}; known: {', '.join(LAYOUTS)}")
        lay = LAYOUT_BUILDERS[lay_name](rng, style.lane_width)
        if safety == "oncoming_turn" and lay.maneuver != "left":
            continue
        if style.left_hand:
            lay = mirror(lay)
        full = _path(lay.net, lay.ego_lanes)
        v_nom = 0.8 * style.speed_limit
        length = DRIVE_SECONDS * v_nom / 0.9
        cum = cumulative_length(full)
        if cum[-1] < lay.ego_start + length + 5:
            length = cum[-1] - lay.ego_start - 5
        route = polyline_interp(full, cum, np.arange(lay.ego_start, lay.ego_start + length, 1.0))[0]
        h0 = np.arctan2(route[1, 1] - route[0, 1], route[1, 0] - route[0, 0])
        ego0 = np.array([route[0, 0], route[0, 1], h0, v_nom])
        draft = Draft()
        populate(lay, style, rng, draft, route, density=0.6 if safety else 1.0)
        meta = {"layout": lay_name, "maneuver": lay.maneuver, "seed": seed, "attempt": attempt, "town": town}
        base = _scene_from(lay, style, draft, route, np.tile(ego0, (LOG_STEPS, 1)), "tmp", split, meta, None)
        road = lay.net.drivable()
        if safety:
            naive_ego, *_, outcome = _drive(_with_points(base, road), naive=True)
            s_naive, _, _ = polyline_project(naive_ego[:, :2], route)
            add_adversary(safety, lay, style, rng, draft, route, s_naive)
            meta["safety"] = safety
        splats = GaussianCloud.concat(
            road_splats(road, lay.net.markings, style, rng) + roadside_splats(road, style, rng, draft.parked)
        )
        scene = _scene_from(lay, style, draft, route, np.tile(ego0, (LOG_STEPS, 1)), "tmp", split, meta, splats)
        ego_log, agent_rows, valid, outcome = _drive(scene, naive=False)
        if outcome != "complete":
            continue
        if safety:
            *_, naive_outcome = _drive(scene, naive=True)
            if naive_outcome != "collision":
                continue
        # the expert log: the route follower's drive; agents as they moved in it
        ego_rows = _pad_rows(ego_log)[:, :4]
        logs = [
            r if s.controller == "log" else _pad_rows(agent_rows[:, i])
            for i, (s, r) in enumerate(zip(draft.specs, draft.rows))
        ]
        draft.rows = logs
        scene_id = f"{town}_{lay_name}_{'sc_' + safety + '_' if safety else ''}{seed:04d}"
        return _scene_from(lay, style, draft, route, ego_rows, scene_id, split, meta, splats)
    raise InputError(
        f"no feasible scene for seed {seed}, town {town}, layout {layout}, safety {safety} in {max_tries} tries"
    )


SPLAT_RADIUS = 70.0  # [m] the world is splatted only this close to the route (the cameras' reach)


def _near_route(cloud: GaussianCloud, route: np.ndarray, radius: float) -> GaussianCloud:
    from scipy.spatial import cKDTree

    dense = resample(route, 1.0)
    d, _ = cKDTree(dense).query(cloud.means[:, :2], distance_upper_bound=radius + 1.0)
    return cloud.select(d <= radius)


def _pad_rows(x: np.ndarray) -> np.ndarray:
    """Rows of a drive padded (last row repeated) or cut to LOG_STEPS."""
    if len(x) >= LOG_STEPS:
        return x[:LOG_STEPS]
    return np.concatenate([x, np.repeat(x[-1:], LOG_STEPS - len(x), 0)])


def _with_points(scene: Scene, road) -> Scene:
    """A splat-free copy with ground points on the road (used for the quick naive timing run)."""
    from dataclasses import replace

    from mpa.scene.splatting import _grid_in

    ground = _grid_in(road, 0.5, np.random.default_rng(0))
    return replace(scene, ground_points=ground, obstacle_points=np.zeros((0, 3)))
