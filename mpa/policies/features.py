"""Policy inputs: ego status / history / route features, targets and auxiliary ground truth.

Shared by the dataset builder (from expert logs) and the closed-loop agent (from the engine),
so training and deployment compute the same features.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mpa.errors import FormatError
from mpa.geometry import polyline_interp, polyline_project, world_to_ego

HISTORY = 4  # past poses at 0.5 s (2 log steps) spacing
LANDMARKS = 5  # route points ahead every 8 m
EGO_DIM = 4 + 3 + 3 * HISTORY + 2 * LANDMARKS  # v, a, yaw rate, speed limit | command | history | landmarks
HORIZON = 6
MAX_AGENTS = 8
MAX_LANES = 8
LANE_POINTS = 4


def command_of(route: np.ndarray, route_cum: np.ndarray, pose: np.ndarray) -> int:
    """UniAD command: 0 right, 1 left, 2 straight, from the route 20 m ahead."""
    s, _, _ = polyline_project(pose[None, :2], route, route_cum)
    p, _ = polyline_interp(route, route_cum, s + 20.0)
    lat = world_to_ego(p[None], pose[None, :3])[0, 0, 1]
    return 1 if lat > 2.0 else (0 if lat < -2.0 else 2)


def ego_features(
    history_poses: np.ndarray,
    v: float,
    a: float,
    yaw_rate: float,
    speed_limit: float,
    route: np.ndarray,
    route_cum: np.ndarray,
) -> np.ndarray:
    """history_poses (HISTORY + 1, 3): oldest first, the current pose last."""
    pose = history_poses[-1]
    cmd = np.zeros(3)
    cmd[command_of(route, route_cum, pose)] = 1.0
    past = world_to_ego(history_poses[:-1, None, :2], np.broadcast_to(pose, (HISTORY, 3)))[:, 0]
    past_yaw = np.angle(np.exp(1j * (history_poses[:-1, 2] - pose[2])))
    s, _, _ = polyline_project(pose[None, :2], route, route_cum)
    marks, _ = polyline_interp(route, route_cum, s + 8.0 * np.arange(1, LANDMARKS + 1))
    marks = world_to_ego(marks[None], pose[None])[0]
    return np.concatenate([[v, a, yaw_rate, speed_limit], cmd, np.c_[past, past_yaw].ravel(), marks.ravel()]).astype(
        np.float32
    )


def history_features(
    history: list[np.ndarray], dt: float, speed_limit: float, route: np.ndarray, route_cum: np.ndarray
) -> np.ndarray:
    """The ego features of the last pose of ``history`` (poses [x, y, yaw, v], oldest first, the
    current one last): the past poses every second step, acceleration and yaw rate from the last
    two (0 for a lone pose). What a policy sees in closed loop and what counterfactual data stores."""
    cur = history[-1]
    past = np.stack([history[max(len(history) - 1 - 2 * k, 0)][:3] for k in range(HISTORY, 0, -1)] + [cur[:3]])
    prev = history[-2] if len(history) > 1 else cur
    a = (cur[3] - prev[3]) / dt
    yr = np.angle(np.exp(1j * (cur[2] - prev[2]))) / dt
    return ego_features(past, cur[3], a, yr, speed_limit, route, route_cum)


def agent_targets(pose: np.ndarray, boxes: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(MAX_AGENTS, 6): nearest valid agents in the ego frame (x, y, cos, sin, l, w) + padding;
    column 6 is the existence flag."""
    out = np.zeros((MAX_AGENTS, 7), np.float32)
    if len(boxes) == 0:
        return out
    local = world_to_ego(boxes[None, :, :2], pose[None])[0]
    d = np.where(valid, np.hypot(local[:, 0], local[:, 1]), np.inf)
    order = np.argsort(d)[:MAX_AGENTS]
    order = order[np.isfinite(d[order]) & (d[order] < 40.0)]
    yaw = boxes[order, 2] - pose[2]
    out[: len(order)] = np.c_[
        local[order], np.cos(yaw), np.sin(yaw), boxes[order, 3], boxes[order, 4], np.ones(len(order))
    ]
    return out


def lane_targets(pose: np.ndarray, lane_points: np.ndarray) -> np.ndarray:
    """(MAX_LANES, LANE_POINTS, 2): the nearest lane pieces (LANE_POINTS points 2 m apart)
    in the ego frame; lane_points (L, LANE_POINTS, 2) precomputed per scene."""
    out = np.zeros((MAX_LANES, LANE_POINTS, 2), np.float32)
    if len(lane_points) == 0:
        return out
    local = world_to_ego(lane_points.reshape(1, -1, 2), pose[None])[0].reshape(lane_points.shape)
    d = np.hypot(local[:, 1, 0], local[:, 1, 1])
    order = np.argsort(d)[:MAX_LANES]
    out[: len(order)] = local[order]
    return out


def lane_pieces(lanes, spacing: float = 2.0, step: float = 4.0) -> np.ndarray:
    """Every lane cut into pieces of LANE_POINTS points (``spacing`` apart), one every ``step`` m."""
    from mpa.geometry import cumulative_length

    pieces = []
    for lane in lanes:
        cum = cumulative_length(lane.centerline)
        for s0 in np.arange(0.0, max(cum[-1] - spacing * (LANE_POINTS - 1), 0.0) + 1e-9, step):
            p, _ = polyline_interp(lane.centerline, cum, s0 + spacing * np.arange(LANE_POINTS))
            pieces.append(p)
    return np.asarray(pieces, np.float32).reshape(-1, LANE_POINTS, 2)


def set_feature_normalizer(mean_buf, std_buf, ego: np.ndarray) -> None:
    """Copy the features' mean / std into a model's buffers. A feature that never varied in
    training (e.g. the train town's speed limit) keeps scale 1: dividing by ~0 would blow up any
    other value at deployment."""
    import torch

    std = ego.std(0)
    mean_buf.copy_(torch.as_tensor(ego.mean(0)))
    std_buf.copy_(torch.as_tensor(np.where(std < 1e-2, 1.0, std)))


def check_config_features(cfg: object, path: Path, prefix: str = "") -> None:
    """A loaded config must match this version's feature layout (ego features, plan length)."""
    for name, want in (("ego_dim", EGO_DIM), ("horizon", HORIZON)):
        if hasattr(cfg, name) and getattr(cfg, name) != want:
            raise FormatError(path, f"{prefix}{name}", f"{getattr(cfg, name)}, but the features have {want}")
