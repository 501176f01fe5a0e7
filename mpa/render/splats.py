"""Gaussian splats: arrays, semantics and the standard 3DGS PLY layout.

PLY vertex properties: x y z, nx ny nz, f_dc_0..2 (SH degree-0 colour), [f_rest_*],
opacity (logit), scale_0..2 (log), rot_0..3 (quaternion w x y z), plus our ``semantic``
(uint8). Any 3DGS tool reads the file (it ignores the extra property); a third-party file
without ``semantic`` loads with every splat labelled UNKNOWN (rendering and viewing work, it
just gives the simulator no ground or obstacle points).
"""

from __future__ import annotations

import enum
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from plyfile import PlyData, PlyElement

from mpa.errors import FormatError
from mpa.storage.atomic import atomic_path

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


MAX_PLY_VERTICES = 50_000_000  # a large city-block 3DGS scene holds ~10 M
MAX_MEAN = 1e7  # metres: positions beyond this are a broken file, not a scene
MAX_SCALE = 1e3  # metres: a gaussian's standard deviation along one axis
MIN_LOG_SCALE, MAX_LOG_SCALE = -30.0, float(np.log(MAX_SCALE))
_HEADER_BYTES = 1 << 16


def _check_header(path: Path) -> None:
    """Bound the element counts a header claims before plyfile allocates for them: each
    count must be at most ``MAX_PLY_VERTICES`` and fit the bytes that follow the header."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(_HEADER_BYTES)
            size = os.fstat(fh.fileno()).st_size
    except OSError as exc:
        raise FormatError(path, None, f"cannot read ({exc.strerror})") from None
    if not head.startswith(b"ply"):
        raise FormatError(path, None, "not a PLY file (no 'ply' magic line)")
    end = head.find(b"end_header")
    if end < 0:
        raise FormatError(path, None, f"malformed PLY (no end_header in the first {_HEADER_BYTES} bytes)")
    newline = head.find(b"\n", end)
    body = size - (newline + 1 if newline >= 0 else len(head))
    ascii_body = b"format ascii" in head[:end]
    elements: list[list] = []  # [name, count, min bytes per row]
    for line in head[:end].decode("ascii", errors="replace").splitlines():
        words = line.split()
        if len(words) == 3 and words[0] == "element":
            try:
                count = int(words[2])
            except ValueError:
                raise FormatError(path, words[1], f"malformed element count {words[2]!r}") from None
            if count < 0 or count > MAX_PLY_VERTICES:
                raise FormatError(path, words[1], f"count {count} is outside [0, {MAX_PLY_VERTICES}]")
            elements.append([words[1], count, 0])
        elif len(words) >= 3 and words[0] == "property" and elements:
            # the smallest a row can be: ascii "v " per value, binary the scalar (or list length) bytes
            elements[-1][2] += 2 if ascii_body else _PLY_TYPE_BYTES.get(words[2 if words[1] == "list" else 1], 1)
    need = sum(count * row for _, count, row in elements)
    if need > body:
        name, count, _ = next(e for e in elements if e[1] * e[2])
        raise FormatError(
            path, name, f"truncated: the header claims {count} rows (at least {need} bytes), {body} bytes follow"
        )


_PLY_TYPE_BYTES = {
    **dict.fromkeys(("char", "uchar", "int8", "uint8"), 1),
    **dict.fromkeys(("short", "ushort", "int16", "uint16"), 2),
    **dict.fromkeys(("int", "uint", "float", "int32", "uint32", "float32"), 4),
    **dict.fromkeys(("double", "float64"), 8),
}


def open_ply(path: str | Path) -> PlyData:
    """Read a PLY with a ``vertex`` element, every failure a FormatError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, None, "file not found")
    _check_header(path)
    try:
        ply = PlyData.read(str(path))
    except Exception as exc:  # plyfile raises several error types on malformed headers / bodies
        raise FormatError(path, None, f"malformed PLY ({type(exc).__name__}: {exc})") from exc
    if "vertex" not in [e.name for e in ply.elements]:
        raise FormatError(path, "vertex", "no vertex element")
    return ply


def ply_scalar(path: Path, ply: PlyData, name: str) -> np.ndarray:
    """(N,) float64 of one scalar numeric vertex property (a list property is refused)."""
    from plyfile import PlyListProperty

    v = ply["vertex"]
    try:
        prop = v.ply_property(name)
    except KeyError:
        raise FormatError(path, f"vertex.{name}", "missing property") from None
    if isinstance(prop, PlyListProperty):
        raise FormatError(path, f"vertex.{name}", "is a list property, expected one number per vertex")
    try:
        arr = np.asarray(v[name])
        if arr.dtype.kind not in "iuf":
            raise TypeError(f"dtype {arr.dtype}")
        return arr.astype(np.float64)
    except (TypeError, ValueError) as exc:
        raise FormatError(path, f"vertex.{name}", f"not numeric ({exc})") from exc


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))  # no overflow for any finite logit


def read_ply(path: str | Path) -> GaussianCloud:
    """Read a 3DGS PLY, validating every field: finite values, |means| <= 1e7 m, log-scales in
    [-30, ln 1e3] (a standard deviation of at most 1 km), non-zero quaternions, known labels."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, None, "splat file not found")
    ply = open_ply(path)
    have = {p.name for p in ply["vertex"].properties}
    for name in REQUIRED:
        if name not in have:
            raise FormatError(path, f"vertex.{name}", "missing 3DGS property")
    data = {k: ply_scalar(path, ply, k) for k in REQUIRED}
    for k, arr in data.items():
        if not np.all(np.isfinite(arr)):
            raise FormatError(path, f"vertex.{k}", f"holds NaN or inf (vertex {int(np.argmax(~np.isfinite(arr)))})")
    means = np.stack([data["x"], data["y"], data["z"]], -1)
    if len(means) and np.abs(means).max() > MAX_MEAN:
        k = "xyz"[int(np.abs(means).max(0).argmax())]
        raise FormatError(path, f"vertex.{k}", f"position beyond {MAX_MEAN:g} m ({np.abs(means).max():.3g})")
    log_scales = np.stack([data[f"scale_{i}"] for i in range(3)], -1)
    for i in range(3):
        col = log_scales[:, i]
        if len(col) and (col.max() > MAX_LOG_SCALE or col.min() < MIN_LOG_SCALE):
            bad = col.max() if col.max() > MAX_LOG_SCALE else col.min()
            raise FormatError(
                path,
                f"vertex.scale_{i}",
                f"log-scale {bad:.4g} is outside [{MIN_LOG_SCALE:g}, {MAX_LOG_SCALE:.4g}] "
                f"(a standard deviation of exp({bad:.4g}) m; at most {MAX_SCALE:g} m is physical)",
            )
    colors = np.clip(0.5 + SH_C0 * np.stack([data[f"f_dc_{i}"] for i in range(3)], -1), 0.0, 1.0)
    opacity = _sigmoid(data["opacity"])
    scales = np.exp(log_scales)
    quats = np.stack([data[f"rot_{i}"] for i in range(4)], -1)
    peak = np.abs(quats).max(1, keepdims=True) if len(quats) else np.ones((0, 1))
    if np.any(peak == 0):
        raise FormatError(path, "vertex.rot_0..3", f"zero quaternion (vertex {int(np.argmax(peak[:, 0] == 0))})")
    quats = quats / peak  # rescale first: the norm of huge components cannot overflow
    quats = quats / np.linalg.norm(quats, axis=1, keepdims=True)
    if "semantic" in have:
        label = ply_scalar(path, ply, "semantic")
        known = np.isin(label, [*range(NUM_CLASSES), int(Semantic.UNKNOWN)])
        if not np.all(known):
            bad = label[~known][0]
            raise FormatError(path, "vertex.semantic", f"unknown label {bad:g} (known: 0..{NUM_CLASSES - 1}, 255)")
        semantic = label.astype(np.uint8)
    else:
        semantic = np.full(len(means), Semantic.UNKNOWN, np.uint8)
    return GaussianCloud(means, scales, quats, opacity, colors, semantic)
