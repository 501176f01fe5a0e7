"""Pinhole cameras and the six-camera nuScenes rig as configured in HUGSIM.

Camera frame: OpenCV (x right, y down, z forward). Cameras are mounted in the ego frame
(x forward, y left, z up) at a yaw offset; world poses come from the ego pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mpa.errors import InputError


@dataclass(frozen=True)
class CameraSpec:
    name: str
    yaw_deg: float
    hfov_deg: float
    x: float = 0.0  # mount position in the ego frame [m]
    y: float = 0.0
    z: float = 1.5


NUSCENES_RIG = (
    CameraSpec("CAM_FRONT", 0.0, 65.0, 1.7, 0.0),
    CameraSpec("CAM_FRONT_LEFT", 55.0, 65.0, 1.5, 0.5),
    CameraSpec("CAM_FRONT_RIGHT", -55.0, 65.0, 1.5, -0.5),
    CameraSpec("CAM_BACK_LEFT", 110.0, 65.0, 1.0, 0.5),
    CameraSpec("CAM_BACK_RIGHT", -110.0, 65.0, 1.0, -0.5),
    CameraSpec("CAM_BACK", 180.0, 90.0, -0.2, 0.0),
)
NATIVE_HW = (450, 800)


@dataclass(frozen=True)
class Camera:
    """World-to-camera rotation R (3, 3) and translation t (3,), intrinsics, image size."""

    name: str
    R: np.ndarray
    t: np.ndarray
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> pixel coordinates (N, 2) and depth (N,)."""
        pc = points @ self.R.T + self.t
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([self.fx * pc[:, 0] / z + self.cx, self.fy * pc[:, 1] / z + self.cy], -1)
        return uv, z


def camera_from_spec(spec: CameraSpec, ego_pose: np.ndarray, height: int, width: int, ego_z: float = 0.0) -> Camera:
    if height < 8 or width < 8:
        raise InputError(f"camera resolution must be at least 8x8, got {height}x{width}")
    x, y, yaw = (float(v) for v in ego_pose[:3])
    c, s = math.cos(yaw), math.sin(yaw)
    pos = np.array([x + c * spec.x - s * spec.y, y + s * spec.x + c * spec.y, ego_z + spec.z])
    heading = yaw + math.radians(spec.yaw_deg)
    forward = np.array([math.cos(heading), math.sin(heading), 0.0])
    right = np.array([math.sin(heading), -math.cos(heading), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    R = np.stack([right, down, forward])
    fx = (width / 2.0) / math.tan(math.radians(spec.hfov_deg) / 2.0)
    return Camera(spec.name, R, -R @ pos, fx, fx, width / 2.0, height / 2.0, width, height)


def rig_cameras(ego_pose: np.ndarray, height: int = 112, width: int = 200, rig=NUSCENES_RIG) -> list[Camera]:
    return [camera_from_spec(spec, ego_pose, height, width) for spec in rig]
