"""Gaussian splats of a scene's static world: road, markings, kerbs, sidewalks, buildings,
vegetation, poles and parked cars, each with its semantic class.

The simulator's ground points (DAC) and static obstacle points (collisions) are the centres
of the ground / obstacle classes, so geometry and appearance cannot disagree (as in HUGSIM).
Obstacles are sampled densely in the 0-2 m band so that an ego box running into them holds
more than HUGSIM's 100-point collision threshold.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import LineString

from mpa.render.assets import asset_splats
from mpa.render.splats import GaussianCloud, Semantic


@dataclass(frozen=True)
class TownStyle:
    name: str
    left_hand: bool
    lane_width: float
    sidewalk: float
    setback: float
    building_height: tuple[float, float]
    building_gap: float
    facade_colors: tuple[tuple[float, float, float], ...]
    asphalt: tuple[float, float, float]
    centre_line: tuple[float, float, float]
    tree_spacing: float
    speed_limit: float


TOWN_A = TownStyle(  # the training town (the paper's Singapore): left-hand, narrow, dense, tall
    "A",
    True,
    3.2,
    2.0,
    1.0,
    (12.0, 30.0),
    2.0,
    ((0.86, 0.86, 0.82), (0.75, 0.78, 0.80), (0.90, 0.84, 0.70), (0.70, 0.74, 0.70)),
    (0.33, 0.33, 0.35),
    (0.95, 0.95, 0.95),
    40.0,
    11.1,
)
TOWN_B = TownStyle(  # the unseen town (the paper's Boston): right-hand, wide, brick, trees
    "B",
    False,
    3.7,
    3.0,
    4.0,
    (7.0, 14.0),
    8.0,
    ((0.55, 0.25, 0.18), (0.62, 0.36, 0.25), (0.45, 0.30, 0.25), (0.75, 0.70, 0.62)),
    (0.27, 0.27, 0.28),
    (0.95, 0.80, 0.20),
    12.0,
    13.9,
)
TOWNS = {"A": TOWN_A, "B": TOWN_B}


def _cloud(means, scales, colors, opacity, semantic) -> GaussianCloud:
    n = len(means)
    return GaussianCloud(
        np.asarray(means, float).reshape(n, 3),
        np.broadcast_to(np.asarray(scales, float), (n, 3)).copy(),
        np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
        np.broadcast_to(np.asarray(opacity, float), (n,)).copy(),
        np.clip(np.broadcast_to(np.asarray(colors, float), (n, 3)), 0, 1).copy(),
        np.full(n, semantic, np.uint8),
    )


def _grid_in(area, spacing: float, rng, z: float = 0.0) -> np.ndarray:
    if area.is_empty:
        return np.zeros((0, 3))
    minx, miny, maxx, maxy = area.bounds
    gx, gy = np.meshgrid(np.arange(minx, maxx, spacing), np.arange(miny, maxy, spacing), indexing="ij")
    pts = np.stack([gx.ravel(), gy.ravel()], -1) + rng.uniform(-0.15, 0.15, (gx.size, 2)) * spacing
    pts = pts[shapely.contains_xy(area, pts[:, 0], pts[:, 1])]
    return np.concatenate([pts, np.full((len(pts), 1), z)], 1)


def _along(line: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``spacing`` metres along a polyline and the unit direction there."""
    ls = LineString(line)
    s = np.arange(0.0, ls.length, spacing)
    pts = np.array([ls.interpolate(v).coords[0] for v in s]) if len(s) else np.zeros((0, 2))
    nxt = np.array([ls.interpolate(min(v + 0.5, ls.length)).coords[0] for v in s]) if len(s) else np.zeros((0, 2))
    d = nxt - pts
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    return pts, d


def _rings(geom) -> list[np.ndarray]:
    polys = getattr(geom, "geoms", [geom])
    out = []
    for p in polys:
        if p.is_empty:
            continue
        out.append(np.asarray(p.exterior.coords))
        out += [np.asarray(r.coords) for r in p.interiors]
    return out


def road_splats(road, markings, style: TownStyle, rng) -> list[GaussianCloud]:
    pts = _grid_in(road, 0.6, rng, 0.0)
    shade = rng.normal(0, 0.03, (len(pts), 1))
    clouds = [_cloud(pts, (0.38, 0.38, 0.02), np.asarray(style.asphalt) + shade, 0.98, Semantic.ROAD)]
    for line, kind in markings:
        p, _ = _along(line, 0.3)
        if kind == "dashed":
            s = np.arange(len(p)) * 0.3
            p = p[(s % 9.0) < 3.0]
        color = style.centre_line if kind == "centre" else (0.95, 0.95, 0.95)
        clouds.append(
            _cloud(
                np.concatenate([p, np.full((len(p), 1), 0.01)], 1),
                (0.12, 0.07, 0.01),
                color,
                0.99,
                Semantic.LANE_MARKING,
            )
        )
    return clouds


def roadside_splats(road, style: TownStyle, rng, parked: list[tuple[np.ndarray, tuple]] = ()) -> list[GaussianCloud]:
    clouds = []
    walk = road.buffer(style.sidewalk, join_style="mitre").difference(road)
    pts = _grid_in(walk, 0.6, rng, 0.15)
    clouds.append(
        _cloud(
            pts,
            (0.35, 0.35, 0.03),
            np.array([0.72, 0.70, 0.66]) + rng.normal(0, 0.02, (len(pts), 1)),
            0.97,
            Semantic.SIDEWALK,
        )
    )
    for ring in _rings(road):  # kerb stones along the road edge
        p, _ = _along(ring, 0.25)
        for z in (0.05, 0.13):
            clouds.append(
                _cloud(
                    np.concatenate([p, np.full((len(p), 1), z)], 1),
                    (0.13, 0.06, 0.05),
                    (0.80, 0.80, 0.76),
                    0.98,
                    Semantic.KERB,
                )
            )
    # building façades facing the road, beyond the sidewalk
    for ring in _rings(road.buffer(style.sidewalk + style.setback, join_style="mitre")):
        clouds += _facades(ring, style, rng)
    # trees and street lamps
    for ring in _rings(road.buffer(style.sidewalk * 0.6)):
        base, _ = _along(ring, style.tree_spacing)
        for b in base[rng.uniform(size=len(base)) < 0.85]:
            clouds += _tree(b, rng)
    for ring in _rings(road.buffer(0.4)):
        base, _ = _along(ring, 35.0)
        for b in base:
            clouds.append(_pole(b, 6.0, rng))
    for pose, size in parked:
        car = asset_splats("car", *size, count=500, seed=int(rng.integers(1 << 30))).transformed(pose)
        clouds.append(
            GaussianCloud(
                car.means,
                car.scales,
                car.quats,
                car.opacity,
                car.colors,
                np.full(len(car), Semantic.PARKED_CAR, np.uint8),
            )
        )
    return clouds


def _facades(ring: np.ndarray, style: TownStyle, rng) -> list[GaussianCloud]:
    ls = LineString(ring)
    out, s = [], 0.0
    while s < ls.length - 4.0:
        length = rng.uniform(12.0, 30.0)
        e = min(s + length, ls.length)
        seg = np.array([ls.interpolate(v).coords[0] for v in np.arange(s, e, 0.2)])
        if len(seg) > 4:
            h = rng.uniform(*style.building_height)
            color = np.asarray(style.facade_colors[rng.integers(len(style.facade_colors))])
            out.append(_facade(seg, h, color, rng))
        s = e + rng.uniform(0.5, 1.5) * style.building_gap
    return out


def _facade(seg: np.ndarray, height: float, color: np.ndarray, rng) -> GaussianCloud:
    d = np.gradient(seg, axis=0)
    n = np.stack([-d[:, 1], d[:, 0]], -1)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
    low_z = np.arange(0.1, 1.65, 0.15)
    high_z = np.arange(1.9, height, 0.75)
    pts, cols = [], []
    for depth in (0.0, 0.3):  # two layers near the ground so a crash holds > 100 points
        p = seg + n * depth
        pz = np.repeat(p, len(low_z), 0)
        pts.append(np.concatenate([pz, np.tile(low_z, len(p))[:, None]], 1))
        cols.append(np.tile(color * 0.85, (len(pz), 1)))
    p = seg[::4]
    pz = np.repeat(p, len(high_z), 0)
    z = np.tile(high_z, len(p))
    along = np.repeat(np.arange(len(p)) * 0.8, len(high_z))
    window = ((along % 3.0) > 1.0) & ((z % 3.2) > 1.2)  # window grid
    c = np.where(window[:, None], np.array([0.25, 0.32, 0.40]), color)
    pts.append(np.concatenate([pz, z[:, None]], 1))
    cols.append(c + rng.normal(0, 0.02, (len(z), 1)))
    means = np.concatenate(pts)
    return GaussianCloud(
        means,
        np.full((len(means), 3), 0.28),
        np.tile([1.0, 0, 0, 0], (len(means), 1)),
        np.full(len(means), 0.97),
        np.clip(np.concatenate(cols), 0, 1),
        np.full(len(means), Semantic.BUILDING, np.uint8),
    )


def _pole(base: np.ndarray, height: float, rng, semantic=Semantic.POLE, color=(0.45, 0.45, 0.48)) -> GaussianCloud:
    z = np.concatenate([np.repeat(np.arange(0.05, 2.0, 0.05), 4), np.arange(2.0, height, 0.2)])
    ang = rng.uniform(0, 2 * np.pi, len(z))
    r = 0.08
    means = np.stack([base[0] + r * np.cos(ang), base[1] + r * np.sin(ang), z], -1)
    return _cloud(means, (0.06, 0.06, 0.12), color, 0.98, semantic)


def _tree(base: np.ndarray, rng) -> list[GaussianCloud]:
    trunk = _pole(base, 3.0, rng, Semantic.VEGETATION, (0.35, 0.25, 0.15))
    n = 120
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rad = rng.uniform(1.2, 2.2)
    means = np.array([base[0], base[1], 3.0 + rad]) + d * rad * rng.uniform(0.6, 1.0, (n, 1))
    green = np.array([0.20, 0.45, 0.18]) + rng.normal(0, 0.05, (n, 3))
    return [trunk, _cloud(means, (0.45, 0.45, 0.45), green, 0.9, Semantic.VEGETATION)]
