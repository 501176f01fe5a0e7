"""The policy adapter: a diffusion model of the residual delta-a = a* - a_base (6 x 2), with N
modes, conditioned on the base policy's scene encoding, the ego history and the base plan."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from mpa import checks as c
from mpa.method.diffusion import DiffusionConfig, MultiModeDenoiser
from mpa.policies import features as F
from mpa.policies.models import POLICY_NAMES


@dataclass(frozen=True)
class AdapterConfig:
    base: str = "ltf"
    latent_dim: int = 128
    ego_dim: int = F.EGO_DIM
    horizon: int = F.HORIZON
    cond_dim: int = 128
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)

    def __post_init__(self) -> None:
        c.check_choice(self.base, "base", POLICY_NAMES)
        c.check_int(self.latent_dim, "latent_dim", 1, c.MAX_DIM)
        c.check_int(self.ego_dim, "ego_dim", 1, c.MAX_DIM)
        c.check_int(self.horizon, "horizon", 1, c.MAX_HORIZON)
        c.check_int(self.cond_dim, "cond_dim", 1, c.MAX_DIM)
        DiffusionConfig.check_inside(self, self.horizon)


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), nn.Mish()]
    return nn.Sequential(*layers[:-1])


class ResidualAdapter(nn.Module):
    kind = "adapter"

    def __init__(self, cfg: AdapterConfig):
        super().__init__()
        self.cfg = cfg
        self.cond = _mlp([cfg.latent_dim + cfg.ego_dim + 2 * cfg.horizon, 256, cfg.cond_dim])
        self.denoiser = MultiModeDenoiser(cfg.diffusion, cfg.cond_dim)
        # normalizers (set from the training data, saved with the weights)
        self.register_buffer("ego_mean", torch.zeros(cfg.ego_dim))
        self.register_buffer("ego_std", torch.ones(cfg.ego_dim))
        self.register_buffer("plan_scale", torch.ones(cfg.horizon, 2))
        self.register_buffer("res_mean", torch.zeros(cfg.horizon, 2))
        self.register_buffer("res_std", torch.ones(cfg.horizon, 2))

    def set_normalizer(self, ego: np.ndarray, base_plan: np.ndarray, residual: np.ndarray) -> None:
        F.set_feature_normalizer(self.ego_mean, self.ego_std, ego)
        self.plan_scale.copy_(torch.as_tensor(np.maximum(np.abs(base_plan).mean(0), 0.5)))
        self.res_mean.copy_(torch.as_tensor(residual.mean(0)))
        self.res_std.copy_(torch.as_tensor(np.maximum(residual.std(0), 0.05)))

    def condition(self, latent: torch.Tensor, ego: torch.Tensor, base_plan: torch.Tensor) -> torch.Tensor:
        e = (ego - self.ego_mean) / self.ego_std
        p = (base_plan / self.plan_scale).flatten(1)
        return self.cond(torch.cat([latent, e, p], -1))

    def losses(self, batch: dict) -> dict[str, torch.Tensor]:
        residual = (batch["best"] - batch["base_plan"] - self.res_mean) / self.res_std
        cond = self.condition(batch["latent"], batch["ego"], batch["base_plan"])
        loss, idx = self.denoiser.loss(residual, cond)
        return {"loss": loss, "denoise": loss.detach()}

    @torch.no_grad()
    def sample(
        self,
        latent: torch.Tensor,
        ego: torch.Tensor,
        base_plan: torch.Tensor,
        k: int,
        generator=None,
        plan_score=None,
        guidance_scale: float = 0.0,
        scheduler: str | None = None,
        inference_steps: int | None = None,
    ) -> torch.Tensor:
        """(B, K, 6, 2) candidate plans = base plan + sampled residuals (ceil(K / N) noise draws
        of every mode; the first K are kept). ``generator``: one, or one per world (B).
        ``plan_score`` (plans (C, 6, 2) -> (C,)) turns on
        gradient guidance during sampling (batch size 1)."""
        n = self.cfg.diffusion.modes
        draws = -(-k // n)
        # one world at a time: a world's condition must not depend on the batch (BLAS rows)
        cond = torch.cat(
            [
                self.condition(latent[i : i + 1], ego[i : i + 1].float(), base_plan[i : i + 1].float())
                for i in range(len(latent))
            ]
        )
        base = base_plan[:, None].float()
        guidance = None
        if plan_score is not None:
            if len(base_plan) != 1:
                raise ValueError("gradient guidance samples for one state at a time")

            def guidance(x0):
                return plan_score(base[0] + x0 * self.res_std + self.res_mean)

        res = self.denoiser.sample(cond, draws, generator, guidance, guidance_scale, scheduler, inference_steps)[:, :k]
        return base + res * self.res_std + self.res_mean
