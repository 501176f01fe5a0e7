"""MPA's plan augmentations: rotations x scales of the base plan (21 behaviours), plus noise.

Each candidate keeps its mode label (rotation index, scale index) for the multi-mode adapter.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpa.errors import InputError


@dataclass(frozen=True)
class AugmentConfig:
    rotations_deg: tuple[float, ...] = (-5.0, 0.0, 5.0)
    scales: tuple[float, ...] = (0.1, 0.4, 0.7, 1.0, 1.3, 1.6, 2.0)
    noise_std: float = 0.05  # [m]

    def __post_init__(self) -> None:
        if not self.rotations_deg or not self.scales:
            raise InputError("AugmentConfig needs at least one rotation and one scale")
        if any(abs(r) > 90 for r in self.rotations_deg) or any(s <= 0 for s in self.scales):
            raise InputError("rotations must lie in [-90, 90] degrees and scales be positive")
        if self.noise_std < 0:
            raise InputError("noise_std must be >= 0")

    @property
    def count(self) -> int:
        return len(self.rotations_deg) * len(self.scales)


@dataclass(frozen=True)
class Candidates:
    """plans (K, H, 2) ego frame; modes (K, 2) int (rotation index, scale index)."""

    plans: np.ndarray
    modes: np.ndarray


def augment(
    base_plan: np.ndarray, cfg: AugmentConfig = AugmentConfig(), rng: np.random.Generator | None = None
) -> Candidates:
    """All rotation x scale variants of one ego-frame plan (H, 2), vectorized.

    Scaling stretches the plan along its length (slower / faster), rotation turns it about the
    ego; noise (when an rng is given) perturbs every waypoint."""
    base = np.asarray(base_plan, float)
    if base.ndim != 2 or base.shape[1] != 2 or not np.all(np.isfinite(base)):
        raise InputError(f"base plan must be a finite (H, 2) array, got shape {base.shape}")
    rot = np.radians(np.asarray(cfg.rotations_deg))
    sc = np.asarray(cfg.scales)
    c, s = np.cos(rot), np.sin(rot)
    R = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (Nr, 2, 2)
    plans = np.einsum("rij,hj->rhi", R, base)[:, None] * sc[None, :, None, None]  # (Nr, Ns, H, 2)
    modes = np.stack(np.meshgrid(np.arange(len(rot)), np.arange(len(sc)), indexing="ij"), -1)
    plans = plans.reshape(-1, *base.shape)
    if rng is not None and cfg.noise_std > 0:
        plans = plans + rng.normal(0.0, cfg.noise_std, plans.shape)
    return Candidates(plans, modes.reshape(-1, 2))
