"""A top-down drawing canvas shared by the bird's-eye figures: world metres -> pixels, PNG out."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from mpa.storage.atomic import atomic_path


def canvas(lo: np.ndarray, hi: np.ndarray, scale: float, background=(245, 245, 245)):
    """An image covering the world box [lo, hi] at ``scale`` px/m (x right, y up) and the
    function mapping world points (..., 2) to integer pixels."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    size = np.ceil((hi - lo) * scale).astype(int)
    img = np.full((size[1], size[0], 3), background, np.uint8)

    def px(xy):
        xy = np.asarray(xy, float)
        return np.stack([(xy[..., 0] - lo[0]) * scale, (hi[1] - xy[..., 1]) * scale], -1).round().astype(np.int32)

    return img, px


def write_png(path: str | Path, img: np.ndarray, rgb: bool = True) -> Path:
    """Encode (RGB unless ``rgb=False``, i.e. OpenCV's BGR) and write atomically."""
    ok, buf = cv2.imencode(".png", img[..., ::-1] if rgb else img)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.tobytes())
    return path
