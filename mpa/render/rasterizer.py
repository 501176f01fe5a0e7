"""Render RGB, depth and semantic images of gaussian splats from pinhole cameras."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpa.errors import InputError
from mpa.render.cameras import NUSCENES_RIG, Camera, rig_cameras
from mpa.render.splats import NUM_CLASSES, GaussianCloud, covariances

SKY_RGB = np.array([0.62, 0.76, 0.90])
NEAR = 0.2


@dataclass(frozen=True)
class RenderOutput:
    """rgb (H, W, 3) uint8, depth (H, W) float32 metres (0 where empty), semantic (H, W)
    uint8 class ids (SKY where empty), alpha (H, W) accumulated opacity."""

    rgb: np.ndarray
    depth: np.ndarray
    semantic: np.ndarray
    alpha: np.ndarray


def packed_covariances(cloud: GaussianCloud) -> np.ndarray:
    cov = covariances(cloud)
    return np.ascontiguousarray(
        np.stack([cov[:, 0, 0], cov[:, 0, 1], cov[:, 0, 2], cov[:, 1, 1], cov[:, 1, 2], cov[:, 2, 2]], -1)
    )


class SplatRenderer:
    """Static splats (covariances precomputed once) plus per-frame dynamic splats."""

    def __init__(self, static: GaussianCloud, background: np.ndarray = SKY_RGB):
        self.static = static
        self.static_cov = packed_covariances(static)
        self.background = np.asarray(background, float)

    def _scene(self, dynamic: GaussianCloud | None):
        if dynamic is None or len(dynamic) == 0:
            return self.static, self.static_cov
        return GaussianCloud.concat([self.static, dynamic]), np.concatenate(
            [self.static_cov, packed_covariances(dynamic)]
        )

    def render(self, camera: Camera, dynamic: GaussianCloud | None = None, _prepared=None) -> RenderOutput:
        from mpa.render import _raster_kernel as K

        cloud, cov = _prepared if _prepared is not None else self._scene(dynamic)
        if len(cloud) == 0:
            h, w = camera.height, camera.width
            return RenderOutput(
                np.broadcast_to((self.background * 255).astype(np.uint8), (h, w, 3)).copy(),
                np.zeros((h, w), np.float32),
                np.full((h, w), NUM_CLASSES - 1, np.uint8),
                np.zeros((h, w), np.float32),
            )
        means = np.ascontiguousarray(cloud.means, dtype=np.float64)
        uv, depth, conic, radius = K.project(
            means,
            cov,
            np.ascontiguousarray(camera.R),
            np.ascontiguousarray(camera.t),
            camera.fx,
            camera.fy,
            camera.cx,
            camera.cy,
            camera.width,
            camera.height,
            NEAR,
        )
        visible = np.flatnonzero(radius > 0)
        order = visible[np.argsort(depth[visible], kind="stable")]
        start, lists = K.bin_tiles(order, uv, radius, camera.width, camera.height)
        packed, packed_sem = K.pack(
            lists,
            uv,
            depth,
            conic,
            radius,
            np.ascontiguousarray(cloud.opacity, dtype=np.float64),
            np.ascontiguousarray(cloud.colors, dtype=np.float64),
            np.ascontiguousarray(cloud.semantic, dtype=np.uint8),
        )
        rgb, dep, sem, alpha = K.rasterize(
            start, packed, packed_sem, NUM_CLASSES, camera.width, camera.height, self.background
        )
        return RenderOutput(np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8), dep, sem, alpha)

    def render_rig(
        self,
        ego_pose: np.ndarray,
        dynamic: GaussianCloud | None = None,
        height: int = 112,
        width: int = 200,
        rig=NUSCENES_RIG,
    ) -> dict[str, RenderOutput]:
        if not np.all(np.isfinite(ego_pose)):
            raise InputError("ego pose holds NaN or inf")
        prepared = self._scene(dynamic)  # static + posed agents, covariances, once for all cameras
        return {cam.name: self.render(cam, _prepared=prepared) for cam in rig_cameras(ego_pose, height, width, rig)}
