"""Compiled tile rasterizer for 3D gaussians (numba): EWA projection, frustum culling, tile
binning in depth order, front-to-back compositing with early termination, for the C cameras of
a rig in each call (each gaussian read once for all cameras; the tiles of all cameras shared
among the threads).

``mpa.render.reference`` is the simple per-pixel NumPy version the tests compare against.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4
LOW_PASS = 0.3  # pixel^2 added to the 2D covariance (3DGS anti-aliasing)
TILE = 16
SLACK = 1e-6  # [log alpha] margin of the exact skips over rounding (powers are sums of terms < 1e4)
ROW = 13  # columns of the row table (gather_view)


@njit(cache=True, inline="always")
def _project_one(means, cov3d, R, t, fx, fy, cx, cy, width, height, near, i, uv, depth, conic, radius):
    px = R[0, 0] * means[i, 0] + R[0, 1] * means[i, 1] + R[0, 2] * means[i, 2] + t[0]
    py = R[1, 0] * means[i, 0] + R[1, 1] * means[i, 1] + R[1, 2] * means[i, 2] + t[1]
    pz = R[2, 0] * means[i, 0] + R[2, 1] * means[i, 1] + R[2, 2] * means[i, 2] + t[2]
    if pz < near:
        return
    # clamp the Jacobian's lateral terms like 3DGS (stabilises far-off-axis splats)
    lim_x = 1.3 * (0.5 * width / fx)
    lim_y = 1.3 * (0.5 * height / fy)
    tx = min(lim_x, max(-lim_x, px / pz)) * pz
    ty = min(lim_y, max(-lim_y, py / pz)) * pz
    j00, j02 = fx / pz, -fx * tx / (pz * pz)
    j11, j12 = fy / pz, -fy * ty / (pz * pz)
    # T = J W (2 x 3), then the 2D covariance T S T^T, in scalars (no per-gaussian arrays)
    t00 = j00 * R[0, 0] + j02 * R[2, 0]
    t01 = j00 * R[0, 1] + j02 * R[2, 1]
    t02 = j00 * R[0, 2] + j02 * R[2, 2]
    t10 = j11 * R[1, 0] + j12 * R[2, 0]
    t11 = j11 * R[1, 1] + j12 * R[2, 1]
    t12 = j11 * R[1, 2] + j12 * R[2, 2]
    sxx, sxy, sxz, syy, syz, szz = cov3d[i, 0], cov3d[i, 1], cov3d[i, 2], cov3d[i, 3], cov3d[i, 4], cov3d[i, 5]
    # cheap exact cull first (most splats lie outside this camera): the radius below is at
    # most 3 sqrt(a + c + 0.32) with a + c <= |T|_F^2 trace(S) + 2 LOW_PASS (S is PSD);
    # two pixels of slack cover the ceil and rounding: only splats the full test culls are skipped
    u = fx * px / pz + cx
    v = fy * py / pz + cy
    tn = t00 * t00 + t01 * t01 + t02 * t02 + t10 * t10 + t11 * t11 + t12 * t12
    r_max = 3.0 * math.sqrt(tn * max(sxx + syy + szz, 0.0) + 2.0 * LOW_PASS + 0.32) + 2.0
    if u + r_max < 0 or u - r_max > width or v + r_max < 0 or v - r_max > height:
        return
    u0 = t00 * sxx + t01 * sxy + t02 * sxz
    u1 = t00 * sxy + t01 * syy + t02 * syz
    u2 = t00 * sxz + t01 * syz + t02 * szz
    w0 = t10 * sxx + t11 * sxy + t12 * sxz
    w1 = t10 * sxy + t11 * syy + t12 * syz
    w2 = t10 * sxz + t11 * syz + t12 * szz
    a = u0 * t00 + u1 * t01 + u2 * t02 + LOW_PASS
    b = u0 * t10 + u1 * t11 + u2 * t12
    c = w0 * t10 + w1 * t11 + w2 * t12 + LOW_PASS
    det = a * c - b * b
    if det <= 0.0:
        return
    mid = 0.5 * (a + c)
    lam = mid + math.sqrt(max(0.1, mid * mid - det))
    r = int(math.ceil(3.0 * math.sqrt(lam)))
    if u + r < 0 or u - r > width or v + r < 0 or v - r > height:
        return
    uv[i, 0], uv[i, 1] = u, v
    depth[i] = pz
    conic[i, 0], conic[i, 1], conic[i, 2] = c / det, -b / det, a / det
    radius[i] = r


@njit(cache=True, parallel=True)
def project(means, cov3d, R, t, fx, fy, cx, cy, width, height, near, uv, depth, conic, radius):
    """Per gaussian of one camera, into the given (n, ...) arrays: pixel centre (u, v), depth z,
    conic (a, b, c) of the inverse 2D covariance, and radius in pixels (0 = culled; only the
    radius of a culled row is written). cov3d holds (xx, xy, xz, yy, yz, zz)."""
    for i in prange(means.shape[0]):
        radius[i] = 0
        _project_one(means, cov3d, R, t, fx, fy, cx, cy, width, height, near, i, uv, depth, conic, radius)


@njit(cache=True, parallel=True)
def project_chunked(keep, chunk_of, means, cov3d, R, t, fx, fy, cx, cy, width, height, near, uv, depth, conic, radius):
    """:func:`project` where the first ``len(chunk_of)`` gaussians (the static ones) are projected
    only if their chunk is kept (``keep[chunk_of[i]]``); a skipped one gets radius 0."""
    n_static = chunk_of.shape[0]
    for i in prange(means.shape[0]):
        radius[i] = 0
        if i < n_static and not keep[chunk_of[i]]:
            continue
        _project_one(means, cov3d, R, t, fx, fy, cx, cy, width, height, near, i, uv, depth, conic, radius)


@njit(cache=True, parallel=True)
def gather_view(order, uv, depth, conic, radius, opacity, colors, semantic, rows, rows_sem, at):
    """Write the splats ``order`` (one camera's visible ones, in depth order) as rows
    ``at:at + len(order)`` of the (m, ROW) row table (u, v, conic a, b, c, opacity, radius, depth,
    r, g, b, alpha level, row flatness) and its semantic column: the layout the compositing
    reads. The last two are the per-splat terms of ``rasterize``'s exact skips, computed once
    here instead of once per tile entry."""
    for k in prange(order.shape[0]):
        g, q = order[k], at + k
        rows[q, 0], rows[q, 1] = uv[g, 0], uv[g, 1]
        rows[q, 2], rows[q, 3], rows[q, 4] = conic[g, 0], conic[g, 1], conic[g, 2]
        rows[q, 5] = opacity[g]
        rows[q, 6] = radius[g]
        rows[q, 7] = depth[g]
        rows[q, 8], rows[q, 9], rows[q, 10] = colors[g, 0], colors[g, 1], colors[g, 2]
        op = opacity[g]
        # log(ALPHA_MIN / op) is only read where op >= ALPHA_MIN (rasterize skips the others)
        rows[q, 11] = math.log(ALPHA_MIN / op) - SLACK if op >= ALPHA_MIN else 0.0
        rows[q, 12] = conic[g, 2] - conic[g, 1] * conic[g, 1] / conic[g, 0]
        rows_sem[q] = semantic[g]


@njit(cache=True, inline="always")
def _tile_span(u, v, r, tx, ty):
    """The tiles (first and last column, first and last row) a splat's square of radius r touches."""
    x0, x1 = max(int((u - r) // TILE), 0), min(int((u + r) // TILE), tx - 1)
    y0, y1 = max(int((v - r) // TILE), 0), min(int((v + r) // TILE), ty - 1)
    return x0, x1, y0, y1


@njit(cache=True, parallel=True)
def bin_tiles(view_start, rows, width, height):
    """Per-tile lists of splats in depth order for C cameras at once. Rows
    ``view_start[c]:view_start[c + 1]`` of the row table (``gather_view``) are camera c's
    visible splats, sorted by depth. Tile k of camera c is global tile c * tiles + k; an entry is a row index. Returns
    (global start offsets, entries)."""
    n_cam = len(view_start) - 1
    tx, ty = (width + TILE - 1) // TILE, (height + TILE - 1) // TILE
    tiles = tx * ty
    counts = np.zeros(n_cam * tiles + 1, np.int64)
    for c in prange(n_cam):  # each camera counts into its own tiles
        for g in range(view_start[c], view_start[c + 1]):
            x0, x1, y0, y1 = _tile_span(rows[g, 0], rows[g, 1], rows[g, 6], tx, ty)
            for yy in range(y0, y1 + 1):
                for xx in range(x0, x1 + 1):
                    counts[c * tiles + yy * tx + xx + 1] += 1
    start = np.cumsum(counts)
    fill = start[:-1].copy()
    lists = np.empty(start[-1], np.int64)
    for c in prange(n_cam):
        for g in range(view_start[c], view_start[c + 1]):
            x0, x1, y0, y1 = _tile_span(rows[g, 0], rows[g, 1], rows[g, 6], tx, ty)
            for yy in range(y0, y1 + 1):
                for xx in range(x0, x1 + 1):
                    k = c * tiles + yy * tx + xx
                    lists[fill[k]] = g
                    fill[k] += 1
    return start, lists


@njit(cache=True, parallel=True)
def pack(lists, rows, rows_sem, packed, packed_sem):
    """Per-entry copies of the row table in tile-list order, into ``packed`` / ``packed_sem``
    (sequential reads later)."""
    for q in prange(lists.shape[0]):
        g = lists[q]
        for k in range(ROW):
            packed[q, k] = rows[g, k]
        packed_sem[q] = rows_sem[g]


@njit(cache=True, parallel=True)
def rasterize(start, packed, packed_sem, n_cam, n_classes, width, height, background):
    """Per tile of each of the C cameras, gaussians in depth order; each one visits only the
    pixels of its 3-sigma square inside the tile, so small far-away splats cost a few pixels,
    not the whole tile. Per-pixel state (transmittance, sums, done flag) keeps the exact
    front-to-back result. Returns (C, H, W) images.

    Two exact shortcuts: a pixel where alpha = op * exp(power) cannot reach ALPHA_MIN, and a
    row whose largest power (the peak of the row's parabola in dx) cannot, are skipped without
    computing exp: their test ``power < log(ALPHA_MIN / op) - SLACK`` implies ``alpha <
    ALPHA_MIN`` with a margin far above rounding, so they are the pixels the full test skips.

    A third skips finished pixels: each tile row keeps the span of its pixels that are not done
    (transmittance still above T_MIN), and a splat visits only that part of its square. Done
    pixels are skipped by the per-pixel test as well, so the images are the same; on the rig's
    48 x 84 cameras about two thirds of the pixel visits were to done pixels (the road ahead
    saturates early, the sky above it never does)."""
    tx = (width + TILE - 1) // TILE
    ty = (height + TILE - 1) // TILE
    tiles = tx * ty
    rgb = np.zeros((n_cam, height, width, 3), np.float32)
    dep = np.zeros((n_cam, height, width), np.float32)
    sem = np.zeros((n_cam, height, width), np.uint8)
    alpha_out = np.zeros((n_cam, height, width), np.float32)
    n_all = n_cam * tiles
    half = (n_all + 1) // 2
    for j in prange(n_all):
        # interleaved: prange hands each thread a contiguous run of j, and a run of every other
        # tile mixes sky and road rows (a run of the image's top or bottom half would not)
        gt = 2 * j if j < half else 2 * (j - half) + 1
        cam, tile = gt // tiles, gt % tiles
        tyi, txi = tile // tx, tile % tx
        x0, y0 = txi * TILE, tyi * TILE
        x1, y1 = min(x0 + TILE, width), min(y0 + TILE, height)
        T = np.ones((TILE, TILE))
        acc = np.zeros((TILE, TILE, 4))  # r, g, b, depth
        weights = np.zeros((TILE, TILE, n_classes))
        done = np.zeros((TILE, TILE), np.bool_)
        # per tile row, the first and last column (tile coordinates) not yet done
        span_lo = np.zeros(TILE, np.int64)
        span_hi = np.full(TILE, x1 - x0 - 1, np.int64)
        active = (x1 - x0) * (y1 - y0)
        for q in range(start[gt], start[gt + 1]):
            if active == 0:
                break
            u, v, rg = packed[q, 0], packed[q, 1], packed[q, 6]
            ca, cb, cc, op = packed[q, 2], packed[q, 3], packed[q, 4], packed[q, 5]
            if op < ALPHA_MIN:  # op * exp(power <= 0) < ALPHA_MIN everywhere
                continue
            level = packed[q, 11]  # log(ALPHA_MIN / op) - SLACK
            flat = packed[q, 12]  # cc - cb^2 / ca: the row's peak power is -dy^2 flat / 2
            # read once per entry: the compiler cannot hoist reads of ``packed`` past the writes
            # to the tile's accumulators (they might alias)
            cr, cg, cbl, cd, cls = packed[q, 8], packed[q, 9], packed[q, 10], packed[q, 7], packed_sem[q]
            # pixels whose centre lies within the gaussian's square: |px + 0.5 - u| <= r
            px0 = max(x0, int(math.ceil(u - rg - 0.5)))
            px1 = min(x1 - 1, int(math.floor(u + rg - 0.5)))
            py0 = max(y0, int(math.ceil(v - rg - 0.5)))
            py1 = min(y1 - 1, int(math.floor(v + rg - 0.5)))
            for py in range(py0, py1 + 1):
                ly = py - y0
                lo, hi = max(px0, x0 + span_lo[ly]), min(px1, x0 + span_hi[ly])
                if lo > hi:  # the row's part of the square is done
                    continue
                dy = py + 0.5 - v
                if -0.5 * dy * dy * flat < level:
                    continue
                for px in range(lo, hi + 1):
                    lx = px - x0
                    if done[ly, lx]:
                        continue
                    dx = px + 0.5 - u
                    power = -0.5 * (ca * dx * dx + cc * dy * dy) - cb * dx * dy
                    if power > 0.0 or power < level:
                        continue
                    alpha = min(ALPHA_MAX, op * math.exp(power))
                    if alpha < ALPHA_MIN:
                        continue
                    t_now = T[ly, lx]
                    test_t = t_now * (1.0 - alpha)
                    if test_t < T_MIN:
                        done[ly, lx] = True
                        active -= 1
                        while span_lo[ly] <= span_hi[ly] and done[ly, span_lo[ly]]:
                            span_lo[ly] += 1
                        while span_hi[ly] >= span_lo[ly] and done[ly, span_hi[ly]]:
                            span_hi[ly] -= 1
                        continue
                    w = alpha * t_now
                    acc[ly, lx, 0] += cr * w
                    acc[ly, lx, 1] += cg * w
                    acc[ly, lx, 2] += cbl * w
                    acc[ly, lx, 3] += cd * w
                    if cls < n_classes:
                        weights[ly, lx, cls] += w
                    T[ly, lx] = test_t
        for py in range(y0, y1):
            for px in range(x0, x1):
                ly, lx = py - y0, px - x0
                t_end = T[ly, lx]
                rgb[cam, py, px, 0] = acc[ly, lx, 0] + t_end * background[0]
                rgb[cam, py, px, 1] = acc[ly, lx, 1] + t_end * background[1]
                rgb[cam, py, px, 2] = acc[ly, lx, 2] + t_end * background[2]
                a = 1.0 - t_end
                alpha_out[cam, py, px] = a
                dep[cam, py, px] = acc[ly, lx, 3] / a if a > 1e-6 else 0.0
                best, kbest = t_end, n_classes - 1  # the sky / background class wins ties
                for k in range(n_classes):
                    if weights[ly, lx, k] > best:
                        best, kbest = weights[ly, lx, k], k
                sem[cam, py, px] = kbest
    return rgb, dep, sem, alpha_out
