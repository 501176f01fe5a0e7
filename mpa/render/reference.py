"""Reference rasterizer: per pixel, every gaussian, in NumPy. Slow and simple on purpose; the
compiled tile rasterizer must agree with it (tests/test_render.py).

Rules (the same as 3DGS): a gaussian in front of the near plane projects with the EWA
Jacobian to a 2D covariance (+0.3 px^2 low-pass); it touches the pixels within its 3-sigma
square; alpha = min(0.99, opacity * exp(-d^T Sigma^-1 d / 2)), ignored below 1/255;
gaussians are composited front to back (stable depth order) and compositing stops before the
gaussian that would bring transmittance under 1e-4.
"""

from __future__ import annotations

import numpy as np

from mpa.render.cameras import Camera
from mpa.render.rasterizer import NEAR, SKY_RGB, RenderOutput
from mpa.render.splats import NUM_CLASSES, GaussianCloud, covariances


def render_reference(camera: Camera, cloud: GaussianCloud, background=SKY_RGB) -> RenderOutput:
    h, w = camera.height, camera.width
    pc = cloud.means @ camera.R.T + camera.t
    keep = pc[:, 2] >= NEAR
    idx = np.flatnonzero(keep)
    pc = pc[idx]
    cov_cam = camera.R @ covariances(cloud)[idx] @ camera.R.T
    lim_x, lim_y = 1.3 * 0.5 * w / camera.fx, 1.3 * 0.5 * h / camera.fy
    z = pc[:, 2]
    tx = np.clip(pc[:, 0] / z, -lim_x, lim_x) * z
    ty = np.clip(pc[:, 1] / z, -lim_y, lim_y) * z
    J = np.zeros((len(idx), 2, 3))
    J[:, 0, 0], J[:, 0, 2] = camera.fx / z, -camera.fx * tx / z**2
    J[:, 1, 1], J[:, 1, 2] = camera.fy / z, -camera.fy * ty / z**2
    cov2d = J @ cov_cam @ np.swapaxes(J, 1, 2) + 0.3 * np.eye(2)
    det = np.linalg.det(cov2d)
    good = det > 0
    idx, z, cov2d, pc = idx[good], z[good], cov2d[good], pc[good]
    inv = np.linalg.inv(cov2d)
    mid = 0.5 * (cov2d[:, 0, 0] + cov2d[:, 1, 1])
    lam = mid + np.sqrt(np.maximum(0.1, mid**2 - np.linalg.det(cov2d)))  # 3DGS's eigenvalue bound
    radius = np.ceil(3.0 * np.sqrt(lam))
    u = camera.fx * pc[:, 0] / z + camera.cx
    v = camera.fy * pc[:, 1] / z + camera.cy
    order = np.argsort(z, kind="stable")
    rgb = np.zeros((h, w, 3))
    depth = np.zeros((h, w))
    sem = np.full((h, w), NUM_CLASSES - 1, np.uint8)
    alpha_img = np.zeros((h, w))
    for py in range(h):  # the obvious loops: every pixel, every gaussian in depth order
        for px in range(w):
            d = np.stack([px + 0.5 - u, py + 0.5 - v], -1)
            inside = (np.abs(d[:, 0]) <= radius) & (np.abs(d[:, 1]) <= radius)
            power = -0.5 * np.einsum("ni,nij,nj->n", d, inv, d)
            alpha = np.minimum(0.99, cloud.opacity[idx] * np.exp(np.minimum(power, 0.0)))
            T, c, dd = 1.0, np.zeros(3), 0.0
            weights = np.zeros(NUM_CLASSES)
            for g in order:
                if not inside[g] or power[g] > 0 or alpha[g] < 1.0 / 255.0:
                    continue
                if T * (1 - alpha[g]) < 1e-4:
                    break
                wgt = alpha[g] * T
                c += cloud.colors[idx[g]] * wgt
                dd += z[g] * wgt
                if cloud.semantic[idx[g]] < NUM_CLASSES:
                    weights[cloud.semantic[idx[g]]] += wgt
                T *= 1 - alpha[g]
            rgb[py, px] = c + T * np.asarray(background)
            alpha_img[py, px] = 1 - T
            depth[py, px] = dd / (1 - T) if 1 - T > 1e-6 else 0.0
            if weights.max() > T:
                sem[py, px] = int(np.argmax(weights))
    return RenderOutput(
        np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8), depth.astype(np.float32), sem, alpha_img.astype(np.float32)
    )
