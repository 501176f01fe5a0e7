"""MPA's four principle rewards (appendix): route progress, distance to route, collision /
off-road, over-speed. Each is a separate column; weights are configuration."""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from mpa.errors import InputError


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


def check_weights(weights, what: str = "principle weights") -> tuple[float, float, float, float]:
    """4 finite non-negative numbers (route, dist, collision, speed), not all zero, as a tuple;
    anything else is an InputError naming ``what``."""
    try:
        w = tuple(float(x) for x in weights)
    except (TypeError, ValueError):
        raise InputError(f"{what} must be 4 numbers (route, dist, collision, speed), got {weights!r}") from None
    if len(w) != 4 or not all(np.isfinite(w)) or min(w) < 0 or max(w) == 0:
        raise InputError(
            f"{what} must be 4 finite non-negative numbers, not all 0 (route, dist, collision, speed), got {weights!r}"
        )
    return w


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


def progress_bound(horizon: int, gamma: float, v_max: float, dt: float, route_weight: float) -> float:
    """The most weighted progress a candidate can gain over another in a ``horizon``-step
    discounted return: every step at most ``v_max * dt`` metres (faster is not more progress
    net of the speed principle as long as its weight is at least ``route_weight * dt``)."""
    return route_weight * v_max * dt * sum(gamma**k for k in range(horizon))


def collision_margin(weights, horizon: int, gamma: float, v_max: float, dt: float) -> float:
    """The weighted cost of one colliding step at the end of the look-ahead (the cheapest
    collision a return can hold) minus the progress bound. Positive: no gain in progress can
    outbid a collision within the horizon; negative: a plan that gains enough progress and then
    collides at the last step can outrank a safe one."""
    w = np.asarray(weights, float)
    cheapest = w[Principle.COLLISION] * gamma ** (horizon - 1)
    return float(cheapest - progress_bound(horizon, gamma, v_max, dt, w[Principle.ROUTE]))


def min_collision_weight(route_weight: float, horizon: int, gamma: float, v_max: float, dt: float) -> float:
    """The collision weight at which ``collision_margin`` is zero."""
    return progress_bound(horizon, gamma, v_max, dt, route_weight) / gamma ** (horizon - 1)
