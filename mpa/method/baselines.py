"""Baselines trained on the same counterfactual data as MPA.

``ad-mlp-cf``: the AD-MLP architecture (ego only) imitating the best candidate a* of every
counterfactual state. ``bc-safe``: the camera LTF architecture imitating a* on the safe
segments only (states whose a* does not collide). ``diffusion``: a DDIM planner on images and
history with no base policy (the plan itself is diffused, one mode).
The first two are ordinary policy checkpoints (assets/policies/NAME); the third is below."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from mpa import checks as c
from mpa.errors import InputError
from mpa.method.adapter import _mlp
from mpa.method.diffusion import DiffusionConfig, MultiModeDenoiser
from mpa.policies import features as F
from mpa.policies.models import ImageBackbone, PolicyConfig

BASELINES = (
    "ad-mlp-cf",
    "ad-mlp-cf-anchored",
    "bc-safe",
    "bc-safe-anchored",
    "diffusion",
)  # as mpa.registry.BASELINES (tested)


@dataclass(frozen=True)
class DiffusionPlannerConfig:
    image_hw: tuple[int, int] = (48, 84)
    cameras: int = 6
    width: int = 64
    ego_dim: int = F.EGO_DIM
    horizon: int = F.HORIZON
    cond_dim: int = 128
    seed: int = 0
    diffusion: DiffusionConfig = field(default_factory=lambda: DiffusionConfig(modes=1, relax=0.0))

    def __post_init__(self) -> None:
        c.set_checked(self, "image_hw", c.check_ints(self.image_hw, "image_hw", 2, 1, c.MAX_IMAGE))
        c.check_int(self.cameras, "cameras", 1, c.MAX_CAMERAS)
        c.check_int(self.width, "width", 4, c.MAX_WIDTH, multiple=4)  # 4 attention heads
        c.check_int(self.ego_dim, "ego_dim", 1, c.MAX_DIM)
        c.check_int(self.horizon, "horizon", 1, c.MAX_HORIZON)
        c.check_int(self.cond_dim, "cond_dim", 1, c.MAX_DIM)
        c.check_int(self.seed, "seed", 0, c.MAX_SEED)
        DiffusionConfig.check_inside(self, self.horizon)


class DiffusionPlanner(nn.Module):
    """images (B, 6, H, W, 3) + ego features -> plan (B, 6, 2) by DDIM sampling."""

    kind = "diffusion-planner"
    uses_images = True

    def __init__(self, cfg: DiffusionPlannerConfig):
        super().__init__()
        self.cfg = cfg
        pc = PolicyConfig(name="ltf", image_hw=tuple(cfg.image_hw), cameras=cfg.cameras, width=cfg.width)
        self.backbone = ImageBackbone(pc)
        self.pool = nn.MultiheadAttention(cfg.width, 4, batch_first=True)
        self.pool_query = nn.Parameter(torch.randn(1, 1, cfg.width) * 0.02)
        self.ego_enc = _mlp([cfg.ego_dim, 128, 128])
        self.cond = _mlp([cfg.width + 128, 256, cfg.cond_dim])
        self.denoiser = MultiModeDenoiser(cfg.diffusion, cfg.cond_dim)
        self.register_buffer("ego_mean", torch.zeros(cfg.ego_dim))
        self.register_buffer("ego_std", torch.ones(cfg.ego_dim))
        self.register_buffer("plan_mean", torch.zeros(cfg.horizon, 2))
        self.register_buffer("plan_std", torch.ones(cfg.horizon, 2))
        self._calls = 0

    def set_normalizer(self, ego: np.ndarray, plans: np.ndarray) -> None:
        F.set_feature_normalizer(self.ego_mean, self.ego_std, ego)
        self.plan_mean.copy_(torch.as_tensor(plans.mean(0)))
        self.plan_std.copy_(torch.as_tensor(np.maximum(plans.std(0), 0.1)))

    def condition(self, images: torch.Tensor, ego: torch.Tensor) -> torch.Tensor:
        if images.ndim != 5 or tuple(images.shape[2:4]) != tuple(self.cfg.image_hw):
            raise InputError(f"images must be (B, {self.cfg.cameras}, {self.cfg.image_hw}, 3), got {images.shape}")
        tokens = self.backbone(images.permute(0, 1, 4, 2, 3).float() / 255.0 - 0.5)
        pooled, _ = self.pool(self.pool_query.expand(len(tokens), -1, -1), tokens, tokens)
        e = self.ego_enc((ego.float() - self.ego_mean) / self.ego_std)
        return self.cond(torch.cat([pooled[:, 0], e], -1))

    def losses(self, batch: dict) -> dict[str, torch.Tensor]:
        x0 = (batch["best"] - self.plan_mean) / self.plan_std
        loss, _ = self.denoiser.loss(x0, self.condition(batch["images"], batch["ego"]))
        return {"loss": loss, "denoise": loss.detach()}

    def for_seed(self, seed: int) -> DiffusionPlanner:
        """A copy sharing the weights, with this sampling seed and its own call count (one per world)."""
        import copy
        import dataclasses

        twin = copy.copy(self)
        twin.cfg = dataclasses.replace(self.cfg, seed=int(seed))
        twin._calls = 0
        return twin

    def predict_worlds(self, images: np.ndarray, ego: np.ndarray) -> np.ndarray:
        """One ``predict`` call per world (each a draw of its own, as B calls one after another)."""
        return np.concatenate([self.predict(images[i : i + 1], ego[i : i + 1]) for i in range(len(ego))])

    @torch.no_grad()
    def predict(self, images: np.ndarray, ego: np.ndarray) -> np.ndarray:
        """One DDIM sample per world; the noise is seeded by (config seed, call count), so an
        episode is reproducible from a fresh agent."""
        dev = self.ego_mean.device
        gen = torch.Generator(device=dev).manual_seed(self.cfg.seed * 1_000_003 + self._calls)
        self._calls += 1
        cond = self.condition(torch.as_tensor(images, device=dev), torch.as_tensor(ego, device=dev))
        x = self.denoiser.sample(cond, 1, gen)[:, 0]
        return (x * self.plan_std + self.plan_mean).cpu().numpy().astype(np.float64)
