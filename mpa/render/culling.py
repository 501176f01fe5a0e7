"""Conservative frustum culling of a scene's static splats by spatial chunk, so a camera projects
only the splats of the chunks it may see, with the same images as projecting them all.

The static splats are grouped by a ground grid (``CHUNK_METRES`` cells). Each chunk keeps the
sphere that holds its splats' centres and the largest trace of their covariances. A chunk is
skipped for a camera only where the rasterizer's own cheap test would cull every splat in it
(``mpa.render._raster_kernel._project_one``):

- every centre lies in front of the camera by less than the near distance, or
- every centre projects so far off one image side that even the largest splat radius the
  kernel's bound allows at that depth stays off the image.

For the second, a splat at depth z has the bound r_max = 3 sqrt(|T|_F^2 tr S + 0.92) + 2 pixels.
|T|_F^2 = |J|_F^2 <= (fx^2 (1 + lim_x^2) + fy^2 (1 + lim_y^2)) / z^2, from the Jacobian's
lateral clamp. The chunk's sphere bounds z from below, and the extreme of x - a z over a sphere
is the centre's value +- its radius times sqrt(1 + a^2). One pixel of slack covers rounding."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CHUNK_METRES = 8.0
SLACK_PX = 1.0
LOW_PASS_TERMS = 0.92  # 2 LOW_PASS + 0.32 in the kernel's r_max
JACOBIAN_CLAMP = 1.3  # the kernel's lateral limit, in half image widths


@dataclass(frozen=True)
class SplatChunks:
    """Static splats by ground-grid chunk. centres (C, 3) and radii (C,): a sphere holding each
    chunk's splat centres; max_trace (C,): the largest covariance trace in the chunk;
    chunk_of (N,): each splat's chunk."""

    centres: np.ndarray
    radii: np.ndarray
    max_trace: np.ndarray
    chunk_of: np.ndarray

    @staticmethod
    def build(means: np.ndarray, packed_cov: np.ndarray, size: float = CHUNK_METRES) -> SplatChunks:
        """means (N, 3), packed_cov (N, 6) as (xx, xy, xz, yy, yz, zz)."""
        means = np.asarray(means, np.float64)
        cells = np.floor(means[:, :2] / size).astype(np.int64)
        _, chunk_of = np.unique(cells, axis=0, return_inverse=True)
        chunk_of = chunk_of.reshape(-1).astype(np.int32)
        count = int(chunk_of.max()) + 1 if len(chunk_of) else 0
        lo = np.full((count, 3), np.inf)
        hi = np.full((count, 3), -np.inf)
        np.minimum.at(lo, chunk_of, means)
        np.maximum.at(hi, chunk_of, means)
        centres = (lo + hi) / 2
        radii = np.zeros(count)
        np.maximum.at(radii, chunk_of, np.linalg.norm(means - centres[chunk_of], axis=1))
        trace = np.maximum(packed_cov[:, 0] + packed_cov[:, 3] + packed_cov[:, 5], 0.0)
        max_trace = np.zeros(count)
        np.maximum.at(max_trace, chunk_of, trace)
        return SplatChunks(centres, radii, max_trace, chunk_of)

    def visible_chunks(self, R, t, fx, fy, cx, cy, width: int, height: int, near: float) -> np.ndarray:
        """(C,) bool: the chunks of which the camera (world -> camera R, t; pinhole fx, fy, cx, cy)
        may see a splat; False only where the kernel would cull all of the chunk's splats."""
        c = self.centres @ np.asarray(R, float).T + np.asarray(t, float)  # (C, 3) camera frame
        rad = self.radii * (1 + 1e-9) + 1e-9
        behind = c[:, 2] + rad < near
        z_low = np.maximum(near, c[:, 2] - rad)
        lim_x, lim_y = JACOBIAN_CLAMP * 0.5 * width / fx, JACOBIAN_CLAMP * 0.5 * height / fy
        jacobian = fx * fx * (1 + lim_x * lim_x) + fy * fy * (1 + lim_y * lim_y)
        r_bound = 3.0 * np.sqrt(jacobian / (z_low * z_low) * self.max_trace + LOW_PASS_TERMS) + 2.0 + SLACK_PX
        off = behind
        for axis, f, centre, size in ((0, fx, cx, width), (1, fy, cy, height)):
            before = (-centre - r_bound) / f  # x/z below this: off the first side
            after = (size + r_bound - centre) / f  # x/z above this: off the last side
            off = off | (c[:, axis] - before * c[:, 2] + rad * np.sqrt(1 + before * before) < 0)
            off = off | (c[:, axis] - after * c[:, 2] - rad * np.sqrt(1 + after * after) > 0)
        return ~off

    def rows_in_view(self, R, t, fx, fy, cx, cy, width: int, height: int, near: float) -> np.ndarray:
        """The static rows (ascending) of the chunks the camera may see."""
        keep = self.visible_chunks(R, t, fx, fy, cx, cy, width, height, near)
        return np.flatnonzero(keep[self.chunk_of])
