"""Vectorized planar geometry: frames, oriented boxes, overlap tests.

Two box layouts, each named once here (index the columns by name, never by number):

- :class:`PlanarBox` (..., 5) = (x, y, yaw, length, width): the collision test's oriented
  rectangle; boxes are in this layout unless stated otherwise;
- :class:`Box` (..., 7) = (x, y, z, width, length, height, yaw): HUGSIM's 3D box (z: the bottom
  face), the layout of records, metrics and the HUGSIM format.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np
from scipy.spatial import cKDTree


class PlanarBox(IntEnum):
    """Columns of a planar oriented box (..., 5)."""

    X = 0
    Y = 1
    YAW = 2
    L = 3
    W = 4


class Box(IntEnum):
    """Columns of HUGSIM's 3D box (..., 7): centre x, y; bottom z; width, length, height; yaw."""

    X = 0
    Y = 1
    Z = 2
    W = 3
    L = 4
    H = 5
    YAW = 6


def planar_boxes(x, y, yaw, length, width) -> np.ndarray:
    """(..., 5) PlanarBox rows from broadcastable columns."""
    cols = np.broadcast_arrays(*(np.asarray(v, float) for v in (x, y, yaw, length, width)))
    return np.stack(cols, -1)


def hugsim_boxes(x, y, z, width, length, height, yaw) -> np.ndarray:
    """(..., 7) Box rows from broadcastable columns."""
    cols = np.broadcast_arrays(*(np.asarray(v, float) for v in (x, y, z, width, length, height, yaw)))
    return np.stack(cols, -1)


def planar_of(boxes: np.ndarray) -> np.ndarray:
    """HUGSIM boxes (..., 7) -> their planar rectangles (..., 5)."""
    b = np.asarray(boxes, float)
    return planar_boxes(b[..., Box.X], b[..., Box.Y], b[..., Box.YAW], b[..., Box.L], b[..., Box.W])


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap to [-pi, pi) (nuPlan's principal_value)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def rotation(yaw: np.ndarray) -> np.ndarray:
    """(...,) yaw -> (..., 2, 2) rotation matrices."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def ego_to_world(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Ego-frame points (..., N, 2) to world with poses (..., 3) = (x, y, yaw)."""
    c, s = np.cos(pose[..., 2])[..., None], np.sin(pose[..., 2])[..., None]
    px, py = points[..., 0], points[..., 1]
    return np.stack([pose[..., 0:1] + c * px - s * py, pose[..., 1:2] + s * px + c * py], -1)


def world_to_ego(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """World points (..., N, 2) into the ego frames of poses (..., 3)."""
    c, s = np.cos(pose[..., 2])[..., None], np.sin(pose[..., 2])[..., None]
    dx, dy = points[..., 0] - pose[..., 0:1], points[..., 1] - pose[..., 1:2]
    return np.stack([c * dx + s * dy, -s * dx + c * dy], -1)


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """(..., 5) boxes -> (..., 4, 2) corners, counter-clockwise from front-left."""
    x, y, yaw, length, width = (boxes[..., i] for i in PlanarBox)
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = length / 2.0, width / 2.0
    sx = np.array([1.0, -1.0, -1.0, 1.0])
    sy = np.array([1.0, 1.0, -1.0, -1.0])
    ox = hl[..., None] * sx
    oy = hw[..., None] * sy
    cx = x[..., None] + ox * c[..., None] - oy * s[..., None]
    cy = y[..., None] + ox * s[..., None] + oy * c[..., None]
    return np.stack([cx, cy], -1)


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test of oriented rectangles, broadcasting (..., 5) against (..., 5).

    Touching counts as overlap, as shapely's ``intersects`` does (HUGSIM's collision test).
    A bounding-circle broad phase leaves the exact test to the few pairs that are close.
    """
    a, b = np.broadcast_arrays(np.asarray(a, float), np.asarray(b, float))
    shape = a.shape[:-1]
    a, b = a.reshape(-1, 5), b.reshape(-1, 5)
    ra = 0.5 * np.hypot(a[:, PlanarBox.L], a[:, PlanarBox.W])
    rb = 0.5 * np.hypot(b[:, PlanarBox.L], b[:, PlanarBox.W])
    d2 = (a[:, PlanarBox.X] - b[:, PlanarBox.X]) ** 2 + (a[:, PlanarBox.Y] - b[:, PlanarBox.Y]) ** 2
    out = np.zeros(len(a), dtype=bool)
    near = np.flatnonzero(d2 <= (ra + rb) ** 2 + 1e-9)
    if len(near):
        out[near] = sat_overlap(a[near], b[near])
    return out.reshape(shape)


def sat_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Exact separating-axis overlap of paired boxes a[i], b[i], both (n, 5); touching overlaps."""
    ca, cb = box_corners(a), box_corners(b)  # (n, 4, 2)
    eps = 1e-9  # tolerance for floating error on exactly touching edges
    separated = np.zeros(len(a), dtype=bool)
    for yaw in (a[:, PlanarBox.YAW], b[:, PlanarBox.YAW]):
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        for ax, ay in ((c, s), (-s, c)):
            pa = ca[..., 0] * ax + ca[..., 1] * ay
            pb = cb[..., 0] * ax + cb[..., 1] * ay
            amax = np.maximum(np.maximum(pa[:, 0], pa[:, 1]), np.maximum(pa[:, 2], pa[:, 3]))
            amin = np.minimum(np.minimum(pa[:, 0], pa[:, 1]), np.minimum(pa[:, 2], pa[:, 3]))
            bmax = np.maximum(np.maximum(pb[:, 0], pb[:, 1]), np.maximum(pb[:, 2], pb[:, 3]))
            bmin = np.minimum(np.minimum(pb[:, 0], pb[:, 1]), np.minimum(pb[:, 2], pb[:, 3]))
            separated |= (amax < bmin - eps) | (bmax < amin - eps)
    return ~separated


def neighbours_within(tree: cKDTree, centers: np.ndarray, radius: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All (query, point) pairs with the point within ``radius`` of the query centre.

    Returns flat arrays (owner, index). Uses fixed-width k-nearest queries (no per-query
    Python lists): first the largest neighbour count, then one vectorized query.
    """
    radius = np.broadcast_to(np.asarray(radius, float), (len(centers),))
    counts = tree.query_ball_point(centers, r=radius, return_length=True)
    kmax = int(counts.max()) if len(counts) else 0
    if kmax == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    dist, idx = tree.query(centers, k=kmax, distance_upper_bound=float(radius.max()))
    dist, idx = dist.reshape(len(centers), kmax), idx.reshape(len(centers), kmax)
    keep = dist <= radius[:, None]
    owner = np.broadcast_to(np.arange(len(centers))[:, None], idx.shape)
    return owner[keep], idx[keep]


def points_in_boxes_count(points: np.ndarray, boxes3d: np.ndarray, tree: cKDTree | None = None) -> np.ndarray:
    """Count points strictly inside 3D boxes resting at their z (HUGSIM's bg_collision_det).

    points: (N, 3). boxes3d: (M, 7) = (x, y, z, w, l, h, yaw) with z the bottom face.
    Returns (M,) int counts. Uses a KD-tree to visit only nearby points.
    """

    boxes3d = np.asarray(boxes3d, float).reshape(-1, 7)
    if len(points) == 0 or len(boxes3d) == 0:
        return np.zeros(len(boxes3d), dtype=np.int64)
    tree = cKDTree(points[:, :2]) if tree is None else tree
    radius = 0.5 * np.hypot(boxes3d[:, Box.W], boxes3d[:, Box.L]) + 1e-6
    owner, idx = neighbours_within(tree, boxes3d[:, [Box.X, Box.Y]], radius)
    if len(idx) == 0:
        return np.zeros(len(boxes3d), dtype=np.int64)
    p = points[idx]
    bx = boxes3d[owner]
    local = world_to_ego(p[:, None, :2], bx[:, [Box.X, Box.Y, Box.YAW]])[:, 0]
    dz = p[:, 2] - bx[:, Box.Z]
    inside = (
        (np.abs(local[:, 0]) < bx[:, Box.L] / 2)
        & (np.abs(local[:, 1]) < bx[:, Box.W] / 2)
        & (dz > 0)
        & (dz < bx[:, Box.H])
    )
    return np.bincount(owner[inside], minlength=len(boxes3d))


def polyline_project(points: np.ndarray, line: np.ndarray, cumlen: np.ndarray | None = None):
    """Project points (..., 2) onto a polyline (R, 2).

    Returns (arc length s (...,), signed lateral offset (...,), segment index (...,)).
    Lateral offset is positive to the left of the direction of travel.
    """
    seg = np.diff(line, axis=0)  # (R-1, 2)
    seglen2 = np.maximum((seg**2).sum(-1), 1e-12)
    if cumlen is None:
        cumlen = np.concatenate([[0.0], np.cumsum(np.sqrt(seglen2))])
    rel = points[..., None, :] - line[:-1]  # (..., R-1, 2)
    t = np.clip((rel * seg).sum(-1) / seglen2, 0.0, 1.0)
    proj = line[:-1] + t[..., None] * seg
    d2 = ((points[..., None, :] - proj) ** 2).sum(-1)
    k = d2.argmin(-1)
    tk = np.take_along_axis(t, k[..., None], -1)[..., 0]
    s = cumlen[k] + tk * np.sqrt(seglen2[k])
    relk = np.take_along_axis(rel, k[..., None, None].repeat(2, -1), -2)[..., 0, :]
    segk = seg[k]
    cross = segk[..., 0] * relk[..., 1] - segk[..., 1] * relk[..., 0]
    dist = np.sqrt(np.take_along_axis(d2, k[..., None], -1)[..., 0])
    return s, np.where(cross >= 0, dist, -dist), k


def polyline_interp(line: np.ndarray, cumlen: np.ndarray, s: np.ndarray):
    """Point (..., 2) and heading (...,) at arc lengths s along a polyline (clamped)."""
    s = np.clip(s, 0.0, cumlen[-1])
    k = np.clip(np.searchsorted(cumlen, s, side="right") - 1, 0, len(line) - 2)
    seg = line[k + 1] - line[k]
    seglen = np.maximum(cumlen[k + 1] - cumlen[k], 1e-12)
    t = ((s - cumlen[k]) / seglen)[..., None]
    return line[k] + t * seg, np.arctan2(seg[..., 1], seg[..., 0])


def cumulative_length(line: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=-1))])
