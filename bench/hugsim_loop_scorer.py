"""A plain per-frame loop over shapely polygons with HUGSIM's ScoreCalculator semantics.

It is the baseline the vectorized scorer is timed against (HUGSIM's own evaluator is this
kind of loop and needs CUDA and open3d, which this machine lacks), and a second, independent
reading of the semantics: bench_sim checks that both give the same numbers.
"""

from __future__ import annotations

import numpy as np
from shapely.geometry import Polygon

from mpa.metrics.episode import ScoringEpisode


def _rect(x, y, w, l, yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    return Polygon(
        [
            (x + dx * c - dy * s, y + dx * s + dy * c)
            for dx, dy in ((l / 2, w / 2), (l / 2, -w / 2), (-l / 2, -w / 2), (-l / 2, w / 2))
        ]
    )


def _bg_hits(points, x, y, z, w, l, h, yaw, threshold=100):
    c, s = np.cos(yaw), np.sin(yaw)
    lx = c * (points[:, 0] - x) + s * (points[:, 1] - y)
    ly = -s * (points[:, 0] - x) + c * (points[:, 1] - y)
    dz = points[:, 2] - z
    return int(((np.abs(lx) < l / 2) & (np.abs(ly) < w / 2) & (dz > 0) & (dz < h)).sum()) > threshold


def _no_collision(ep, ego_box, traj, obs_frames):
    _, _, z, w, l, h, _ = ego_box
    for idx, (x, y, yaw) in enumerate(traj):
        if _bg_hits(ep.scene_xyz, x, y, z, w, l, h, yaw):
            return 0.0
        ego = _rect(x, y, w, l, yaw)
        f = obs_frames[min(idx, len(obs_frames) - 1)]
        for j in range(ep.obj_boxes.shape[1]):
            if ep.obj_valid[f, j] and ep.obj_is_car[f, j]:
                b = ep.obj_boxes[f, j]
                if ego.intersects(_rect(b[0], b[1], b[3], b[4], b[6])):
                    return 0.0
    return 1.0


def score(ep: ScoringEpisode) -> dict[str, float]:
    per = []
    for i in range(ep.num_frames):
        if not ep.is_key_frame[i] or ep.plan_len[i] < 2:
            continue
        eb = ep.ego_box[i]
        n = int(ep.plan_len[i])
        dt = float(ep.plan_dt[i])
        traj = np.vstack([[eb[0], eb[1], eb[6]], ep.plan[i, :n]])
        if np.linalg.norm(traj[-1, :2] - traj[0, :2]) < 1:
            traj[:, 2] = traj[0, 2]
        # walk the recorded frames at t, t + dt, ... (HUGSIM's obs_lists)
        obs, t, j, last = [], ep.timestamps[i], i, ep.timestamps[i] + n * dt
        while t <= last + 1e-5:
            if abs(t - ep.timestamps[j]) < 1e-5:
                obs.append(j)
                t += dt
            j += 1
            if j >= ep.num_frames:
                break
        nc = _no_collision(ep, eb, traj, obs)
        # DAC: 2 x 2 cells of the footprint must hold ground points
        dac = 1.0
        for x, y, yaw in traj:
            c, s = np.cos(yaw), np.sin(yaw)
            gx = c * (ep.ground_xy[:, 0] - x) + s * (ep.ground_xy[:, 1] - y)
            gy = -s * (ep.ground_xy[:, 0] - x) + c * (ep.ground_xy[:, 1] - y)
            xb, yb = np.linspace(-eb[4] / 2, eb[4] / 2, 3), np.linspace(-eb[3] / 2, eb[3] / 2, 3)
            cnt = sum(
                bool(((xb[a] < gx) & (gx < xb[a + 1]) & (yb[b] < gy) & (gy < yb[b + 1])).any())
                for a in range(2)
                for b in range(2)
            )
            if cnt / 4 < 0.3:
                dac = 0.0
                break
            if cnt / 4 < 0.5:
                dac = 0.5
        ttc = 1.0
        vel = np.diff(traj[:, :2], axis=0) / dt
        vel = np.vstack([vel[0], vel])
        for t_shift in (0.5, 1.0):
            shifted = traj.copy()
            shifted[:, :2] += vel * t_shift
            if _no_collision(ep, eb, shifted, obs) == 0.0:
                ttc = 0.0
                break
        # comfort in the current ego frame
        c, s = np.cos(eb[6]), np.sin(eb[6])
        lx = c * (traj[:, 0] - eb[0]) + s * (traj[:, 1] - eb[1])
        ly = -s * (traj[:, 0] - eb[0]) + c * (traj[:, 1] - eb[1])
        yaw = traj[:, 2] - eb[6]
        com = 1.0
        if len(traj) >= 4:
            speed = np.hypot(np.diff(lx) / dt, np.diff(ly) / dt)
            dyaw = np.diff(yaw)
            dyaw = np.where(dyaw > np.pi, dyaw - 2 * np.pi, dyaw)
            dyaw = np.where(dyaw < -np.pi, dyaw + 2 * np.pi, dyaw) / dt
            acc = np.diff(speed) / dt
            ok = (
                np.all(acc <= 2.40)
                and np.all(acc >= -4.05)
                and np.all(np.abs(np.diff(acc) / dt) <= 8.37)
                and np.all(np.abs(np.diff(dyaw) / dt) <= 1.93)
                and np.all(np.abs(dyaw) <= 0.95)
            )
            com = 1.0 if ok else 0.0
        per.append((nc, dac, ttc, com, nc * dac * (5 * ttc + 2 * com) / 7))
    m = np.mean(per, axis=0)
    rc = min(float(np.max(ep.rc)), 1.0)
    return {
        "rc": 100 * rc,
        "nc": 100 * m[0],
        "dac": 100 * m[1],
        "ttc": 100 * m[2],
        "com": 100 * m[3],
        "hdscore": 100 * m[4] * rc,
    }
