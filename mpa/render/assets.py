"""Vehicle and pedestrian splat assets sampled from the meshes in assets/meshes (trimesh).

``build_meshes`` (run by ``mpa scenes build-assets``) writes the meshes; they are committed,
and ``asset_splats`` samples them into gaussians in the asset's body frame (x forward,
y left, z up, origin on the ground under the box centre).
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
import trimesh

from mpa.render.splats import GaussianCloud, Semantic
from mpa.resources import assets_dir

ASSETS = assets_dir("meshes")


def _box(extents, center, color):
    m = trimesh.creation.box(extents=extents)
    m.apply_translation(center)
    m.visual.face_colors = np.tile(np.append(color, 255), (len(m.faces), 1))
    return m


def car_mesh(length=4.5, width=1.9, height=1.6) -> trimesh.Trimesh:
    body_h = 0.55 * height
    parts = [
        _box([length, width, body_h], [0, 0, 0.25 + body_h / 2], [200, 200, 200]),
        _box(
            [0.55 * length, 0.9 * width, height - body_h - 0.25],
            [-0.05 * length, 0, 0.25 + body_h + (height - body_h - 0.25) / 2],
            [60, 70, 90],
        ),
    ]
    for sx in (-0.32, 0.32):
        for sy in (-0.5, 0.5):
            wheel = trimesh.creation.cylinder(radius=0.33, height=0.25, sections=16)
            wheel.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
            wheel.apply_translation([sx * length, sy * (width - 0.2), 0.33])
            wheel.visual.face_colors = np.tile([25, 25, 25, 255], (len(wheel.faces), 1))
            parts.append(wheel)
    return trimesh.util.concatenate(parts)


def pedestrian_mesh(height=1.75) -> trimesh.Trimesh:
    legs = trimesh.creation.cylinder(radius=0.15, height=0.85, sections=12)
    legs.apply_translation([0, 0, 0.425])
    legs.visual.face_colors = np.tile([40, 50, 90, 255], (len(legs.faces), 1))
    torso = trimesh.creation.cylinder(radius=0.2, height=0.6, sections=12)
    torso.apply_translation([0, 0, 1.15])
    torso.visual.face_colors = np.tile([190, 60, 50, 255], (len(torso.faces), 1))
    head = trimesh.creation.icosphere(subdivisions=2, radius=0.12)
    head.apply_translation([0, 0, height - 0.12])
    head.visual.face_colors = np.tile([220, 180, 150, 255], (len(head.faces), 1))
    return trimesh.util.concatenate([legs, torso, head])


def build_meshes(folder: Path = ASSETS) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for name, mesh in (("car", car_mesh()), ("pedestrian", pedestrian_mesh())):
        path = folder / f"{name}.ply"
        mesh.export(path)
        out.append(path)
    return out


@lru_cache(maxsize=8)
def _sampled(name: str, count: int, seed: int):
    path = ASSETS / f"{name}.ply"
    mesh = trimesh.load(path, force="mesh") if path.is_file() else (car_mesh() if name == "car" else pedestrian_mesh())
    points, faces = trimesh.sample.sample_surface(mesh, count, seed=seed)
    colors = np.asarray(mesh.visual.face_colors)[faces, :3] / 255.0
    return np.asarray(points), colors, np.asarray(mesh.face_normals)[faces], mesh.extents


BODY_COLORS = np.array(
    [
        [0.78, 0.78, 0.80],
        [0.15, 0.15, 0.17],
        [0.65, 0.10, 0.10],
        [0.12, 0.25, 0.55],
        [0.85, 0.85, 0.85],
        [0.45, 0.47, 0.50],
    ]
)


def _normal_quats(normals: np.ndarray) -> np.ndarray:
    """Quaternions (w, x, y, z) turning +z onto each unit normal (flat splats on the surface)."""
    n = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    axis = np.stack([-n[:, 1], n[:, 0], np.zeros(len(n))], -1)  # e_z x n
    s = np.linalg.norm(axis, axis=1)
    angle = np.arccos(np.clip(n[:, 2], -1.0, 1.0))
    axis = np.where(s[:, None] > 1e-9, axis / np.maximum(s[:, None], 1e-12), np.array([1.0, 0.0, 0.0]))
    return np.concatenate([np.cos(angle / 2)[:, None], axis * np.sin(angle / 2)[:, None]], 1)


def asset_splats(
    kind: str, length: float, width: float, height: float, count: int = 800, seed: int = 0
) -> GaussianCloud:
    """Splats of a car (any vehicle) or pedestrian scaled to the box (length, width, height);
    flat splats lying on the mesh surface; ``seed`` picks the vehicle's body colour."""
    name = "pedestrian" if kind == "pedestrian" else "car"
    points, colors, normals, extents = _sampled(name, count, 0)
    scale = np.array([length, width, height]) / np.maximum(extents, 1e-6)
    means = points * scale
    means[:, 2] -= means[:, 2].min()
    colors = colors.copy()
    if name == "car":  # each vehicle gets a body colour of its own (the grey body faces)
        body = np.all(np.abs(colors - 200 / 255) < 1e-3, axis=1)
        colors[body] = BODY_COLORS[seed % len(BODY_COLORS)]
    n = len(means)
    area = 2 * (length * width + length * height + width * height) if name == "car" else 2.5
    size = 1.2 * np.sqrt(area / count)
    sem = Semantic.PEDESTRIAN if name == "pedestrian" else Semantic.VEHICLE
    return GaussianCloud(
        means,
        np.tile([size, size, 0.01], (n, 1)),
        _normal_quats(normals),
        np.full(n, 0.95),
        colors,
        np.full(n, sem, np.uint8),
    )
