"""Gaussian splats: arrays, semantics and the standard 3DGS PLY layout.

PLY vertex properties: x y z, nx ny nz, f_dc_0..2 (SH degree-0 colour), [f_rest_*],
opacity (logit), scale_0..2 (log), rot_0..3 (quaternion w x y z), plus our ``semantic``
(uint8). Any 3DGS tool reads the file (it ignores the extra property); a third-party file
without ``semantic`` loads with every splat labelled UNKNOWN (rendering and viewing work, it
just gives the simulator no ground or obstacle points).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from plyfile import PlyData, PlyElement

from mpa.errors import FormatError
from mpa.records.atomic import atomic_path

SH_C0 = 0.28209479177387814  # degree-0 spherical harmonic constant


class Semantic(enum.IntEnum):
    ROAD = 0
    LANE_MARKING = 1
    SIDEWALK = 2
    KERB = 3
    BUILDING = 4
    VEGETATION = 5
    POLE = 6
    PARKED_CAR = 7
    VEHICLE = 8
    PEDESTRIAN = 9
    SKY = 10
    UNKNOWN = 255


GROUND_CLASSES = (Semantic.ROAD, Semantic.LANE_MARKING)  # DAC ground points (HUGSIM: label 0)
OBSTACLE_CLASSES = (Semantic.KERB, Semantic.BUILDING, Semantic.VEGETATION, Semantic.POLE, Semantic.PARKED_CAR)
NUM_CLASSES = 11

# display colours of the semantic classes (RGB)
SEMANTIC_COLORS = np.array(
    [
        [90, 90, 95],
        [240, 240, 240],
        [170, 160, 150],
        [200, 200, 190],
        [180, 120, 90],
        [60, 140, 60],
        [120, 120, 130],
        [60, 90, 200],
        [30, 60, 220],
        [220, 40, 160],
        [150, 190, 235],
    ],
    dtype=np.uint8,
)


@dataclass(frozen=True)
class GaussianCloud:
    """N gaussians. means (N, 3) world; scales (N, 3) std-devs in metres; quats (N, 4) unit
    w x y z; opacity (N,) in (0, 1); colors (N, 3) RGB in [0, 1]; semantic (N,) uint8."""

    means: np.ndarray
    scales: np.ndarray
    quats: np.ndarray
    opacity: np.ndarray
    colors: np.ndarray
    semantic: np.ndarray

    def __len__(self) -> int:
        return len(self.means)

    def select(self, mask: np.ndarray) -> GaussianCloud:
        return GaussianCloud(
            *(getattr(self, f)[mask] for f in ("means", "scales", "quats", "opacity", "colors", "semantic"))
        )

    @staticmethod
    def concat(clouds: list[GaussianCloud]) -> GaussianCloud:
        clouds = [c for c in clouds if len(c)]
        if not clouds:
            return empty_cloud()
        return GaussianCloud(
            *(
                np.concatenate([getattr(c, f) for c in clouds])
                for f in ("means", "scales", "quats", "opacity", "colors", "semantic")
            )
        )

    def points_of(self, classes) -> np.ndarray:
        return self.means[np.isin(self.semantic, np.asarray(classes, dtype=np.uint8))]

    def transformed(self, pose: np.ndarray) -> GaussianCloud:
        """Rigid transform by a planar pose (x, y, yaw): rotates means and orientations."""
        x, y, yaw = pose
        c, s = np.cos(yaw), np.sin(yaw)
        means = self.means @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1.0]]) + [x, y, 0.0]
        qz = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
        return GaussianCloud(
            means, self.scales, quat_multiply(qz, self.quats), self.opacity, self.colors, self.semantic
        )


def empty_cloud() -> GaussianCloud:
    return GaussianCloud(
        np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 4)), np.zeros(0), np.zeros((0, 3)), np.zeros(0, np.uint8)
    )


def quat_multiply(q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Hamilton product q * r, broadcasting (..., 4) w x y z."""
    w1, x1, y1, z1 = np.moveaxis(np.asarray(q, float), -1, 0)
    w2, x2, y2, z2 = np.moveaxis(np.asarray(r, float), -1, 0)
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        -1,
    )


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def covariances(cloud: GaussianCloud) -> np.ndarray:
    """(N, 3, 3) world covariances R S S^T R^T."""
    R = quat_to_rotmat(cloud.quats)
    M = R * cloud.scales[:, None, :]
    return M @ np.swapaxes(M, 1, 2)


def _logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(p, 1e-6, 1 - 1e-6)
    return np.log(p / (1 - p))


REQUIRED = (
    "x",
    "y",
    "z",
    "f_dc_0",
    "f_dc_1",
    "f_dc_2",
    "opacity",
    "scale_0",
    "scale_1",
    "scale_2",
    "rot_0",
    "rot_1",
    "rot_2",
    "rot_3",
)


def write_ply(path: str | Path, cloud: GaussianCloud) -> Path:
    n = len(cloud)
    names = [*REQUIRED[:3], "nx", "ny", "nz", *REQUIRED[3:]]
    vertex = np.empty(n, dtype=[(k, "f4") for k in names] + [("semantic", "u1")])
    vertex["x"], vertex["y"], vertex["z"] = cloud.means.T
    for k in ("nx", "ny", "nz"):
        vertex[k] = 0.0
    dc = (cloud.colors - 0.5) / SH_C0
    vertex["f_dc_0"], vertex["f_dc_1"], vertex["f_dc_2"] = dc.T
    vertex["opacity"] = _logit(cloud.opacity)
    ls = np.log(np.maximum(cloud.scales, 1e-8))
    vertex["scale_0"], vertex["scale_1"], vertex["scale_2"] = ls.T
    q = cloud.quats / np.linalg.norm(cloud.quats, axis=1, keepdims=True)
    for i in range(4):
        vertex[f"rot_{i}"] = q[:, i]
    vertex["semantic"] = cloud.semantic
    path = Path(path)
    with atomic_path(path) as tmp:
        PlyData([PlyElement.describe(vertex, "vertex")], byte_order="<").write(str(tmp))
    return path


def read_ply(path: str | Path) -> GaussianCloud:
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, None, "splat file not found")
    try:
        ply = PlyData.read(str(path))
    except Exception as exc:  # plyfile raises several error types on malformed headers / bodies
        raise FormatError(path, None, f"malformed PLY ({exc})") from exc
    if "vertex" not in [e.name for e in ply.elements]:
        raise FormatError(path, "vertex", "no vertex element")
    v = ply["vertex"]
    have = {p.name for p in v.properties}
    for name in REQUIRED:
        if name not in have:
            raise FormatError(path, f"vertex.{name}", "missing 3DGS property")
    data = {k: np.asarray(v[k], dtype=np.float64) for k in REQUIRED}
    for k, arr in data.items():
        if not np.all(np.isfinite(arr)):
            raise FormatError(path, f"vertex.{k}", "holds NaN or inf")
    means = np.stack([data["x"], data["y"], data["z"]], -1)
    colors = np.clip(0.5 + SH_C0 * np.stack([data[f"f_dc_{i}"] for i in range(3)], -1), 0.0, 1.0)
    opacity = 1.0 / (1.0 + np.exp(-data["opacity"]))
    scales = np.exp(np.stack([data[f"scale_{i}"] for i in range(3)], -1))
    quats = np.stack([data[f"rot_{i}"] for i in range(4)], -1)
    norm = np.linalg.norm(quats, axis=1, keepdims=True)
    if np.any(norm < 1e-12):
        raise FormatError(path, "vertex.rot_0..3", "zero quaternion")
    semantic = (
        np.asarray(v["semantic"], dtype=np.uint8)
        if "semantic" in have
        else np.full(len(means), Semantic.UNKNOWN, np.uint8)
    )
    return GaussianCloud(means, scales, quats / norm, opacity, colors, semantic)
