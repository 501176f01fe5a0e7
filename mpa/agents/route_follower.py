"""Privileged reference driver: follows the route with IDM speed control on ground truth."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpa.geometry import polyline_project, world_to_ego
from mpa.sim.agents import idm_accel
from mpa.sim.engine import Engine
from mpa.sim.state import WorldState


@dataclass
class RouteFollower:
    """Plans (B, H, 2) along the route; speed from IDM against the nearest agent on the route
    ahead (cars and pedestrians), capped by the speed limit and a lateral-acceleration limit
    on the route curvature. Vectorized over worlds."""

    v_target: float | None = None
    time_headway: float = 1.5
    min_gap: float = 3.0
    a_max: float = 1.5
    b_comf: float = 2.0
    max_lat_accel: float = 2.0
    corridor: float = 2.2  # [m] half width in which an agent counts as on the route

    def plan_batch(self, engine: Engine, state: WorldState) -> np.ndarray:
        cfg = engine.config
        ctx = engine.ctx
        ego = state.ego
        b = len(ego)
        s0, _, _ = polyline_project(ego[:, :2], ctx.route, ctx.route_cum)
        v = ego[:, 3]
        v_des = np.full(b, self.v_target if self.v_target is not None else engine.v_max * 0.8)
        # curvature speed cap from heading change over the next 20 m of route
        ahead = np.linspace(0, 20, 11)
        _, head = engine.route_point(s0[:, None] + ahead)
        dh = np.abs(np.angle(np.exp(1j * (head[:, 1:] - head[:, :-1])))).max(1) / 2.0
        curv = dh + 1e-6
        v_des = np.minimum(v_des, np.sqrt(self.max_lat_accel / curv))
        # leader on the route corridor
        gap = np.full(b, np.inf)
        lead_v = np.zeros(b)
        if state.agents.shape[1]:
            sa, lat, _ = polyline_project(state.agents[..., :2], ctx.route, ctx.route_cum)  # (B, A)
            width = ctx.agents.width[None]
            on = state.agent_valid & (np.abs(lat) < self.corridor + width / 2) & (sa > s0[:, None])
            g = sa - s0[:, None] - 0.5 * (ctx.agents.length[None] + cfg.vehicle.length)
            g = np.where(on, g, np.inf)
            k = g.argmin(1)
            gap = g[np.arange(b), k]
            lead_v = np.where(np.isfinite(gap), state.agents[np.arange(b), k, 3], 0.0)
        has = np.isfinite(gap)
        # IDM acceleration, held over the plan horizon
        h, dt = cfg.plan_horizon, cfg.plan_dt
        speeds = np.empty((b, h))
        s = s0.copy()
        vk = v.copy()
        sk = np.empty((b, h))
        gap_k = np.where(has, gap, 1e6)
        for k in range(h):  # loop over the 6 plan steps, vectorized over worlds
            acc = idm_accel(
                vk,
                v_des,
                np.maximum(gap_k, 0.1),
                np.where(has, vk - lead_v, 0.0),
                self.time_headway,
                self.min_gap,
                self.a_max,
                self.b_comf,
            )
            acc = np.clip(acc, -4.0, self.a_max)
            v_next = np.maximum(vk + acc * dt, 0.0)
            s = s + 0.5 * (vk + v_next) * dt
            gap_k = gap_k - 0.5 * (vk + v_next) * dt + lead_v * dt
            vk = v_next
            speeds[:, k], sk[:, k] = vk, s
        pts, _ = engine.route_point(sk)
        return world_to_ego(pts, ego[:, :3])

    def plan(self, engine: Engine, state: WorldState) -> np.ndarray:
        return self.plan_batch(engine, state)
