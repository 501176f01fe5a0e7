"""Pluggable observers: what a policy sees. Ground-truth state and a BEV raster here;
rendered cameras come with the rendering issue."""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from mpa.geometry import world_to_ego
from mpa.sim.engine import Engine
from mpa.sim.state import WorldState


class GroundTruthObserver:
    """Ego state, agents (ego frame) and the route ahead (ego frame)."""

    def __init__(self, max_agents: int = 32, route_points: int = 20, route_spacing: float = 2.0):
        self.max_agents, self.route_points, self.route_spacing = max_agents, route_points, route_spacing

    def space(self, engine: Engine) -> spaces.Space:
        inf = np.inf
        return spaces.Dict(
            {
                "ego": spaces.Box(-inf, inf, (5,), np.float64),
                "agents": spaces.Box(-inf, inf, (self.max_agents, 6), np.float64),
                "agents_valid": spaces.MultiBinary(self.max_agents),
                "route": spaces.Box(-inf, inf, (self.route_points, 2), np.float64),
            }
        )

    def observe(self, engine: Engine, state: WorldState, world: int = 0) -> dict:
        ego = state.ego[world]
        ag = state.agents[world]
        n = min(len(ag), self.max_agents)
        agents = np.zeros((self.max_agents, 6))
        valid = np.zeros(self.max_agents, np.int8)
        if n:
            local = world_to_ego(ag[None, :n, :2], ego[None, :3])[0]
            agents[:n, :2] = local
            agents[:n, 2] = ag[:n, 2] - ego[2]
            agents[:n, 3] = ag[:n, 3]
            agents[:n, 4] = engine.ctx.agents.length[:n]
            agents[:n, 5] = engine.ctx.agents.width[:n]
            valid[:n] = state.agent_valid[world, :n]
        s = state.progress[world] + np.arange(self.route_points) * self.route_spacing
        pts, _ = engine.route_point(s)
        route = world_to_ego(pts[None], ego[None, :3])[0]
        return {"ego": ego.copy(), "agents": agents, "agents_valid": valid, "route": route}


class BEVRasterObserver:
    """Ego-centred bird's-eye raster (C, H, W): drivable, lanes, route, vehicles, pedestrians, ego.
    The ego sits at 3/4 of the height facing up; ``resolution`` metres per pixel."""

    CHANNELS = ("drivable", "lanes", "route", "vehicles", "pedestrians", "ego")

    def __init__(self, size: int = 128, resolution: float = 0.5):
        self.size, self.res = size, resolution

    def space(self, engine: Engine) -> spaces.Space:
        return spaces.Box(0, 1, (len(self.CHANNELS), self.size, self.size), np.uint8)

    def _pixel_centres_world(self, ego: np.ndarray) -> np.ndarray:
        n = self.size
        rows, cols = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
        forward = (0.75 * n - rows - 0.5) * self.res
        left = (n / 2 - cols - 0.5) * self.res
        c, s = np.cos(ego[2]), np.sin(ego[2])
        return np.stack([ego[0] + c * forward - s * left, ego[1] + s * forward + c * left], -1), forward, left

    def observe(self, engine: Engine, state: WorldState, world: int = 0) -> np.ndarray:
        from mpa.geometry import polyline_project

        ego = state.ego[world]
        xy, fwd, left = self._pixel_centres_world(ego)
        out = np.zeros((len(self.CHANNELS), self.size, self.size), np.uint8)
        out[0] = engine.ctx.drivable.contains(xy)
        out[1] = engine.ctx.lane_raster.contains(xy)
        _, lat, _ = polyline_project(xy.reshape(-1, 2), engine.ctx.route, engine.ctx.route_cum)
        out[2] = (np.abs(lat) < 1.0).reshape(self.size, self.size)
        ag = state.agents[world]
        c = engine.ctx.agents
        if len(ag):
            local = world_to_ego(xy.reshape(1, -1, 2), ag[:, :3])  # (A, P, 2) pixel centres in agent frames
            inside = (np.abs(local[..., 0]) <= c.length[:, None] / 2) & (np.abs(local[..., 1]) <= c.width[:, None] / 2)
            inside &= state.agent_valid[world][:, None]
            ped = np.array([n == "pedestrian" for n in c.names])
            out[3] = inside[~ped].any(0).reshape(self.size, self.size) if (~ped).any() else 0
            out[4] = inside[ped].any(0).reshape(self.size, self.size) if ped.any() else 0
        vp = engine.config.vehicle
        out[5] = (np.abs(fwd) <= vp.length / 2) & (np.abs(left) <= vp.width / 2)
        return out


OBSERVERS = {"gt": GroundTruthObserver, "bev": BEVRasterObserver}
