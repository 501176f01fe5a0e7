"""Compiled iLQR iterations (numba), the hot path of ``ILQRTracker``.

Same algebra as ``ILQRTracker._backward`` / ``_forward_update`` (the NumPy reference path,
which the tests check this against). Compiled because the per-step matrix recursion on
5x5 matrices is dominated by NumPy call overhead: ~7 ms per plan in NumPy vs ~20 us here.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

TWO_PI = 2.0 * math.pi


@njit(cache=True, inline="always")
def _wrap(a):
    return (a + math.pi) % TWO_PI - math.pi


@njit(cache=True)
def _step(state, u, prm, nxt, u_out, A):
    dt, wb = prm[0], prm[1]
    max_acc, max_rate, max_steer, vmin = prm[2], prm[3], prm[4], prm[5]
    a = min(max(u[0], -max_acc), max_acc)
    r = min(max(u[1], -max_rate), max_rate)
    x, y, h, v, d = state[0], state[1], state[2], state[3], state[4]
    nxt[0] = x + v * math.cos(h) * dt
    nxt[1] = y + v * math.sin(h) * dt
    nxt[2] = _wrap(h + v * math.tan(d) / wb * dt)
    nxt[3] = v + a * dt
    dn = min(max(d + r * dt, -max_steer), max_steer)
    nxt[4] = dn
    u_out[0] = a
    u_out[1] = (dn - d) / dt
    vl = v
    if -vmin <= v <= vmin:
        vl = vmin if v >= 0.0 else -vmin
    for i in range(5):
        for j in range(5):
            A[i, j] = 1.0 if i == j else 0.0
    A[0, 2] = -vl * math.sin(h) * dt
    A[0, 3] = math.cos(h) * dt
    A[1, 2] = vl * math.cos(h) * dt
    A[1, 3] = math.sin(h) * dt
    A[2, 3] = math.tan(d) / wb * dt
    A[2, 4] = vl * dt / (wb * math.cos(d) ** 2)


@njit(cache=True, inline="always")
def _err(states, ref, k, a):
    e = states[k, a] - ref[k, a]
    return _wrap(e) if a == 2 else e


@njit(cache=True)
def _rollout(x0, inputs, prm, states, applied, jac):
    n = inputs.shape[0]
    states[0, :] = x0
    for k in range(n):
        _step(states[k], inputs[k], prm, states[k + 1], applied[k], jac[k])


@njit(cache=True)
def _backward(states, inputs, jac, ref, q, r, qtr, rtr, dt, K_all, kappa_all, P, Pn, rho, rhon, Acl, tmp):
    """LQR backward recursion with diagonal costs q, r, qtr, rtr; written as explicit
    loops over 5x5 matrices so that nothing is allocated per step."""
    n = inputs.shape[0]
    for a in range(5):
        for c in range(5):
            P[a, c] = 0.0
        P[a, a] = q[a] + qtr[a]
        rho[a] = q[a] * _err(states, ref, n, a)
    for i in range(n - 1, -1, -1):
        A = jac[i]
        u0, u1 = inputs[i, 0], inputs[i, 1]
        # M = R + Rtr + B^T P B, with B = dt * [e3 e4]
        m00 = r[0] + rtr[0] + dt * dt * P[3, 3]
        m01 = dt * dt * P[3, 4]
        m10 = dt * dt * P[4, 3]
        m11 = r[1] + rtr[1] + dt * dt * P[4, 4]
        det = m00 * m11 - m01 * m10
        i00, i01, i10, i11 = m11 / det, -m01 / det, -m10 / det, m00 / det
        # K = -inv (B^T P A); B^T P = dt * P[3:5, :]
        for c in range(5):
            s3 = 0.0
            s4 = 0.0
            for m in range(5):
                s3 += P[3, m] * A[m, c]
                s4 += P[4, m] * A[m, c]
            s3 *= dt
            s4 *= dt
            K_all[i, 0, c] = -(i00 * s3 + i01 * s4)
            K_all[i, 1, c] = -(i10 * s3 + i11 * s4)
        g0 = r[0] * u0 + dt * rho[3]
        g1 = r[1] * u1 + dt * rho[4]
        k0 = -(i00 * g0 + i01 * g1)
        k1 = -(i10 * g0 + i11 * g1)
        kappa_all[i, 0] = k0
        kappa_all[i, 1] = k1
        # closed loop A + B K
        for a in range(5):
            for c in range(5):
                Acl[a, c] = A[a, c]
        for c in range(5):
            Acl[3, c] += dt * K_all[i, 0, c]
            Acl[4, c] += dt * K_all[i, 1, c]
        # tmp = P B kappa + rho (vector), then rho_new = Q e + K^T(...) + Acl^T tmp
        for a in range(5):
            tmp[a] = dt * (P[a, 3] * k0 + P[a, 4] * k1) + rho[a]
        w0 = r[0] * (k0 + u0) + rtr[0] * k0
        w1 = r[1] * (k1 + u1) + rtr[1] * k1
        for c in range(5):
            s = q[c] * _err(states, ref, i, c) + K_all[i, 0, c] * w0 + K_all[i, 1, c] * w1
            for a in range(5):
                s += Acl[a, c] * tmp[a]
            rhon[c] = s
        # P_new = Q + Qtr + K^T (R + Rtr) K + Acl^T P Acl
        for a in range(5):
            for c in range(5):
                s = 0.0
                for m in range(5):
                    s += P[a, m] * Acl[m, c]
                Pn[a, c] = s
        for a in range(5):
            for c in range(5):
                s = (r[0] + rtr[0]) * K_all[i, 0, a] * K_all[i, 0, c] + (r[1] + rtr[1]) * K_all[i, 1, a] * K_all[
                    i, 1, c
                ]
                for m in range(5):
                    s += Acl[m, a] * Pn[m, c]
                if a == c:
                    s += q[a] + qtr[a]
                P[a, c] = s
        for a in range(5):
            rho[a] = rhon[a]


@njit(cache=True)
def _solve_one(x0, ref, inputs0, q, r, qtr, rtr, prm, iterations, threshold, out_states, out_inputs):
    n = inputs0.shape[0]
    dt = prm[0]
    states = np.empty((n + 1, 5))
    applied = np.empty((n, 2))
    jac = np.empty((n, 5, 5))
    new_states = np.empty((n + 1, 5))
    new_inputs = np.empty((n, 2))
    new_jac = np.empty((n, 5, 5))
    K_all = np.empty((n, 2, 5))
    kappa_all = np.empty((n, 2))
    P = np.empty((5, 5))
    Pn = np.empty((5, 5))
    Acl = np.empty((5, 5))
    rho = np.empty(5)
    rhon = np.empty(5)
    tmp = np.empty(5)
    delta = np.empty(5)
    cur = np.empty(5)
    u = np.empty(2)
    _rollout(x0, inputs0, prm, states, applied, jac)
    iters = 0
    for _ in range(iterations):
        _backward(states, applied, jac, ref, q, r, qtr, rtr, dt, K_all, kappa_all, P, Pn, rho, rhon, Acl, tmp)
        new_states[0, :] = states[0]
        for k in range(n):
            for j in range(5):
                delta[j] = new_states[k, j] - states[k, j]
            delta[2] = _wrap(delta[2])
            for j in range(2):
                acc = applied[k, j] + kappa_all[k, j]
                for m in range(5):
                    acc += K_all[k, j, m] * delta[m]
                u[j] = acc
            cur[:] = new_states[k]
            cur[2] = _wrap(cur[2])
            _step(cur, u, prm, new_states[k + 1], new_inputs[k], new_jac[k])
        diff = 0.0
        for k in range(n):
            for j in range(2):
                diff += (new_inputs[k, j] - applied[k, j]) ** 2
        states[:, :] = new_states
        applied[:, :] = new_inputs
        jac[:, :, :] = new_jac
        iters += 1
        if math.sqrt(diff) < threshold:
            break
    out_states[:, :] = states
    out_inputs[:, :] = applied
    return iters


@njit(cache=True)
def solve_serial(x0, ref, inputs0, q, r, qtr, rtr, prm, iterations, threshold):
    """Same as ``solve_batch`` on one thread (small batches: no thread start-up cost)."""
    b, n = inputs0.shape[0], inputs0.shape[1]
    out_states = np.empty((b, n + 1, 5))
    out_inputs = np.empty((b, n, 2))
    iters = np.zeros(b, dtype=np.int64)
    for p in range(b):
        iters[p] = _solve_one(
            x0[p], ref[p], inputs0[p], q, r, qtr, rtr, prm, iterations, threshold, out_states[p], out_inputs[p]
        )
    return out_states, out_inputs, iters


@njit(cache=True, parallel=True)
def solve_batch(x0, ref, inputs0, q, r, qtr, rtr, prm, iterations, threshold):
    """x0 (B,5), ref (B,N+1,5), warm-start inputs (B,N,2) -> states, inputs, iterations run.

    Plans are independent, so they are spread over the CPU cores (prange); each plan's
    result does not depend on the batch it came in.
    """
    b, n = inputs0.shape[0], inputs0.shape[1]
    out_states = np.empty((b, n + 1, 5))
    out_inputs = np.empty((b, n, 2))
    iters = np.zeros(b, dtype=np.int64)
    for p in prange(b):
        iters[p] = _solve_one(
            x0[p], ref[p], inputs0[p], q, r, qtr, rtr, prm, iterations, threshold, out_states[p], out_inputs[p]
        )
    return out_states, out_inputs, iters
