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

    def render(self, camera: Camera, dynamic: GaussianCloud | None = None) -> RenderOutput:
        with self._lock:
            return self._render_views([camera], self._scene(dynamic))[0]

    def _render_views(self, cameras: list[Camera], prepared) -> list[RenderOutput]:
        """The images of cameras of one size, rendered together by the compiled kernels."""
        from mpa.render import _raster_kernel as K

        means, cov, opacity, colors, semantic = prepared
        h, w = cameras[0].height, cameras[0].width
        if any((c.height, c.width) != (h, w) for c in cameras):
            raise InputError("cameras rendered together must have one image size")
        if len(means) == 0:
            empty = RenderOutput(
                np.broadcast_to((self.background * 255).astype(np.uint8), (h, w, 3)).copy(),
                np.zeros((h, w), np.float32),
                np.full((h, w), NUM_CLASSES - 1, np.uint8),
                np.zeros((h, w), np.float32),
            )
            return [empty for _ in cameras]
        views = []
        for cam in cameras:  # project, cull and depth-sort per camera; keep only the visible splats
            uv, depth, conic, radius = K.project(
                means,
                cov,
                np.ascontiguousarray(cam.R, dtype=np.float64),
                np.ascontiguousarray(cam.t, dtype=np.float64),
                cam.fx,
                cam.fy,
                cam.cx,
                cam.cy,
                w,
                h,
                NEAR,
            )
            visible = np.flatnonzero(radius > 0)
            order = visible[np.argsort(depth[visible], kind="stable")]
            views.append((uv[order], depth[order], conic[order], radius[order], order))
        view_start = np.cumsum([0] + [len(v[4]) for v in views])
        uv, depth, conic, radius, order = (np.concatenate([v[k] for v in views]) for k in range(5))
        start, lists = K.bin_tiles(view_start, uv, radius, w, h)
        packed, packed_sem = K.pack(lists, uv, depth, conic, radius, opacity[order], colors[order], semantic[order])
        rgb, dep, sem, alpha = K.rasterize(start, packed, packed_sem, len(cameras), NUM_CLASSES, w, h, self.background)
        rgb8 = np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return [RenderOutput(rgb8[c], dep[c], sem[c], alpha[c]) for c in range(len(cameras))]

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
        cameras = rig_cameras(ego_pose, height, width, rig)
        with self._lock:
            views = self._render_views(cameras, self._scene(dynamic))  # static + posed agents, all cameras at once
        return {cam.name: view for cam, view in zip(cameras, views)}
