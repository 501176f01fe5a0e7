"""A BEV perception that lifts the six cameras' features by the rig's geometry: every cell of
the ego-centred BEV raster, at a few heights above the ground, is projected into each camera
with its intrinsics and mounting (``mpa.render.cameras``), the image features are sampled there
bilinearly and averaged over the cameras that see it (parameter-free lifting, as in Simple-BEV,
Harley et al. 2022), and a small BEV CNN decodes the raster.

Why: LTF's learned BEV queries (``mpa.policies.models.LTF``) never learn where to look. Its BEV
loss is flat from the second epoch on, and its raster is one prior map in every frame
(docs/method.md, "What the Q model sees"). The Q model reads the scene through such an encoder,
so it ranks plans by the town's appearance instead of the road and the traffic. Here the
geometry is given, and only what is at each place must be learned.

Output: ``forward(images)`` -> BEV tokens (B, G*G, C), the BEV features average-pooled to the
G x G token grid, and raster logits (B, channels, S, S) in the layout of
``mpa.sim.observers.BEVRasterObserver`` (ego at 3/4 height facing up, ``bev_res`` m per cell)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from mpa import checks as c
from mpa.errors import InputError
from mpa.weights import load_checkpoint, save_checkpoint

KIND = "perception"


@dataclass(frozen=True)
class PerceptionConfig:
    image_hw: tuple[int, int] = (48, 84)
    cameras: int = 6  # the nuScenes rig of mpa.render.cameras, in its order
    image_width: int = 48  # image feature channels (stride 4)
    width: int = 64  # BEV feature channels = the token width
    bev_grid: int = 8  # token grid side
    bev_size: int = 32  # raster side [cells]
    bev_res: float = 1.5  # [m] per cell
    bev_channels: int = 6
    heights: tuple[float, ...] = (0.0, 0.8, 1.6)  # [m] above the ground: road, car bodies, roofs

    def __post_init__(self) -> None:
        from mpa.render.cameras import NUSCENES_RIG

        c.set_checked(self, "image_hw", c.check_ints(self.image_hw, "image_hw", 2, 8, c.MAX_IMAGE))
        c.check_int(self.cameras, "cameras", len(NUSCENES_RIG), len(NUSCENES_RIG))
        c.check_int(self.image_width, "image_width", 1, c.MAX_WIDTH)
        c.check_int(self.width, "width", 4, c.MAX_WIDTH, multiple=4)  # the Q model's 4 attention heads
        c.check_int(self.bev_grid, "bev_grid", 1, c.MAX_GRID)
        c.check_int(self.bev_size, "bev_size", self.bev_grid, c.MAX_RASTER, multiple=self.bev_grid)
        c.check_float(self.bev_res, "bev_res", 0.0, 100.0, lo_open=True)
        c.check_int(self.bev_channels, "bev_channels", 1, c.MAX_CHANNELS)
        c.set_checked(self, "heights", c.check_floats(self.heights, "heights", 8, -5.0, 10.0))


def cell_centres(size: int, res: float) -> tuple[np.ndarray, np.ndarray]:
    """Forward and left [m] of every raster cell's centre (size, size), as BEVRasterObserver lays them."""
    rows, cols = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    return (0.75 * size - rows - 0.5) * res, (size / 2 - cols - 0.5) * res


def sampling_grid(cfg: PerceptionConfig) -> tuple[np.ndarray, np.ndarray]:
    """Where each camera sees each cell centre at each height: ``grid`` (cameras, Z*S, S, 2) in
    ``grid_sample``'s normalized image coordinates (x right, y down, -1..1 edge to edge; 2 where
    unseen) and ``seen`` (cameras, Z, S, S) true where the point is in front of the camera and
    inside its image."""
    from mpa.render.cameras import NUSCENES_RIG, camera_from_spec

    h, w = cfg.image_hw
    fwd, left = cell_centres(cfg.bev_size, cfg.bev_res)
    z = np.asarray(cfg.heights, float)[:, None, None] + np.zeros_like(fwd)[None]  # (Z, S, S)
    pts = np.stack(np.broadcast_arrays(fwd[None], left[None], z), -1).reshape(-1, 3)
    grids, seen = [], []
    for spec in NUSCENES_RIG:  # six fixed cameras: the points of each are one vectorized projection
        uv, depth = camera_from_spec(spec, np.zeros(3), h, w).project(pts)
        u, v = uv[:, 0] / w * 2 - 1, uv[:, 1] / h * 2 - 1
        ok = (depth > 0.1) & (np.abs(u) <= 1) & (np.abs(v) <= 1)
        grids.append(np.where(ok[:, None], np.stack([u, v], -1), 2.0))
        seen.append(ok)
    n = cfg.bev_size
    grid = np.stack(grids).reshape(len(NUSCENES_RIG), len(cfg.heights) * n, n, 2)
    return grid.astype(np.float32), np.stack(seen).reshape(len(NUSCENES_RIG), len(cfg.heights), n, n)


class BEVPerception(nn.Module):
    """Cameras (B, 6, H, W, 3) uint8 -> (tokens (B, G*G, width), raster logits (B, C, S, S))."""

    kind = KIND

    def __init__(self, cfg: PerceptionConfig):
        super().__init__()
        self.cfg = cfg
        ci, cb, zs = cfg.image_width, cfg.width, len(cfg.heights)
        self.image = nn.Sequential(  # stride 4: a 48 x 84 camera gives 12 x 21 features
            nn.Conv2d(3, 32, 5, 2, 2),
            nn.GELU(),
            nn.Conv2d(32, ci, 3, 2, 1),
            nn.GELU(),
            nn.Conv2d(ci, ci, 3, 1, 1),
            nn.GELU(),
        )
        grid, seen = sampling_grid(cfg)
        self.register_buffer("grid", torch.as_tensor(grid), persistent=False)  # geometry: rebuilt, not stored
        self.register_buffer("seen", torch.as_tensor(seen, dtype=torch.float32), persistent=False)
        self.bev = nn.Sequential(
            nn.Conv2d(zs * ci + zs, cb, 1),  # + per height: seen by any camera
            nn.GELU(),
            nn.Conv2d(cb, cb, 3, 1, 1),
            nn.GELU(),
            nn.Conv2d(cb, cb, 3, 1, 1),
            nn.GELU(),
        )
        self.head = nn.Conv2d(cb, cfg.bev_channels, 3, 1, 1)
        self.pool = nn.AdaptiveAvgPool2d(cfg.bev_grid)

    def features(self, images: torch.Tensor) -> torch.Tensor:
        """The BEV feature map (B, width, S, S)."""
        if images.ndim != 5 or images.shape[1] != self.cfg.cameras or tuple(images.shape[2:4]) != self.cfg.image_hw:
            want = (self.cfg.cameras, *self.cfg.image_hw, 3)
            raise InputError(f"images must be (B, {', '.join(map(str, want))}), got {tuple(images.shape)}")
        b, k = images.shape[:2]
        x = images.permute(0, 1, 4, 2, 3).float() / 255.0 - 0.5
        f = self.image(x.flatten(0, 1))  # (B*K, Ci, h, w), camera minor
        zs, n = self.seen.shape[1], self.cfg.bev_size
        grid = self.grid[None].expand(b, -1, -1, -1, -1).flatten(0, 1)  # (B*K, Z*S, S, 2)
        sampled = nn.functional.grid_sample(f, grid, align_corners=False).view(b, k, -1, zs, n, n)
        seen = self.seen[None, :, None]  # (1, K, 1, Z, S, S)
        mean = (sampled * seen).sum(1) / seen.sum(1).clamp(min=1.0)  # (B, Ci, Z, S, S): over the cameras
        cover = (self.seen.sum(0) > 0).float()[None].expand(b, -1, -1, -1)  # (B, Z, S, S)
        return self.bev(torch.cat([mean.flatten(1, 2), cover], 1))

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        z = self.features(images)
        tokens = self.pool(z).flatten(2).transpose(1, 2)  # (B, G*G, width)
        return tokens, self.head(z)

    def losses(self, batch: dict) -> dict[str, torch.Tensor]:
        """BCE of the raster logits on the true raster ``bev`` (B, C, S, S)."""
        _, logits = self.forward(batch["images"])
        loss = nn.functional.binary_cross_entropy_with_logits(logits, batch["bev"].float())
        return {"loss": loss, "bev": loss.detach()}


def save_perception(model: BEVPerception, folder: str | Path, training: dict | None = None) -> Path:
    return save_checkpoint(model, folder, KIND, training)


def load_perception(folder: str | Path, device: str | None = None) -> BEVPerception:
    """A ``perception`` checkpoint (config and every tensor checked; a FormatError naming the file otherwise)."""
    return load_checkpoint(folder, KIND, PerceptionConfig, BEVPerception, device, rebuild="mpa train perception")
