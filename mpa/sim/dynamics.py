"""HUGSIM's kinematic bicycle, integrated at the simulation step.

State (..., 5) = (x, y, yaw, v, steer); control (..., 2) = (acceleration, steering rate).
HUGSIM updates speed and steering first and moves with the *new* speed and steering:
    v += a dt; d += dd dt; x += v cos(yaw) dt; y += v sin(yaw) dt; yaw += v tan(d) / L dt
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpa.config import VehicleParams
from mpa.errors import InputError
from mpa.geometry import wrap_angle

X, Y, YAW, V, STEER = range(5)


@dataclass(frozen=True)
class KinematicBicycle:
    """Batched forward model and its exact inverse (Waymax-style ``forward`` / ``inverse``)."""

    vehicle: VehicleParams = VehicleParams()
    dt: float = 0.25

    def clip_control(self, control: np.ndarray) -> np.ndarray:
        control = np.asarray(control, dtype=float)
        if control.shape[-1] != 2:
            raise InputError(f"control must have a trailing dimension of 2, got shape {control.shape}")
        if not np.all(np.isfinite(control)):
            raise InputError("control holds NaN or inf")
        vp = self.vehicle
        return np.stack(
            [
                np.clip(control[..., 0], vp.min_accel, vp.max_accel),
                np.clip(control[..., 1], -vp.max_steer_rate, vp.max_steer_rate),
            ],
            -1,
        )

    def forward(self, state: np.ndarray, control: np.ndarray, clip: bool = True) -> np.ndarray:
        """Next state (..., 5) from state (..., 5) and control (..., 2)."""
        state = np.asarray(state, dtype=float)
        control = self.clip_control(control) if clip else np.asarray(control, dtype=float)
        dt, wheelbase = self.dt, self.vehicle.wheelbase
        v = state[..., V] + control[..., 0] * dt
        steer = np.clip(state[..., STEER] + control[..., 1] * dt, -self.vehicle.max_steer, self.vehicle.max_steer)
        yaw = state[..., YAW]
        x = state[..., X] + v * np.cos(yaw) * dt
        y = state[..., Y] + v * np.sin(yaw) * dt
        yaw_next = wrap_angle(yaw + v * np.tan(steer) / wheelbase * dt)
        return np.stack([x, y, yaw_next, v, steer], -1)

    def inverse(self, state: np.ndarray, next_state: np.ndarray) -> np.ndarray:
        """Control (..., 2) that takes ``state`` to ``next_state`` (exact for unclipped steps)."""
        state, next_state = np.asarray(state, float), np.asarray(next_state, float)
        accel = (next_state[..., V] - state[..., V]) / self.dt
        steer_rate = (next_state[..., STEER] - state[..., STEER]) / self.dt
        return np.stack([accel, steer_rate], -1)

    def is_consistent(self, state: np.ndarray, next_state: np.ndarray, atol: float = 1e-6) -> np.ndarray:
        """Whether ``next_state`` is reachable from ``state`` under the model (pose agrees)."""
        pred = self.forward(state, self.inverse(state, next_state), clip=False)
        err = np.abs(pred[..., :2] - next_state[..., :2]).max(-1)
        return (err < atol) & (np.abs(wrap_angle(pred[..., YAW] - next_state[..., YAW])) < atol)
