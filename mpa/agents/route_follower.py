"""Privileged reference driver: follows the route with IDM speed control on ground truth."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpa.agents.base import Agent, Decision
from mpa.geometry import polyline_project, world_to_ego
from mpa.sim.agents import idm_accel
from mpa.sim.engine import Engine
from mpa.sim.state import WorldState


@dataclass
class RouteFollower(Agent):
    """Plans (B, H, 2) along the route; speed from IDM against the nearest agent on the route
    ahead (cars and pedestrians), capped by the speed limit and a lateral-acceleration limit
    on the route curvature. Vectorized over worlds."""

    v_target: float | None = None
    time_headway: float = 1.5
    min_gap: float = 3.0
    a_max: float = 1.5
    b_comf: float = 2.0
    max_lat_accel: float = 2.0
    corridor: float = 1.2  # [m] ego half width + margin: an agent whose box comes closer to the route is in the way
    conflict_margin: float = 6.0  # [m] along-route clearance kept from a crossing agent
    prediction_times: tuple[float, ...] = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0)
    ignore_agents: bool = False  # the "naive" driver of the safety-critical checks

    def act(self, engine: Engine, state: WorldState, weights=None, enabled=None) -> Decision:
        return Decision.of_plans(self._plans(engine, state))

    def _plans(self, engine: Engine, state: WorldState) -> np.ndarray:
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
        # leader on the route corridor, now or predicted: each agent moves at constant
        # velocity over the next seconds; where it will stand on the corridor when the ego
        # would get there, it counts as a stopped obstacle (yielding at crossings)
        gap = np.full(b, np.inf)
        lead_v = np.zeros(b)
        if state.agents.shape[1] and not self.ignore_agents:
            ag = state.agents
            a = ag.shape[1]
            times = np.asarray(self.prediction_times)
            vel = ag[..., 3:4] * np.stack([np.cos(ag[..., 2]), np.sin(ag[..., 2])], -1)  # (B, A, 2)
            pred = ag[:, :, None, :2] + times[None, None, :, None] * vel[:, :, None]  # (B, A, T, 2)
            sa, lat, _ = polyline_project(pred, ctx.route, ctx.route_cum)  # (B, A, T)
            half = self.corridor + ctx.agents.width[None, :, None] / 2
            on = state.agent_valid[..., None] & (np.abs(lat) < half) & (sa > s0[:, None, None])
            length = 0.5 * (ctx.agents.length[None, :, None] + cfg.vehicle.length)
            g = sa - s0[:, None, None] - length
            now = on[..., 0]
            # following: the agent is on the route now -> IDM against its current gap and speed
            g_now = np.where(now, g[..., 0], np.inf)
            # crossing: it will be on the route where the ego, keeping its speed, would be then
            ego_s = s0[:, None, None] + np.maximum(v, 2.0)[:, None, None] * times[None, None]
            conflict = on & ~now[..., None] & (np.abs(ego_s - sa) < self.conflict_margin + length)
            g_cross = np.where(conflict, g, np.inf).min(-1)
            both = np.concatenate([g_now, g_cross], 1)  # (B, 2A)
            k = both.argmin(1)
            gap = both[np.arange(b), k]
            speed_now = np.where(k < a, ag[np.arange(b), np.minimum(k, a - 1), 3], 0.0)
            lead_v = np.where(np.isfinite(gap), speed_now, 0.0)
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
