"""Compiled IDM leader search (numba): for every follower, the nearest other road user on
its lane path ahead. Candidates are tested pair by pair with cheap early rejects; a NumPy
version of the same test is kept in ``agents.find_leaders_numpy`` as the reference."""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange


@njit(cache=True, parallel=True)
def find_leaders(
    agent_xy,
    agent_yaw,
    agent_s,
    follower,
    others_xy,
    others_len,
    others_w,
    others_ok,
    path,
    path_total,
    spacing,
    lane_half_width,
    length,
    lookahead,
    samples,
):
    b, a = follower.shape
    n_oth = others_xy.shape[1]
    lmax = path.shape[1]
    gap = np.full((b, a), np.inf)
    lead = np.full((b, a), -1, dtype=np.int64)
    step = lookahead / (samples - 1)
    for w in prange(b):
        for i in range(a):
            if not follower[w, i]:
                continue
            c, s_ = math.cos(agent_yaw[w, i]), math.sin(agent_yaw[w, i])
            for o in range(n_oth):
                if o == i or not others_ok[w, o]:
                    continue
                dx = others_xy[w, o, 0] - agent_xy[w, i, 0]
                dy = others_xy[w, o, 1] - agent_xy[w, i, 1]
                if dx * dx + dy * dy > (lookahead + 10.0) ** 2 or dx * c + dy * s_ < -5.0:
                    continue
                best, kbest = np.inf, -1
                for k in range(samples):
                    sk = min(max(agent_s[w, i] + k * step, 0.0), path_total[i])
                    f = sk / spacing
                    j = min(max(int(math.floor(f)), 0), lmax - 2)
                    t = f - j
                    px = path[i, j, 0] + t * (path[i, j + 1, 0] - path[i, j, 0])
                    py = path[i, j, 1] + t * (path[i, j + 1, 1] - path[i, j, 1])
                    d2 = (px - others_xy[w, o, 0]) ** 2 + (py - others_xy[w, o, 1]) ** 2
                    if d2 < best:
                        best, kbest = d2, k
                if kbest <= 0 or kbest >= samples - 1:
                    continue
                if math.sqrt(best) >= lane_half_width[i] + 0.5 * others_w[w, o]:
                    continue
                g = kbest * step - 0.5 * (length[i] + others_len[w, o])
                if g < gap[w, i]:
                    gap[w, i], lead[w, i] = g, o
    return gap, lead
