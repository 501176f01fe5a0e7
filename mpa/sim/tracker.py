"""Batched iLQR trajectory tracker of the nuPlan form, as HUGSIM configures it.

A plan (H ego-frame waypoints at ``discretization_time`` spacing) becomes a reference of
H + 1 poses (the current pose first), is completed to full states by nuPlan's least-squares
warm start, then refined by iLQR with trust-region costs. Everything is vectorized over a
batch of plans; the only Python loops run over the H time steps and the fixed number of
iterations. We re-implement rather than import nuPlan because nuPlan's devkit is not
installable here and its solver handles one plan per call.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpa.config import TrackerParams
from mpa.errors import InputError
from mpa.geometry import wrap_angle

N_STATES, N_INPUTS = 5, 2
PARALLEL_MIN_BATCH = 64  # below this, thread start-up costs more than it saves


def _lstsq_solve(normal: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """nuPlan solves its regularised normal equations with pinv; a Cholesky-free solve gives
    the same answer for the (positive definite) systems met in practice at a fraction of the
    cost, and we fall back to pinv for any singular batch."""
    try:
        sol = np.linalg.solve(normal, rhs)
        if np.all(np.isfinite(sol)):
            return sol
    except np.linalg.LinAlgError:
        pass
    return np.linalg.pinv(normal) @ rhs


def plan_headings(waypoints: np.ndarray) -> np.ndarray:
    """Heading of each waypoint (B, H) as the direction from the previous one (origin first).

    A waypoint that does not move keeps the previous heading (0 before the first move), so
    stopping plans do not get arbitrary yaw references.
    """
    prev = np.concatenate([np.zeros_like(waypoints[:, :1]), waypoints[:, :-1]], axis=1)
    d = waypoints - prev
    moving = np.hypot(d[..., 0], d[..., 1]) > 1e-3
    heading = np.arctan2(d[..., 1], d[..., 0])
    out = np.zeros(waypoints.shape[:2])
    last = np.zeros(waypoints.shape[0])
    for k in range(waypoints.shape[1]):  # loop over time, vectorized over plans
        last = np.where(moving[:, k], heading[:, k], last)
        out[:, k] = last
    return out


def validate_plans(plans: np.ndarray, horizon: int | None = None) -> np.ndarray:
    plans = np.asarray(plans, dtype=float)
    if plans.ndim == 2:
        plans = plans[None]
    if plans.ndim != 3 or plans.shape[-1] != 2:
        raise InputError(f"plans must have shape (B, H, 2) or (H, 2), got {plans.shape}")
    if horizon is not None and plans.shape[1] != horizon:
        raise InputError(f"plans must have {horizon} waypoints, got {plans.shape[1]}")
    if plans.shape[1] < 2:
        raise InputError("plans need at least 2 waypoints")
    if not np.all(np.isfinite(plans)):
        bad = np.argwhere(~np.isfinite(plans))[0]
        raise InputError(f"plan {bad[0]} waypoint {bad[1]} holds NaN or inf")
    return plans


@dataclass(frozen=True)
class TrackerResult:
    """First control (B, 2) plus the optimised trajectories (B, N+1, 5), (B, N, 2)."""

    control: np.ndarray
    states: np.ndarray
    inputs: np.ndarray
    iterations_run: np.ndarray  # (B,) iterations until convergence or the cap
    cost: np.ndarray  # (B,) tracking cost of the final iterate


class ILQRTracker:
    """Plans (B, H, 2) in the ego frame + speed / steering (B,) -> controls (B, 2)."""

    def __init__(self, params: TrackerParams = TrackerParams(), backend: str = "numba"):
        if backend not in ("numba", "numpy"):
            raise InputError(f"tracker backend must be 'numba' or 'numpy', got {backend!r}")
        self.backend = backend
        self.p = params
        self._prm = np.array(
            [
                params.discretization_time,
                params.wheelbase,
                params.max_acceleration,
                params.max_steering_angle_rate,
                params.max_steering_angle,
                params.min_velocity_linearization,
            ]
        )
        self.Q = np.diag(params.state_cost)
        self.R = np.diag(params.input_cost)
        self.Qtr = np.diag(params.state_trust_region)
        self.Rtr = np.diag(params.input_trust_region)
        self.Bm = np.zeros((N_STATES, N_INPUTS))
        self.Bm[3, 0] = self.Bm[4, 1] = params.discretization_time
        self._clip_lo = np.array([-params.max_acceleration, -params.max_steering_angle_rate])
        self._clip_hi = -self._clip_lo

    # ------------------------------------------------------------------ dynamics
    def _step(self, state: np.ndarray, u: np.ndarray):
        """One constrained Euler step for a batch: returns next state, applied input, A."""
        p = self.p
        dt, wb = p.discretization_time, p.wheelbase
        u = np.clip(u, self._clip_lo, self._clip_hi)
        x, y, h, v, d = (state[:, i] for i in range(5))
        nxt = np.empty_like(state)
        nxt[:, 0] = x + v * np.cos(h) * dt
        nxt[:, 1] = y + v * np.sin(h) * dt
        nxt[:, 2] = wrap_angle(h + v * np.tan(d) / wb * dt)
        nxt[:, 3] = v + u[:, 0] * dt
        d_next = np.clip(d + u[:, 1] * dt, -p.max_steering_angle, p.max_steering_angle)
        nxt[:, 4] = d_next
        u = np.stack([u[:, 0], (d_next - d) / dt], -1)
        vl = np.where(
            np.abs(v) <= p.min_velocity_linearization, np.where(v >= 0, 1.0, -1.0) * p.min_velocity_linearization, v
        )
        A = np.broadcast_to(np.eye(N_STATES), (len(state), N_STATES, N_STATES)).copy()
        A[:, 0, 2] = -vl * np.sin(h) * dt
        A[:, 0, 3] = np.cos(h) * dt
        A[:, 1, 2] = vl * np.cos(h) * dt
        A[:, 1, 3] = np.sin(h) * dt
        A[:, 2, 3] = np.tan(d) / wb * dt
        A[:, 2, 4] = vl * dt / (wb * np.cos(d) ** 2)
        return nxt, u, A

    def _rollout(self, x0: np.ndarray, inputs: np.ndarray):
        n = inputs.shape[1]
        states = np.empty((len(x0), n + 1, N_STATES))
        applied = np.empty_like(inputs)
        jac = np.empty((len(x0), n, N_STATES, N_STATES))
        states[:, 0] = x0
        for k in range(n):
            states[:, k + 1], applied[:, k], jac[:, k] = self._step(states[:, k], inputs[:, k])
        return states, applied, jac

    # ---------------------------------------------------------------- warm start
    def _warm_start(self, x0: np.ndarray, ref: np.ndarray):
        """nuPlan's complete_kinematic_state_and_inputs_from_poses + initial feedback."""
        p = self.p
        dt = p.discretization_time
        poses = ref[:, :, :3]
        b, n = poses.shape[:2]
        m = n - 1
        disp = np.diff(poses[:, :, :2], axis=1)  # (B, M, 2)
        dheading = wrap_angle(np.diff(poses[:, :, 2], axis=1))
        heading = poses[:, :-1, 2]
        # velocity / acceleration least squares with a jerk penalty
        A = np.zeros((b, 2 * m, m))
        cs = np.stack([np.cos(heading), np.sin(heading)], -1)  # (B, M, 2)
        A[:, :, 0] = (cs * dt).reshape(b, 2 * m)
        lower = np.tril(np.ones((m, m)), -1)[:, 1:] if m > 1 else np.zeros((m, 0))  # step k uses a_0..a_{k-1}
        A[:, :, 1:] = (cs[:, :, :, None] * dt**2 * lower[None, :, None, :]).reshape(b, 2 * m, m - 1)
        if m >= 3:
            band = -np.eye(m - 1)[:-1] + np.eye(m - 1, k=1)[:-1]
            Rj = np.concatenate([np.zeros((m - 2, 1)), band], 1)
            reg = p.jerk_penalty_warm_start_fit * Rj.T @ Rj
        else:
            reg = np.zeros((m, m))
        At = np.swapaxes(A, 1, 2)
        sol = _lstsq_solve(At @ A + reg, At @ disp.reshape(b, 2 * m, 1))
        v0, acc = sol[:, 0, 0], sol[:, 1:, 0]
        vel = v0[:, None] + np.concatenate([np.zeros((b, 1)), np.cumsum(acc * dt, 1)], 1)  # (B, M)
        # curvature / curvature rate least squares
        Ac = np.broadcast_to(np.tril(np.ones((m, m))), (b, m, m)).copy()
        Ac[:, :, 0] = vel * dt
        Ac[:, 1:, 1:] *= (vel[:, 1:] * dt**2)[:, :, None]
        Qc = p.curvature_rate_penalty_warm_start_fit * np.eye(m)
        Qc[0, 0] = 1e-10
        Act = np.swapaxes(Ac, 1, 2)
        solc = _lstsq_solve(Act @ Ac + Qc, Act @ dheading[:, :, None])
        k0, krate = solc[:, 0, 0], solc[:, 1:, 0]
        curv = k0[:, None] + np.concatenate([np.zeros((b, 1)), np.cumsum(krate * dt, 1)], 1)
        steer = np.arctan(p.wheelbase * curv)
        steer_rate = np.diff(steer, axis=1) / dt
        acc = np.concatenate([acc, acc[:, -1:]], 1) if acc.shape[1] else np.zeros((b, 1))
        steer_rate = np.concatenate([steer_rate, steer_rate[:, -1:]], 1) if steer_rate.shape[1] else np.zeros((b, 1))
        vel = np.concatenate([vel, vel[:, -1:] + acc[:, -1:] * dt], 1)
        steer = np.concatenate([steer, steer[:, -1:] + steer_rate[:, -1:] * dt], 1)
        inputs = np.stack([acc, steer_rate], -1)
        # feedback on the first input for the initial tracking error (nuPlan passes the
        # current state as "reference" and the fitted first state as "current"; kept as is)
        acc_fb = -p.k_velocity_error_feedback * (x0[:, 3] - vel[:, 0])
        ex, ey = poses[:, 0, 0] - x0[:, 0], poses[:, 0, 1] - x0[:, 1]
        eh = wrap_angle(poses[:, 0, 2] - x0[:, 2])
        lat = -ex * np.sin(x0[:, 2]) + ey * np.cos(x0[:, 2])
        steer_fb = -p.k_lateral_error * (lat + p.lookahead_distance_lateral_error * eh)
        rate_fb = -p.k_steering_angle_error_feedback * (x0[:, 4] - (steer_fb + steer[:, 0]))
        inputs[:, 0, 0] += acc_fb
        inputs[:, 0, 1] += rate_fb
        return inputs

    # ------------------------------------------------------------------- iLQR
    def _backward(self, states, inputs, jac, ref):
        err = states - ref
        err[..., 2] = wrap_angle(err[..., 2])
        b, n = inputs.shape[:2]
        Q, R, Qtr, Rtr, Bm = self.Q, self.R, self.Qtr, self.Rtr, self.Bm
        RR = R + Rtr
        P = np.broadcast_to(Q + Qtr, (b, N_STATES, N_STATES))
        rho = err[:, -1] @ Q  # Q symmetric
        K_all = np.empty((b, n, N_INPUTS, N_STATES))
        kappa_all = np.empty((b, n, N_INPUTS))
        for i in reversed(range(n)):
            A = jac[:, i]
            u = inputs[:, i]
            BtP = Bm.T @ P  # (B, 2, 5)
            M = RR + BtP @ Bm  # (B, 2, 2)
            det = M[:, 0, 0] * M[:, 1, 1] - M[:, 0, 1] * M[:, 1, 0]
            inv = np.stack([np.stack([M[:, 1, 1], -M[:, 0, 1]], -1), np.stack([-M[:, 1, 0], M[:, 0, 0]], -1)], -2)
            inv = inv / det[:, None, None]
            K = -inv @ (BtP @ A)
            kappa = -(inv @ (u @ R + rho @ Bm)[:, :, None])[:, :, 0]
            Acl = A + Bm @ K
            AclT = np.swapaxes(Acl, 1, 2)
            KT = np.swapaxes(K, 1, 2)
            P_new = Q + Qtr + KT @ RR @ K + AclT @ P @ Acl
            rho = (
                err[:, i] @ Q
                + (KT @ ((kappa + u) @ R)[:, :, None])[:, :, 0]
                + (KT @ (kappa @ Rtr)[:, :, None])[:, :, 0]
                + (AclT @ (P @ (Bm @ kappa[:, :, None])))[:, :, 0]
                + (AclT @ rho[:, :, None])[:, :, 0]
            )
            P = P_new
            K_all[:, i] = K
            kappa_all[:, i] = kappa
        return K_all, kappa_all

    def _forward_update(self, states, inputs, K, kappa):
        n = inputs.shape[1]
        new_states = np.empty_like(states)
        new_inputs = np.empty_like(inputs)
        jac = np.empty((len(states), n, N_STATES, N_STATES))
        new_states[:, 0] = states[:, 0]
        for k in range(n):
            delta = new_states[:, k] - states[:, k]
            delta[:, 2] = wrap_angle(delta[:, 2])
            u = inputs[:, k] + (K[:, k] @ delta[:, :, None])[:, :, 0] + kappa[:, k]
            cur = new_states[:, k].copy()
            cur[:, 2] = wrap_angle(cur[:, 2])
            new_states[:, k + 1], new_inputs[:, k], jac[:, k] = self._step(cur, u)
        return new_states, new_inputs, jac

    def _result(self, states, inputs, iters, ref) -> TrackerResult:
        return TrackerResult(
            control=inputs[:, 0].copy(),
            states=states,
            inputs=inputs,
            iterations_run=iters,
            cost=self.cost(states, inputs, ref),
        )

    def cost(self, states, inputs, ref) -> np.ndarray:
        err = states - ref
        err[..., 2] = wrap_angle(err[..., 2])
        return np.einsum("bni,ij,bnj->b", inputs, self.R, inputs) + np.einsum("bni,ij,bnj->b", err, self.Q, err)

    def track(self, plans: np.ndarray, speed: np.ndarray, steer: np.ndarray) -> TrackerResult:
        """Track ego-frame plans (B, H, 2) from speed (B,) and steering angle (B,)."""
        plans = validate_plans(plans)
        b, h = plans.shape[:2]
        speed = np.broadcast_to(np.asarray(speed, float), (b,))
        steer = np.broadcast_to(np.asarray(steer, float), (b,))
        if not (np.all(np.isfinite(speed)) and np.all(np.isfinite(steer))):
            raise InputError("tracker speed / steering hold NaN or inf")
        if np.any(np.abs(steer) >= np.pi / 2):
            raise InputError("tracker steering angle must lie within (-pi/2, pi/2)")
        ref = np.zeros((b, h + 1, N_STATES))
        ref[:, 1:, :2] = plans
        ref[:, 1:, 2] = plan_headings(plans)
        x0 = np.zeros((b, N_STATES))
        x0[:, 3], x0[:, 4] = speed, steer
        warm_inputs = self._warm_start(x0, ref)
        if self.backend == "numba":
            from mpa.sim._ilqr_kernel import solve_batch, solve_serial

            solve = solve_batch if b >= PARALLEL_MIN_BATCH else solve_serial
            states, inputs, iters = solve(
                x0,
                ref,
                warm_inputs,
                np.diag(self.Q).copy(),
                np.diag(self.R).copy(),
                np.diag(self.Qtr).copy(),
                np.diag(self.Rtr).copy(),
                self._prm,
                self.p.iterations,
                self.p.convergence_threshold,
            )
            return self._result(states, inputs, iters, ref)
        states, inputs, jac = self._rollout(x0, warm_inputs)
        active = np.ones(b, dtype=bool)
        iters = np.zeros(b, dtype=np.int64)
        for _ in range(self.p.iterations):
            K, kappa = self._backward(states, inputs, jac, ref)
            n_states, n_inputs, n_jac = self._forward_update(states, inputs, K, kappa)
            diff = np.linalg.norm((n_inputs - inputs).reshape(b, -1), axis=1)
            states = np.where(active[:, None, None], n_states, states)
            inputs = np.where(active[:, None, None], n_inputs, inputs)
            jac = np.where(active[:, None, None, None], n_jac, jac)
            iters += active
            active = active & (diff >= self.p.convergence_threshold)
            if not active.any():
                break
        return self._result(states, inputs, iters, ref)
