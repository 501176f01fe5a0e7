"""The batched closed-loop engine: B worlds of one scene stepped together.

``step`` takes controls (B, 2); ``step_plans`` takes ego-frame plans (B, H, 2) and runs the
batched iLQR tracker first. Worlds are independent: a batch of B worlds gives the same
numbers as B single runs, and ``WorldState.fork`` rolls many candidates out of one state.
Order inside a step follows HUGSIM: time advances, agents move (seeing the ego's pre-step
state), the ego moves, then collisions, route completion and termination are evaluated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from mpa._points_kernel import PointGrid, count_in_boxes
from mpa.config import SimConfig
from mpa.errors import InputError
from mpa.geometry import boxes_overlap, cumulative_length, planar_boxes, polyline_interp, polyline_project
from mpa.scene.model import Scene
from mpa.sim.agents import PATH_SPACING, AgentContext, build_agent_context, step_agents
from mpa.sim.dynamics import KinematicBicycle
from mpa.sim.rewards import principle_rewards
from mpa.sim.state import StepOutput, WorldState
from mpa.sim.tracker import ILQRTracker, validate_plans


class DrivableRaster:
    """Occupancy grid of the drivable polygons for O(1) on-road lookups."""

    def __init__(self, polygons: tuple[np.ndarray, ...], resolution: float = 0.25):
        area = shapely.union_all([shapely.Polygon(p) for p in polygons]) if polygons else shapely.Polygon()
        minx, miny, maxx, maxy = area.bounds if not area.is_empty else (0, 0, 1, 1)
        self.origin = np.array([minx - 1.0, miny - 1.0])
        self.res = resolution
        nx = int(np.ceil((maxx - minx + 2) / resolution))
        ny = int(np.ceil((maxy - miny + 2) / resolution))
        xs = self.origin[0] + (np.arange(nx) + 0.5) * resolution
        ys = self.origin[1] + (np.arange(ny) + 0.5) * resolution
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        self.grid = shapely.contains_xy(area, gx, gy) if not area.is_empty else np.zeros((nx, ny), bool)

    @staticmethod
    def from_lines(lines, resolution: float = 0.25, half_width: float = 0.3) -> DrivableRaster:
        """Grid marking the cells within ``half_width`` of any polyline (lane centre lines)."""
        from mpa.scene.roads import resample

        pts = (
            np.concatenate([resample(np.asarray(ln, float), resolution / 2) for ln in lines])
            if lines
            else np.zeros((1, 2))
        )
        r = DrivableRaster.__new__(DrivableRaster)
        r.res = resolution
        r.origin = pts.min(0) - 1.0
        size = np.ceil((pts.max(0) - r.origin + 1.0) / resolution).astype(int) + 1
        r.grid = np.zeros(tuple(size), bool)
        k = int(np.ceil(half_width / resolution))
        ij = np.floor((pts - r.origin) / resolution).astype(np.int64)
        for dx in range(-k, k + 1):  # a small stencil, once per scene
            for dy in range(-k, k + 1):
                if (dx * dx + dy * dy) * resolution**2 <= half_width**2 + 1e-9:
                    q = np.clip(ij + [dx, dy], 0, np.array(size) - 1)
                    r.grid[q[:, 0], q[:, 1]] = True
        return r

    def contains(self, xy: np.ndarray) -> np.ndarray:
        ij = np.floor((xy - self.origin) / self.res).astype(np.int64)
        ok = (
            (ij[..., 0] >= 0)
            & (ij[..., 0] < self.grid.shape[0])
            & (ij[..., 1] >= 0)
            & (ij[..., 1] < self.grid.shape[1])
        )
        ij = np.where(ok[..., None], ij, 0)
        return ok & self.grid[ij[..., 0], ij[..., 1]]


@dataclass
class SceneContext:
    """Everything static about a scene that the engine needs, precomputed once."""

    scene: Scene
    agents: AgentContext
    route: np.ndarray
    route_cum: np.ndarray
    drivable: DrivableRaster
    lane_raster: DrivableRaster
    obstacle_points: np.ndarray
    obstacle_grid: PointGrid
    route_tree: object
    route_window: int  # route segments searched around the previous progress

    @staticmethod
    def build(scene: Scene) -> SceneContext:
        from scipy.spatial import cKDTree

        obstacles = np.asarray(scene.obstacle_points, float).reshape(-1, 3)
        seg = np.linalg.norm(np.diff(scene.route, axis=0), axis=-1)
        window = int(np.clip(np.ceil(60.0 / max(np.median(seg), 1e-3)), 16, len(scene.route) - 1))
        return SceneContext(
            scene=scene,
            agents=build_agent_context(scene),
            route=scene.route,
            route_cum=cumulative_length(scene.route),
            drivable=DrivableRaster(scene.drivable_area),
            lane_raster=DrivableRaster.from_lines([ln.centerline for ln in scene.lanes]),
            obstacle_points=obstacles,
            obstacle_grid=PointGrid.build(obstacles),
            route_tree=cKDTree(scene.route),
            route_window=window,
        )


class Engine:
    def __init__(self, scene: Scene, config: SimConfig = SimConfig()):
        if abs(scene.dt - config.dt) > 1e-9:
            raise InputError(f"scene {scene.id!r} has dt={scene.dt}, the simulator runs at dt={config.dt}")
        self.config = config
        self.ctx = SceneContext.build(scene)
        self.dynamics = KinematicBicycle(config.vehicle, config.dt)
        self.tracker = ILQRTracker(config.tracker)
        self.v_max = float(scene.speed_limit)

    @property
    def scene(self) -> Scene:
        return self.ctx.scene

    # ------------------------------------------------------------------ reset
    def reset(self, batch_size: int = 1, seed: int = 0) -> WorldState:
        """B identical worlds at the start of the expert log; traffic jitter drawn from seed."""
        scene, cfg = self.scene, self.config
        a = scene.num_agents
        rng = np.random.default_rng(seed)
        jitter_v = 1.0 + cfg.traffic_jitter * rng.uniform(-1, 1, a)
        jitter_h = 1.0 + cfg.traffic_jitter * rng.uniform(-1, 1, a)
        e0 = scene.ego_log[0]
        ego = np.tile([e0[0], e0[1], e0[2], e0[3], 0.0], (batch_size, 1))
        agents = np.tile(scene.agent_log[:, 0][None], (batch_size, 1, 1)) if a else np.zeros((batch_size, 0, 4))
        s0 = np.zeros((batch_size, a))
        if a:
            # arc position of each agent's start on its own path
            for j in range(a):  # once per episode, not per step
                n_pts = int(np.ceil(self.ctx.agents.path_total[j] / PATH_SPACING)) + 1
                path = self.ctx.agents.path[j, :n_pts]
                s0[:, j] = polyline_project(scene.agent_log[j, 0, :2][None], path)[0][0]
        progress = self._route_progress(ego[:, :2])[0]
        return WorldState(
            ego=ego,
            agents=agents,
            agent_s=s0,
            agent_valid=np.tile(scene.agent_log_valid[:, 0][None], (batch_size, 1))
            if a
            else np.zeros((batch_size, 0), bool),
            idm_v0=np.tile((self.ctx.agents.v0 * jitter_v)[None], (batch_size, 1)),
            idm_headway=np.tile((self.ctx.agents.headway * jitter_h)[None], (batch_size, 1)),
            step=np.zeros(batch_size, np.int64),
            progress=progress,
            rc=self.route_completion(ego[:, :2]),
            done=np.zeros(batch_size, bool),
            last_control=np.zeros((batch_size, 2)),
        )

    def reset_worlds(self, seeds) -> WorldState:
        """One world per seed, each as ``reset(1, seed)`` makes it (a batch of episodes)."""
        return WorldState.concat([self.reset(1, seed=int(s)) for s in seeds])

    # ------------------------------------------------------------- route helpers
    def _route_progress(self, xy: np.ndarray, s_prev: np.ndarray | None = None):
        """Arc length along the route and distance to it. With ``s_prev`` only a window of
        segments around the previous progress is searched (cheaper, and a route passing
        near itself cannot make the ego jump ahead)."""
        ctx = self.ctx
        if s_prev is None or ctx.route_window >= len(ctx.route) - 1:
            s, lat, _ = polyline_project(xy, ctx.route, ctx.route_cum)
            return s, np.abs(lat)
        w = ctx.route_window
        k0 = np.clip(np.searchsorted(ctx.route_cum, s_prev - 15.0) - 1, 0, len(ctx.route) - 1 - w)
        idx = k0[:, None] + np.arange(w + 1)  # (B, W+1) points of the window
        a, seg = ctx.route[idx[:, :-1]], ctx.route[idx[:, 1:]] - ctx.route[idx[:, :-1]]
        seglen2 = np.maximum((seg**2).sum(-1), 1e-12)
        rel = xy[:, None] - a
        t = np.clip((rel * seg).sum(-1) / seglen2, 0.0, 1.0)
        d2 = ((rel - t[..., None] * seg) ** 2).sum(-1)
        k = d2.argmin(1)
        rows = np.arange(len(xy))
        s = ctx.route_cum[idx[rows, k]] + t[rows, k] * np.sqrt(seglen2[rows, k])
        return s, np.sqrt(d2[rows, k])

    def route_completion(self, xy: np.ndarray) -> np.ndarray:
        """HUGSIM: (index of the nearest route point + 1) / (0.9 x number of points)."""
        _, nearest = self.ctx.route_tree.query(xy)
        return (nearest + 1) / (0.9 * len(self.ctx.route))

    def route_point(self, s: np.ndarray):
        return polyline_interp(self.ctx.route, self.ctx.route_cum, s)

    # ------------------------------------------------------------------ boxes
    def ego_box5(self, ego: np.ndarray) -> np.ndarray:
        """(B, 5) the ego's planar boxes (``mpa.geometry.PlanarBox``)."""
        vp = self.config.vehicle
        return planar_boxes(ego[:, 0], ego[:, 1], ego[:, 2], vp.length, vp.width)

    def agent_box5(self, agents: np.ndarray) -> np.ndarray:
        """(B, A, 5) the agents' planar boxes."""
        c = self.ctx.agents
        return planar_boxes(agents[..., 0], agents[..., 1], agents[..., 2], c.length, c.width)

    def static_collision(self, ego: np.ndarray) -> np.ndarray:
        """> N static obstacle points strictly inside the ego box (HUGSIM bg_collision_det)."""
        vp = self.config.vehicle
        if len(self.ctx.obstacle_points) == 0:
            return np.zeros(len(ego), bool)
        boxes = np.stack(
            [
                ego[:, 0],
                ego[:, 1],
                np.zeros(len(ego)),
                np.full(len(ego), vp.width),
                np.full(len(ego), vp.length),
                np.full(len(ego), vp.height),
                ego[:, 2],
            ],
            -1,
        )
        return count_in_boxes(self.ctx.obstacle_grid, boxes) > self.config.background_collision_points

    # ------------------------------------------------------------------- step
    def step_plans(self, state: WorldState, plans: np.ndarray) -> tuple[WorldState, StepOutput]:
        plans = validate_plans(plans, self.config.plan_horizon)
        if len(plans) != state.batch_size:
            raise InputError(f"got {len(plans)} plans for {state.batch_size} worlds")
        controls = self.tracker.track(plans, state.ego[:, 3], state.ego[:, 4]).control
        return self.step(state, controls)

    def step(self, state: WorldState, controls: np.ndarray) -> tuple[WorldState, StepOutput]:
        cfg = self.config
        controls = np.asarray(controls, float)
        if controls.shape != (state.batch_size, 2):
            raise InputError(f"controls must have shape ({state.batch_size}, 2), got {controls.shape}")
        controls = self.dynamics.clip_control(controls)
        live = ~state.done
        t_next = int(state.step.max()) + 1 if np.all(state.step == state.step[0]) else None
        if t_next is None:
            raise InputError("all worlds of a batch must be at the same step")
        vp = cfg.vehicle
        agents, agent_s, agent_valid = step_agents(
            self.ctx.agents,
            state.agents,
            state.agent_s,
            state.agent_valid,
            state.idm_v0,
            state.idm_headway,
            state.ego,
            t_next,
            cfg.dt,
            vp.length,
            vp.width,
        )
        ego = self.dynamics.forward(state.ego, controls)
        hit_agent = (
            (boxes_overlap(self.ego_box5(ego)[:, None], self.agent_box5(agents)) & agent_valid).any(1)
            if agents.shape[1]
            else np.zeros(len(ego), bool)
        )
        hit_static = self.static_collision(ego)
        corners = np.stack(
            [
                ego[:, :2]
                + np.stack(
                    [np.cos(ego[:, 2]) * dx - np.sin(ego[:, 2]) * dy, np.sin(ego[:, 2]) * dx + np.cos(ego[:, 2]) * dy],
                    -1,
                )
                for dx, dy in (
                    (vp.length / 2, vp.width / 2),
                    (vp.length / 2, -vp.width / 2),
                    (-vp.length / 2, vp.width / 2),
                    (-vp.length / 2, -vp.width / 2),
                )
            ],
            1,
        )
        off_road = self.ctx.drivable.contains(corners).sum(1) < 2
        progress, route_dist = self._route_progress(ego[:, :2], state.progress)
        rc_now = self.route_completion(ego[:, :2])
        off_route = route_dist > cfg.off_route_distance
        complete = rc_now >= 1.0
        rewards = principle_rewards(
            state.progress, progress, route_dist, hit_agent | hit_static | off_road, ego[:, 3], self.v_max
        )
        terminated = hit_agent | hit_static | off_route | complete
        truncated = ~terminated & (t_next >= cfg.max_steps)
        # finished worlds stay frozen (their outputs are masked by ``live``)
        keep = lambda new, old: np.where(live.reshape((-1,) + (1,) * (new.ndim - 1)), new, old)  # noqa: E731
        new_state = state.replace(
            ego=keep(ego, state.ego),
            agents=keep(agents, state.agents),
            agent_s=keep(agent_s, state.agent_s),
            agent_valid=keep(agent_valid, state.agent_valid),
            step=state.step + 1,
            progress=keep(progress, state.progress),
            rc=keep(np.maximum(state.rc, rc_now), state.rc),
            done=state.done | terminated | truncated,
            last_control=keep(controls, state.last_control),
        )
        out = StepOutput(
            rewards=np.where(live[:, None], rewards, 0.0),
            collision_agent=hit_agent & live,
            collision_static=hit_static & live,
            off_road=off_road & live,
            off_route=off_route & live,
            route_complete=complete & live,
            terminated=terminated & live,
            truncated=truncated & live,
            rc=rc_now,
            control=controls,
        )
        return new_state, out

    # ------------------------------------------------------------- rollouts
    def rollout_plans(self, state: WorldState, plans: np.ndarray, steps: int) -> tuple[WorldState, np.ndarray]:
        """Follow each world's fixed plan (B, H, 2) for ``steps`` steps: at elapsed time tau the
        tracker gets the plan resampled at tau + k * plan_dt (linear in time, extrapolated
        past the end) in the current ego frame. Returns final state and rewards (steps, B, 4)."""
        from mpa.geometry import ego_to_world, world_to_ego

        cfg = self.config
        plans = validate_plans(plans, cfg.plan_horizon)
        world = np.concatenate([state.ego[:, None, :2], ego_to_world(plans, state.ego_pose)], 1)  # (B, H+1, 2)
        times = np.arange(cfg.plan_horizon + 1) * cfg.plan_dt
        rewards = []
        for i in range(steps):  # loop over time only
            tau = (i * cfg.dt) + times[1:]
            k = np.clip(np.searchsorted(times, tau, side="right") - 1, 0, len(times) - 2)
            w = ((tau - times[k]) / cfg.plan_dt)[None, :, None]
            targets = world[:, k] + w * (world[:, k + 1] - world[:, k])
            state, out = self.step_plans(state, world_to_ego(targets, state.ego_pose))
            rewards.append(out.rewards)
        return state, np.stack(rewards)
