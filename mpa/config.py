"""Frozen configuration of the vehicle, tracker and simulator (DESIGN.md contracts)."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from mpa.errors import InputError


def _check_positive(obj: object, names: tuple[str, ...]) -> None:
    for name in names:
        value = getattr(obj, name)
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise InputError(f"{type(obj).__name__}.{name} must be a positive finite number, got {value!r}")


@dataclass(frozen=True)
class VehicleParams:
    """HUGSIM's ego vehicle: kinematic bicycle with front/rear axle distances."""

    lf: float = 1.35
    lr: float = 1.35
    width: float = 1.6
    length: float = 3.0
    height: float = 1.5
    max_accel: float = 2.0  # [m/s^2], HUGSIM kinematic config
    min_accel: float = -2.0
    max_steer_rate: float = math.radians(15.0)  # [rad/s]
    max_steer: float = math.pi / 3.0  # [rad], same limit as the tracker

    def __post_init__(self) -> None:
        _check_positive(self, ("lf", "lr", "width", "length", "height", "max_accel", "max_steer_rate", "max_steer"))
        if self.min_accel >= 0:
            raise InputError(f"VehicleParams.min_accel must be negative, got {self.min_accel}")
        if self.max_steer >= math.pi / 2:
            raise InputError("VehicleParams.max_steer must be below pi/2 (tan singularity)")

    @property
    def wheelbase(self) -> float:
        return self.lf + self.lr


@dataclass(frozen=True)
class TrackerParams:
    """nuPlan / HUGSIM iLQR tracker parameters, with a fixed iteration count.

    HUGSIM stops after 100 iterations, 1e-6 input change or 50 ms of wall clock; the last
    makes results depend on machine speed, so we run `iterations` at most and freeze each
    plan once its input change falls below `convergence_threshold`.
    """

    discretization_time: float = 0.5
    state_cost: tuple[float, float, float, float, float] = (1.0, 1.0, 10.0, 0.0, 0.0)
    input_cost: tuple[float, float] = (1.0, 10.0)
    state_trust_region: tuple[float, float, float, float, float] = (1.0, 1.0, 1.0, 1.0, 1.0)
    input_trust_region: tuple[float, float] = (1.0, 1.0)
    iterations: int = 10
    convergence_threshold: float = 1e-6
    max_acceleration: float = 3.0
    max_steering_angle: float = math.pi / 3.0
    max_steering_angle_rate: float = 0.4
    min_velocity_linearization: float = 0.01
    wheelbase: float = 2.7
    # warm start (nuPlan ILQRWarmStartParameters as configured in HUGSIM)
    k_velocity_error_feedback: float = 0.5
    k_steering_angle_error_feedback: float = 0.05
    lookahead_distance_lateral_error: float = 15.0
    k_lateral_error: float = 0.1
    jerk_penalty_warm_start_fit: float = 1e-4
    curvature_rate_penalty_warm_start_fit: float = 1e-2

    def __post_init__(self) -> None:
        _check_positive(
            self,
            tuple(
                f.name
                for f in fields(self)
                if f.name not in ("state_cost", "input_cost", "state_trust_region", "input_trust_region", "iterations")
            ),
        )
        if not isinstance(self.iterations, int) or self.iterations < 1:
            raise InputError(f"TrackerParams.iterations must be an integer >= 1, got {self.iterations!r}")
        if len(self.state_cost) != 5 or any(c < 0 for c in self.state_cost):
            raise InputError("TrackerParams.state_cost must be 5 non-negative numbers")
        if len(self.input_cost) != 2 or any(c <= 0 for c in self.input_cost):
            raise InputError("TrackerParams.input_cost must be 2 positive numbers")
        if len(self.state_trust_region) != 5 or any(c <= 0 for c in self.state_trust_region):
            raise InputError("TrackerParams.state_trust_region must be 5 positive numbers")
        if len(self.input_trust_region) != 2 or any(c <= 0 for c in self.input_trust_region):
            raise InputError("TrackerParams.input_trust_region must be 2 positive numbers")
        if self.max_steering_angle >= math.pi / 2:
            raise InputError("TrackerParams.max_steering_angle must be below pi/2")


@dataclass(frozen=True)
class SimConfig:
    """Closed-loop simulation settings (HUGSIM timing and termination)."""

    dt: float = 0.25
    max_steps: int = 200
    plan_horizon: int = 6
    plan_dt: float = 0.5
    off_route_distance: float = 10.0
    background_collision_points: int = 100  # HUGSIM: > 100 static points inside the ego box
    speed_limit: float = 15.0  # [m/s] v_max of the speed principle when a scene sets none
    traffic_jitter: float = 0.1  # relative jitter of IDM desired speed / headway drawn from the seed
    vehicle: VehicleParams = VehicleParams()
    tracker: TrackerParams = TrackerParams()

    def __post_init__(self) -> None:
        _check_positive(self, ("dt", "plan_dt", "off_route_distance", "speed_limit"))
        if not isinstance(self.max_steps, int) or self.max_steps < 1:
            raise InputError(f"SimConfig.max_steps must be an integer >= 1, got {self.max_steps!r}")
        if self.plan_horizon < 2:
            raise InputError("SimConfig.plan_horizon must be >= 2")
        if not (0.0 <= self.traffic_jitter < 1.0):
            raise InputError("SimConfig.traffic_jitter must lie in [0, 1)")
