"""Render RGB, depth and semantic images of gaussian splats from pinhole cameras."""

from __future__ import annotations

import threading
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
    """Static splats (covariances and kernel inputs prepared once) plus per-frame dynamic splats.

    The kernels' input arrays hold the static rows first and the frame's dynamic rows after
    them, in buffers kept across frames: a frame writes only its few hundred dynamic rows
    instead of concatenating the scene's ~10^5 static ones (a lock keeps one frame in the
    buffers at a time)."""

    def __init__(self, static: GaussianCloud, background: np.ndarray = SKY_RGB):
        self.static = static
        self.background = np.asarray(background, float)
        self._n = len(static)
        self._buffers = self._arrays(static, packed_covariances(static), 0)
        self._lock = threading.Lock()

    @staticmethod
    def _arrays(cloud: GaussianCloud, cov: np.ndarray, spare: int) -> tuple[np.ndarray, ...]:
        """(means, cov, opacity, colors, semantic) in the kernels' dtypes, with ``spare`` empty rows."""
        n = len(cloud)
        out = (
            np.empty((n + spare, 3)),
            np.empty((n + spare, 6)),
            np.empty(n + spare),
            np.empty((n + spare, 3)),
            np.empty(n + spare, np.uint8),
        )
        for buf, value in zip(out, (cloud.means, cov, cloud.opacity, cloud.colors, cloud.semantic)):
            buf[:n] = value
        return out

    def _scene(self, dynamic: GaussianCloud | None) -> tuple[np.ndarray, ...]:
        """The kernel inputs of the static + dynamic splats (static rows first); call under the lock."""
        n, m = self._n, 0 if dynamic is None else len(dynamic)
        if n + m > len(self._buffers[0]):  # grow (rarely: more agents in view than ever before)
            grown = self._arrays(self.static, self._buffers[1][:n], max(m, 2 * (len(self._buffers[0]) - n), 64))
            self._buffers = grown
        if m:
            cov = packed_covariances(dynamic)
            for buf, value in zip(
                self._buffers, (dynamic.means, cov, dynamic.opacity, dynamic.colors, dynamic.semantic)
            ):
                buf[n : n + m] = value
        return tuple(buf[: n + m] for buf in self._buffers)

    def render(self, camera: Camera, dynamic: GaussianCloud | None = None, _prepared=None) -> RenderOutput:
        if _prepared is None:
            with self._lock:
                return self._render(camera, self._scene(dynamic))
        return self._render(camera, _prepared)

    def _render(self, camera: Camera, prepared) -> RenderOutput:
        from mpa.render import _raster_kernel as K

        means, cov, opacity, colors, semantic = prepared
        if len(means) == 0:
            h, w = camera.height, camera.width
            return RenderOutput(
                np.broadcast_to((self.background * 255).astype(np.uint8), (h, w, 3)).copy(),
                np.zeros((h, w), np.float32),
                np.full((h, w), NUM_CLASSES - 1, np.uint8),
                np.zeros((h, w), np.float32),
            )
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
        packed, packed_sem = K.pack(lists, uv, depth, conic, radius, opacity, colors, semantic)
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
        with self._lock:
            prepared = self._scene(dynamic)  # static + posed agents, once for all cameras
            return {cam.name: self._render(cam, prepared) for cam in rig_cameras(ego_pose, height, width, rig)}
