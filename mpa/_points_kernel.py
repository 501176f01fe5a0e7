"""Compiled point-in-oriented-box queries over a uniform grid index (numba).

Static obstacle counts (collision), ground-cell occupancy (DAC) and the engine's per-step
background check all ask "which of these points lie strictly inside this oriented box?"
for thousands of boxes; a bucket grid plus a compiled loop answers that without building
per-box Python lists. ``tests/test_geometry.py`` checks it against brute force.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, prange


@dataclass(frozen=True)
class PointGrid:
    """Points (N, 3) bucketed into square cells of ``cell`` metres (sorted by cell)."""

    points: np.ndarray  # (N, 3) sorted by cell
    start: np.ndarray  # (nx * ny + 1,) offsets of each cell's points
    origin: np.ndarray  # (2,)
    cell: float
    nx: int
    ny: int

    @staticmethod
    def build(points: np.ndarray, cell: float = 2.0) -> PointGrid:
        points = np.asarray(points, np.float64).reshape(-1, 3)
        if len(points) == 0:
            return PointGrid(np.zeros((0, 3)), np.zeros(2, np.int64), np.zeros(2), cell, 1, 1)
        origin = points[:, :2].min(0) - 1e-6
        ij = np.floor((points[:, :2] - origin) / cell).astype(np.int64)
        nx, ny = int(ij[:, 0].max()) + 1, int(ij[:, 1].max()) + 1
        lin = ij[:, 0] * ny + ij[:, 1]
        order = np.argsort(lin, kind="stable")
        start = np.searchsorted(lin[order], np.arange(nx * ny + 1))
        return PointGrid(np.ascontiguousarray(points[order]), start.astype(np.int64), origin, float(cell), nx, ny)


@njit(cache=True, parallel=True)
def _count_in_boxes(pts, start, ox, oy, cell, nx, ny, boxes):
    """boxes (M, 7) = (x, y, z, w, l, h, yaw), z the bottom face; strict inequalities."""
    m = boxes.shape[0]
    out = np.zeros(m, np.int64)
    for b in prange(m):
        x, y, z, w, l, h, yaw = (
            boxes[b, 0],
            boxes[b, 1],
            boxes[b, 2],
            boxes[b, 3],
            boxes[b, 4],
            boxes[b, 5],
            boxes[b, 6],
        )
        c, s = math.cos(yaw), math.sin(yaw)
        r = 0.5 * math.sqrt(w * w + l * l)
        i0 = max(int(math.floor((x - r - ox) / cell)), 0)
        i1 = min(int(math.floor((x + r - ox) / cell)), nx - 1)
        j0 = max(int(math.floor((y - r - oy) / cell)), 0)
        j1 = min(int(math.floor((y + r - oy) / cell)), ny - 1)
        cnt = 0
        for i in range(i0, i1 + 1):
            for j in range(j0, j1 + 1):
                k = i * ny + j
                for q in range(start[k], start[k + 1]):
                    dx, dy = pts[q, 0] - x, pts[q, 1] - y
                    lx, ly = c * dx + s * dy, -s * dx + c * dy
                    dz = pts[q, 2] - z
                    if abs(lx) < l / 2 and abs(ly) < w / 2 and dz > 0 and dz < h:
                        cnt += 1
        out[b] = cnt
    return out


@njit(cache=True, parallel=True)
def _cell_occupancy(pts, start, ox, oy, cell, nx, ny, poses, lengths, widths, mcells, ncells):
    """(P, m*n) whether each m x n cell of each footprint holds a point (HUGSIM DAC bins)."""
    p = poses.shape[0]
    out = np.zeros((p, mcells * ncells), np.bool_)
    for b in prange(p):
        x, y, yaw, l, w = poses[b, 0], poses[b, 1], poses[b, 2], lengths[b], widths[b]
        c, s = math.cos(yaw), math.sin(yaw)
        r = 0.5 * math.sqrt(w * w + l * l)
        i0 = max(int(math.floor((x - r - ox) / cell)), 0)
        i1 = min(int(math.floor((x + r - ox) / cell)), nx - 1)
        j0 = max(int(math.floor((y - r - oy) / cell)), 0)
        j1 = min(int(math.floor((y + r - oy) / cell)), ny - 1)
        for i in range(i0, i1 + 1):
            for j in range(j0, j1 + 1):
                k = i * ny + j
                for q in range(start[k], start[k + 1]):
                    dx, dy = pts[q, 0] - x, pts[q, 1] - y
                    lx, ly = c * dx + s * dy, -s * dx + c * dy
                    fx = (lx + l / 2) / (l / mcells)
                    fy = (ly + w / 2) / (w / ncells)
                    cx, cy = int(math.floor(fx)), int(math.floor(fy))
                    if 0 <= cx < mcells and 0 <= cy < ncells and fx > cx and fy > cy:
                        out[b, cx * ncells + cy] = True
    return out


def count_in_boxes(grid: PointGrid, boxes3d: np.ndarray) -> np.ndarray:
    boxes3d = np.ascontiguousarray(np.asarray(boxes3d, np.float64).reshape(-1, 7))
    if len(grid.points) == 0 or len(boxes3d) == 0:
        return np.zeros(len(boxes3d), np.int64)
    return _count_in_boxes(
        grid.points, grid.start, grid.origin[0], grid.origin[1], grid.cell, grid.nx, grid.ny, boxes3d
    )


def cell_occupancy(
    grid: PointGrid, poses: np.ndarray, lengths: np.ndarray, widths: np.ndarray, m: int, n: int
) -> np.ndarray:
    poses = np.ascontiguousarray(np.asarray(poses, np.float64).reshape(-1, 3))
    if len(grid.points) == 0 or len(poses) == 0:
        return np.zeros((len(poses), m * n), bool)
    return _cell_occupancy(
        grid.points,
        grid.start,
        grid.origin[0],
        grid.origin[1],
        grid.cell,
        grid.nx,
        grid.ny,
        poses,
        np.ascontiguousarray(lengths, np.float64),
        np.ascontiguousarray(widths, np.float64),
        m,
        n,
    )
