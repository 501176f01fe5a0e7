"""MPA's four principle rewards (appendix): route progress, distance to route, collision /
off-road, over-speed. Each is a separate column; weights are configuration."""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np


class Principle(enum.IntEnum):
    ROUTE = 0
    DIST = 1
    COLLISION = 2
    SPEED = 3


PRINCIPLE_NAMES = tuple(p.name.lower() for p in Principle)


@dataclass(frozen=True)
class PrincipleWeights:
    """Default weights of the principle sum. Collision weighs 20: a collision costs -1 per step
    while progress earns ~v * dt (about 2.5 m per step in town), so with equal weights a plan that
    gains 10 m and then collides outranks a safe one. Measured with oracle selection on
    safety-critical scenes: with weight 1 the ltf-based oracle completed 0 of 4, with 20 it
    completed 3 of 4 (docs/method.md)."""

    route: float = 1.0
    dist: float = 1.0
    collision: float = 20.0
    speed: float = 1.0

    @staticmethod
    def default_tuple() -> tuple[float, float, float, float]:
        return tuple(float(x) for x in PrincipleWeights().as_array())

    def as_array(self) -> np.ndarray:
        return np.array([self.route, self.dist, self.collision, self.speed])


def principle_rewards(
    progress_before: np.ndarray,
    progress_after: np.ndarray,
    route_distance: np.ndarray,
    collided_or_off_road: np.ndarray,
    speed: np.ndarray,
    v_max: float,
) -> np.ndarray:
    """(B, 4): r_route = d_t - d_{t-1}; r_dist = -|p - p_route|; r_collision = -1 on
    collision or leaving the drivable area; r_speed = -(v - v_max) when v > v_max."""
    out = np.empty((len(speed), len(Principle)))
    out[:, Principle.ROUTE] = progress_after - progress_before
    out[:, Principle.DIST] = -route_distance
    out[:, Principle.COLLISION] = -collided_or_off_road.astype(float)
    out[:, Principle.SPEED] = -np.maximum(speed - v_max, 0.0)
    return out


def discounted_returns(rewards: np.ndarray, gamma: float, horizon: int) -> np.ndarray:
    """T-step discounted sums along axis 0: (T_total, ..., 4) -> same shape, truncated at the end."""
    out = np.zeros_like(rewards, dtype=float)
    for k in range(horizon):  # loop over the short horizon, vectorized over time and batch
        shifted = np.zeros_like(out)
        shifted[: len(rewards) - k] = rewards[k:]
        out += gamma**k * shifted
    return out
