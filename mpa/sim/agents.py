"""Agent controllers, vectorized over worlds (B) and agents (A).

Every agent has a controller code; each controller computes its update for the agents it
drives (masks, no Python loop over agents or worlds), and the results are merged.
  log                replay of the recorded rows; invalid where the log is invalid.
  constant_velocity  straight motion at the first logged speed and heading.
  idm                Intelligent Driver Model along a lane path, leader = nearest agent or
                     the ego within the lane ahead.
  pedestrian         walks a path at a set speed from a start time.
  attacker           HUGSIM's AttackPlanner idea: among a lattice of kinematically feasible
                     constant-(acceleration, yaw rate) trajectories, drive the one that gets
                     closest to the ego's predicted positions while keeping clear of others.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpa.geometry import cumulative_length, polyline_interp, wrap_angle
from mpa.scene.model import CONTROLLERS, Scene

LOG, CONST_VEL, IDM, PEDESTRIAN, ATTACKER, LOG_IDM = range(len(CONTROLLERS))
LOOKAHEAD = 60.0  # [m] leader search distance along an agent's path
LOOKAHEAD_SAMPLES = 31
PATH_SPACING = 0.5  # [m]
LEADER_BACKEND = "numba"  # "numpy" runs the reference form


@dataclass(frozen=True)
class AgentContext:
    """Static per-agent data of a scene (A agents, paths padded to L points)."""

    controller: np.ndarray  # (A,) int
    length: np.ndarray
    width: np.ndarray
    height: np.ndarray
    is_car: np.ndarray  # (A,) bool: vehicles (NC counts only these)
    names: tuple[str, ...]  # HUGSIM class names
    path: np.ndarray  # (A, L, 2) resampled every PATH_SPACING metres of arc length
    path_total: np.ndarray  # (A,) true path lengths
    lane_half_width: np.ndarray  # (A,)
    v0: np.ndarray
    headway: np.ndarray
    min_gap: np.ndarray
    a_max: np.ndarray
    b_comf: np.ndarray
    ped_speed: np.ndarray
    start_time: np.ndarray
    attack_v_max: np.ndarray
    attack_until: np.ndarray  # [s] end of each attacker's attack window
    log: np.ndarray  # (A, T, 4)
    log_valid: np.ndarray  # (A, T)
    log_steps: np.ndarray  # (A,) recorded steps of log_idm agents (0 for the others)
    log_s: np.ndarray  # (A, T) arc length of each log row along the agent's path

    @property
    def num_agents(self) -> int:
        return len(self.controller)


def build_agent_context(scene: Scene) -> AgentContext:
    a = scene.num_agents
    paths, widths = [], []
    ctrl = np.array([CONTROLLERS.index(s.controller) for s in scene.agents], dtype=np.int64)
    for i, spec in enumerate(scene.agents):
        if spec.controller in ("idm", "log_idm"):
            path = scene.lane_path(spec.params["lanes"])
            widths.append(min(scene.lane(lid).width for lid in spec.params["lanes"]) / 2)
        elif spec.controller == "pedestrian":
            path = np.asarray(spec.params["path"], float)
            widths.append(0.5)
        else:
            row = scene.agent_log[i, 0]
            path = np.stack([row[:2], row[:2] + 1e-3 * np.array([np.cos(row[2]), np.sin(row[2])])])
            widths.append(1.75)
        paths.append(path)
    # Resample every path at a uniform arc spacing so that arc length -> point is an O(1)
    # index (no per-agent searchsorted in the hot loop).
    totals = np.array([cumulative_length(p)[-1] for p in paths]) if a else np.zeros(0)
    lmax = int(np.ceil(max(totals.max() if a else 0.0, PATH_SPACING) / PATH_SPACING)) + 2
    path = np.zeros((a, lmax, 2))
    for i, p in enumerate(paths):  # once per scene load
        c = cumulative_length(p)
        sk = np.arange(lmax) * PATH_SPACING
        inside, _ = polyline_interp(p, c, np.minimum(sk, c[-1]))
        d = p[-1] - p[-2]
        d = d / max(np.linalg.norm(d), 1e-9)
        beyond = np.maximum(sk - c[-1], 0.0)[:, None] * d  # straight extension past the end
        path[i] = inside + beyond

    def param(key, default, controllers=None):
        return np.array(
            [
                float(s.params.get(key, default)) if controllers is None or s.controller in controllers else default
                for s in scene.agents
            ]
        )

    return AgentContext(
        controller=ctrl,
        length=np.array([s.length for s in scene.agents]),
        width=np.array([s.width for s in scene.agents]),
        height=np.array([s.height for s in scene.agents]),
        is_car=np.array([s.kind in ("car", "truck", "bus") for s in scene.agents], bool),
        names=tuple(
            "pedestrian" if s.kind == "pedestrian" else ("car" if s.kind in ("car", "truck", "bus") else s.kind)
            for s in scene.agents
        ),
        path=path,
        path_total=totals,
        lane_half_width=np.array(widths),
        v0=param("v0", scene.speed_limit),
        headway=param("time_headway", 1.5),
        min_gap=param("min_gap", 2.0),
        a_max=param("a_max", 1.5),
        b_comf=param("b_comf", 2.0),
        ped_speed=param("speed", 1.4),
        start_time=param("start_time", 0.0),
        attack_v_max=param("v_max", 15.0),
        attack_until=param("attack_until", np.inf),
        log=scene.agent_log,
        log_valid=scene.agent_log_valid,
        log_steps=np.array(
            [int(s.params.get("log_steps", 0)) if s.controller == "log_idm" else 0 for s in scene.agents], np.int64
        ),
        log_s=_log_arc_positions(scene, paths),
    )


def _log_arc_positions(scene: Scene, paths: list[np.ndarray]) -> np.ndarray:
    from mpa.geometry import polyline_project

    out = np.zeros(scene.agent_log.shape[:2])
    for i, spec in enumerate(scene.agents):  # once per scene load
        if spec.controller == "log_idm":
            out[i] = polyline_project(scene.agent_log[i, :, :2], paths[i])[0]
    return out


def _interp_paths(ctx: AgentContext, s: np.ndarray):
    """Positions (B, A, ..., 2) and headings at arc lengths s (B, A, ...) along each agent's path."""
    lmax = ctx.path.shape[1]
    s = np.clip(s, 0.0, ctx.path_total.reshape((1, -1) + (1,) * (s.ndim - 2)))
    f = s / PATH_SPACING
    k = np.clip(np.floor(f).astype(np.int64), 0, lmax - 2)
    t = (f - k)[..., None]
    aj = np.arange(s.shape[1]).reshape((1, -1) + (1,) * (s.ndim - 2))
    p0, p1 = ctx.path[aj, k], ctx.path[aj, k + 1]
    seg = p1 - p0
    return p0 + t * seg, np.arctan2(seg[..., 1], seg[..., 0])


def _path_points(ctx: AgentContext, agent_index: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points (n, K, 2) at arc lengths s (n, K) along the paths of agents ``agent_index`` (n,)."""
    lmax = ctx.path.shape[1]
    s = np.clip(s, 0.0, ctx.path_total[agent_index][:, None])
    f = s / PATH_SPACING
    k = np.clip(np.floor(f).astype(np.int64), 0, lmax - 2)
    t = (f - k)[..., None]
    p0 = ctx.path[agent_index[:, None], k]
    return p0 + t * (ctx.path[agent_index[:, None], k + 1] - p0)


def find_leaders_numpy(ctx, agents, agent_s, follower, others_xy, others_len, others_w, others_ok):
    """Reference NumPy form of the compiled leader search: gap (B, A) and leader index."""
    b, a = follower.shape
    ds = np.linspace(0.0, LOOKAHEAD, LOOKAHEAD_SAMPLES)
    rel = others_xy[:, None] - agents[:, :, None, :2]  # (B, A, A+1, 2)
    fwd = rel[..., 0] * np.cos(agents[..., 2])[..., None] + rel[..., 1] * np.sin(agents[..., 2])[..., None]
    cand = follower[..., None] & others_ok[:, None] & ((rel**2).sum(-1) <= (LOOKAHEAD + 10.0) ** 2) & (fwd >= -5.0)
    cand[:, np.arange(a), np.arange(a)] = False
    bi, ai, oi = np.nonzero(cand)
    gap = np.full((b, a, others_xy.shape[1]), np.inf)
    if len(bi):
        samples = _path_points(ctx, ai, agent_s[bi, ai][:, None] + ds)
        d2 = ((samples - others_xy[bi, oi][:, None]) ** 2).sum(-1)
        kmin = d2.argmin(-1)
        dmin = np.sqrt(d2[np.arange(len(kmin)), kmin])
        ok = (dmin < ctx.lane_half_width[ai] + 0.5 * others_w[bi, oi]) & (kmin > 0) & (kmin < LOOKAHEAD_SAMPLES - 1)
        gap[bi, ai, oi] = np.where(ok, ds[kmin] - 0.5 * (ctx.length[ai] + others_len[bi, oi]), np.inf)
    lead = gap.argmin(-1)
    lead_gap = np.take_along_axis(gap, lead[..., None], -1)[..., 0]
    return lead_gap, np.where(np.isfinite(lead_gap), lead, -1)


def idm_accel(v, v0, gap, dv, headway, min_gap, a_max, b_comf):
    s_star = min_gap + np.maximum(0.0, v * headway + v * dv / (2 * np.sqrt(a_max * b_comf)))
    free = 1.0 - (v / np.maximum(v0, 1e-3)) ** 4
    return a_max * (free - (s_star / np.maximum(gap, 0.1)) ** 2)


def step_agents(
    ctx: AgentContext, agents, agent_s, valid, v0, headway, ego, t_next: int, dt: float, ego_length, ego_width
):
    """Advance all agents one step. Returns (agents (B, A, 4), agent_s, valid)."""
    b, a = valid.shape
    if a == 0:
        return agents, agent_s, valid
    ctrl = ctx.controller[None].repeat(b, 0)
    new = agents.copy()
    new_s = agent_s.copy()
    new_valid = valid.copy()

    # --- log replay
    tlog = min(t_next, ctx.log.shape[1] - 1)
    is_log = ctrl == LOG
    in_log = t_next < ctx.log.shape[1]
    log_rows = np.broadcast_to(ctx.log[:, tlog], (b, a, 4))
    log_ok = np.broadcast_to(ctx.log_valid[:, tlog] & in_log, (b, a))
    new = np.where(is_log[..., None], log_rows, new)
    new_valid = np.where(is_log, log_ok, new_valid)

    # --- recorded agents continued by IDM: replay while the recording lasts
    replaying = (ctrl == LOG_IDM) & (t_next < ctx.log_steps[None])
    new = np.where(replaying[..., None], log_rows, new)
    new_s = np.where(replaying, ctx.log_s[:, tlog][None], new_s)

    # --- constant velocity
    cv = ctrl == CONST_VEL
    moved = agents.copy()
    moved[..., 0] += agents[..., 3] * np.cos(agents[..., 2]) * dt
    moved[..., 1] += agents[..., 3] * np.sin(agents[..., 2]) * dt
    new = np.where(cv[..., None], moved, new)

    # --- IDM along the lane path with leader detection (others + ego)
    idm = ((ctrl == IDM) | ((ctrl == LOG_IDM) & ~replaying)) & valid
    if idm.any():
        others_xy = np.concatenate([agents[..., :2], ego[:, None, :2]], 1)  # (B, A+1, 2)
        others_v = np.concatenate([agents[..., 3], ego[:, None, 3]], 1)
        others_len = np.concatenate([np.broadcast_to(ctx.length, (b, a)), np.broadcast_to(ego_length, (b, 1))], 1)
        others_w = np.concatenate([np.broadcast_to(ctx.width, (b, a)), np.broadcast_to(ego_width, (b, 1))], 1)
        others_ok = np.concatenate([valid, np.ones((b, 1), bool)], 1)
        if LEADER_BACKEND == "numba":
            from mpa.sim._leader_kernel import find_leaders

            lead_gap, lead = find_leaders(
                np.ascontiguousarray(agents[..., :2]),
                np.ascontiguousarray(agents[..., 2]),
                agent_s,
                idm,
                others_xy,
                others_len,
                others_w,
                others_ok,
                ctx.path,
                ctx.path_total,
                PATH_SPACING,
                ctx.lane_half_width,
                ctx.length,
                LOOKAHEAD,
                LOOKAHEAD_SAMPLES,
            )
        else:
            lead_gap, lead = find_leaders_numpy(ctx, agents, agent_s, idm, others_xy, others_len, others_w, others_ok)
        lead_v = np.take_along_axis(others_v, np.maximum(lead, 0), -1)
        v = agents[..., 3]
        has_lead = np.isfinite(lead_gap)
        acc = idm_accel(
            v,
            v0,
            np.where(has_lead, lead_gap, 1e6),
            np.where(has_lead, v - lead_v, 0.0),
            headway,
            ctx.min_gap,
            ctx.a_max,
            ctx.b_comf,
        )
        acc = np.clip(acc, -8.0, ctx.a_max)
        v_next = np.maximum(v + acc * dt, 0.0)
        s_next = agent_s + v_next * dt
        pos, head = _interp_paths(ctx, s_next)
        idm_rows = np.concatenate([pos, head[..., None], v_next[..., None]], -1)
        new = np.where(idm[..., None], idm_rows, new)
        new_s = np.where(idm, s_next, new_s)
        new_valid = np.where(idm, s_next < ctx.path_total[None], new_valid)

    # --- pedestrians walking a path from their start time
    ped = (ctrl == PEDESTRIAN) & valid
    if ped.any():
        walking = ((t_next - 1) * dt) >= ctx.start_time[None] - 1e-9  # the step that starts at start_time moves
        v_next = np.broadcast_to(np.where(walking, ctx.ped_speed[None], 0.0), (b, a))
        s_next = agent_s + v_next * dt
        pos, head = _interp_paths(ctx, s_next)
        rows = np.concatenate([pos, head[..., None], v_next[..., None]], -1)
        new = np.where(ped[..., None], rows, new)
        new_s = np.where(ped, np.minimum(s_next, ctx.path_total[None]), new_s)

    # --- attackers
    att = (ctrl == ATTACKER) & valid
    if att.any():
        cols = np.flatnonzero(ctx.controller == ATTACKER)  # the lattice search runs for these agents only
        moved = attacker_step(ctx, agents, valid, ego, dt, (t_next - 1) * dt, cols)
        new[:, cols] = np.where(att[:, cols, None], moved, new[:, cols])
    return new, new_s, new_valid


ATTACK_ACCELS = np.array([-4.0, -2.0, 0.0, 1.5, 3.0])
ATTACK_YAW_RATES = np.array([-0.5, -0.25, 0.0, 0.25, 0.5])
ATTACK_HORIZON = 8  # steps (2 s)


def attacker_step(ctx: AgentContext, agents, valid, ego, dt, time_s: float, cols=None):
    """One step of the agents ``cols`` (C,) (default: all), (B, C, 4): each picks the lattice
    trajectory that cuts into the ego's predicted path while keeping clear of every other agent.
    Rows of agents that are no attackers are garbage (masked by the caller)."""
    b, a = valid.shape
    cols = np.arange(a) if cols is None else np.asarray(cols)
    acc, yr = np.meshgrid(ATTACK_ACCELS, ATTACK_YAW_RATES, indexing="ij")
    acc, yr = acc.ravel(), yr.ravel()  # (S,)
    n = len(acc)
    own = agents[:, cols]  # (B, C, 4)
    x = np.repeat(own[..., None, :], n, -2)  # (B, C, S, 4)
    traj = np.empty((b, len(cols), n, ATTACK_HORIZON, 4))
    vmax = ctx.attack_v_max[None, cols, None]
    for k in range(ATTACK_HORIZON):  # loop over the short horizon only
        v = np.clip(x[..., 3] + acc * dt, 0.0, vmax)
        yaw = wrap_angle(x[..., 2] + yr * dt * np.minimum(v, 1.0))
        x = np.stack([x[..., 0] + v * np.cos(yaw) * dt, x[..., 1] + v * np.sin(yaw) * dt, yaw, v], -1)
        traj[..., k, :] = x
    t = (np.arange(ATTACK_HORIZON) + 1) * dt
    ego_pred = ego[:, None, :2] + t[:, None] * (
        ego[:, None, 3:4] * np.stack([np.cos(ego[:, 2]), np.sin(ego[:, 2])], -1)[:, None]
    )
    # aim at where the ego will be at the end of the horizon (cut into its path) and stay
    # close to its predicted positions on the way
    dist_ego = np.linalg.norm(traj[..., :2] - ego_pred[:, None, None], axis=-1)  # (B, C, S, H)
    cost = dist_ego[..., -1] + 0.1 * dist_ego.mean(-1)
    # keep clear of the other agents (predicted at constant velocity)
    vel = agents[..., 3:4] * np.stack([np.cos(agents[..., 2]), np.sin(agents[..., 2])], -1)
    others = agents[:, :, None, :2] + t[None, None, :, None] * vel[:, :, None]  # (B, A, H, 2)
    d_oth = np.linalg.norm(traj[:, :, :, None, :, :2] - others[:, None, None], axis=-1).min(-1)  # (B, C, S, A)
    self_mask = np.eye(a, dtype=bool)[cols][None, :, None, :] | ~valid[:, None, None, :]
    clash = ((d_oth < 3.0) & ~self_mask).any(-1)
    cost = cost + 1e3 * clash
    best = cost.argmin(-1)
    attack = np.take_along_axis(traj[..., 0, :], best[..., None, None], -2)[..., 0, :]
    # after its attack window the attacker drives off straight ahead, speeding up
    v = np.minimum(own[..., 3] + 2.0 * dt, ctx.attack_v_max[None, cols])
    away = np.stack(
        [
            own[..., 0] + v * np.cos(own[..., 2]) * dt,
            own[..., 1] + v * np.sin(own[..., 2]) * dt,
            own[..., 2],
            v,
        ],
        -1,
    )
    return np.where((time_s < ctx.attack_until[cols])[None, :, None], attack, away)
