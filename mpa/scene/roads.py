"""Road-network building blocks for the procedural scenes: roads made of lanes along a
reference line, junction connectors, drivable area and road-edge geometry.

Everything is built for right-hand traffic; ``mirror`` turns a finished scene into its
left-hand twin (y -> -y), so both towns share the layout code.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import LineString
from shapely.ops import unary_union

from mpa.geometry import cumulative_length, polyline_interp
from mpa.scene.model import Lane


def resample(points: np.ndarray, spacing: float = 1.0) -> np.ndarray:
    points = np.asarray(points, float)
    cum = cumulative_length(points)
    s = np.linspace(0.0, cum[-1], max(int(np.ceil(cum[-1] / spacing)) + 1, 2))
    return polyline_interp(points, cum, s)[0]


def offset_line(line: np.ndarray, offset: float) -> np.ndarray:
    """Polyline shifted sideways by ``offset`` (positive = left of the direction of travel)."""
    d = np.gradient(line, axis=0)
    n = np.stack([-d[:, 1], d[:, 0]], -1)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
    return line + offset * n


def arc(center, radius, a0, a1, spacing=1.0) -> np.ndarray:
    n = max(int(abs(a1 - a0) * radius / spacing) + 1, 3)
    a = np.linspace(a0, a1, n)
    return np.stack([center[0] + radius * np.cos(a), center[1] + radius * np.sin(a)], -1)


def bezier(p0, p1, p2, p3, spacing=1.0) -> np.ndarray:
    p0, p1, p2, p3 = (np.asarray(p, float) for p in (p0, p1, p2, p3))
    t = np.linspace(0, 1, 200)[:, None]
    pts = (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3
    return resample(pts, spacing)


@dataclass
class RoadNetwork:
    """Lanes (by id), road surfaces (polygons) and road edges (polylines, kerb side)."""

    lane_width: float
    lanes: dict[str, Lane] = field(default_factory=dict)
    surfaces: list = field(default_factory=list)  # shapely polygons of road surface
    edges: list[np.ndarray] = field(default_factory=list)  # outer road edges (kerb lines)
    markings: list[tuple[np.ndarray, str]] = field(default_factory=list)  # (line, "dashed"|"solid"|"centre")

    def add_lane(self, lane_id: str, centerline: np.ndarray, successors=(), speed_limit: float = 13.9) -> str:
        self.lanes[lane_id] = Lane(lane_id, resample(centerline, 1.0), self.lane_width, tuple(successors), speed_limit)
        return lane_id

    def link(self, a: str, b: str) -> None:
        lane = self.lanes[a]
        self.lanes[a] = Lane(lane.id, lane.centerline, lane.width, (*lane.successors, b), lane.speed_limit)

    def add_road(
        self, name: str, ref: np.ndarray, n_fwd: int, n_bwd: int, parking: float = 0.0, edges: bool = True
    ) -> None:
        """Lanes along reference line ``ref``: forward lanes to its right, backward to its left."""
        w = self.lane_width
        ref = resample(ref, 1.0)
        for i in range(n_fwd):
            self.add_lane(f"{name}_f{i}", offset_line(ref, -(i + 0.5) * w))
        for i in range(n_bwd):
            self.add_lane(f"{name}_b{i}", offset_line(ref, (i + 0.5) * w)[::-1])
        right = n_fwd * w + parking
        left = n_bwd * w + (parking if n_bwd else 0.0)
        poly = _strip(ref, -right, left)
        self.surfaces.append(poly)
        if edges:
            self.edges += [offset_line(ref, -right), offset_line(ref, left)]
        for i in range(1, n_fwd):
            self.markings.append((offset_line(ref, -i * w), "dashed"))
        for i in range(1, n_bwd):
            self.markings.append((offset_line(ref, i * w), "dashed"))
        if n_fwd and n_bwd:
            self.markings.append((ref, "centre"))
        self.markings += [(offset_line(ref, -n_fwd * w), "solid"), (offset_line(ref, n_bwd * w), "solid")]

    def add_surface(self, polygon) -> None:
        self.surfaces.append(polygon)

    def drivable(self):
        return unary_union(self.surfaces).buffer(0)


def _strip(ref: np.ndarray, right: float, left: float):
    a, b = offset_line(ref, right), offset_line(ref, left)
    poly = shapely.Polygon(np.concatenate([a, b[::-1]]))
    return poly if poly.is_valid else poly.buffer(0)


def lane_route(net: RoadNetwork, lane_ids: list[str]) -> np.ndarray:
    parts = []
    for lid in lane_ids:
        pts = net.lanes[lid].centerline
        parts.append(pts if not parts else pts[1:] if np.allclose(parts[-1][-1], pts[0], atol=0.5) else pts)
    return resample(np.concatenate(parts), 1.0)


def edge_clip(edges: list[np.ndarray], keep_out) -> list[np.ndarray]:
    """Cut road edges where they run through ``keep_out`` (junction openings)."""
    out = []
    for e in edges:
        geom = LineString(e).difference(keep_out)
        for g in getattr(geom, "geoms", [geom]):
            if not g.is_empty and g.length > 2.0:
                out.append(np.asarray(g.coords))
    return out
