"""A multi-mode diffusion head over waypoint sequences.

The U-Net predicts N noise fields at once, one per mode; training uses the min-over-modes
denoising loss (only the mode closest to the sample learns it - winner takes all, with an
optional small relaxation so no mode starves); sampling follows each mode's own prediction from
its own noise. Schedulers come from diffusers and are used only through ``set_timesteps`` /
``step`` / ``add_noise``, so DDPM and DDIM swap by configuration.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from mpa import checks as c
from mpa.errors import InputError
from mpa.method.unet import ConditionalUnet1D

SCHEDULERS = ("ddpm", "ddim")
BETA_SCHEDULES = ("linear", "scaled_linear", "squaredcos_cap_v2")  # what both schedulers support


@dataclass(frozen=True)
class DiffusionConfig:
    modes: int = 4
    horizon: int = 6
    train_steps: int = 100
    inference_steps: int = 10
    scheduler: str = "ddim"  # used for sampling; training noise comes from the same beta schedule
    beta_schedule: str = "squaredcos_cap_v2"
    widths: tuple[int, int] = (48, 96)
    relax: float = 0.02  # weight of the mean-over-modes term added to the min (0: pure winner-takes-all)

    @staticmethod
    def check_inside(owner: object, horizon: int) -> None:
        """``owner.diffusion`` is a DiffusionConfig over the owner's plan ``horizon``."""
        c.check_nested(owner, "diffusion", DiffusionConfig)
        if owner.diffusion.horizon != horizon:
            got = owner.diffusion.horizon
            raise c.ConfigError("diffusion.horizon", f"must equal horizon ({horizon}), got {got}")

    def __post_init__(self) -> None:
        if self.scheduler not in SCHEDULERS:  # the message the CLI options have always given
            raise c.ConfigError("scheduler", f"unknown scheduler {self.scheduler!r}; known: {', '.join(SCHEDULERS)}")
        c.check_int(self.modes, "modes", 1, c.MAX_MODES)
        c.check_int(self.horizon, "horizon", 1, c.MAX_HORIZON)
        c.check_int(self.train_steps, "train_steps", 1, c.MAX_DIFFUSION_STEPS)
        c.check_int(self.inference_steps, "inference_steps", 1, self.train_steps)
        c.check_choice(self.beta_schedule, "beta_schedule", BETA_SCHEDULES)
        widths = c.check_ints(self.widths, "widths", 2, 1, c.MAX_WIDTH)
        for i, w in enumerate(widths):  # GroupNorm(min(8, w), w) needs 8 | w above 8
            if w > 8 and w % 8:
                raise c.ConfigError(f"widths[{i}]", f"must be at most 8 or a multiple of 8, got {w}")
        c.set_checked(self, "widths", widths)
        c.check_float(self.relax, "relax", 0.0, 10.0)


def make_scheduler(kind: str, cfg: DiffusionConfig):
    from diffusers import DDIMScheduler, DDPMScheduler

    common = dict(num_train_timesteps=cfg.train_steps, beta_schedule=cfg.beta_schedule, clip_sample=False)
    if kind == "ddpm":
        return DDPMScheduler(**common, variance_type="fixed_small")
    if kind == "ddim":
        return DDIMScheduler(**common, set_alpha_to_one=True)
    raise InputError(f"unknown scheduler {kind!r}; known: {', '.join(SCHEDULERS)}")


def min_over_modes_loss(pred: torch.Tensor, target: torch.Tensor, relax: float = 0.0):
    """pred (B, N, L, 2), target (B, L, 2) -> (scalar loss, (B,) index of the closest mode)."""
    err = ((pred - target[:, None]) ** 2).mean((2, 3))  # (B, N)
    best, idx = err.min(1)
    loss = best.mean()
    if relax > 0 and pred.shape[1] > 1:
        loss = loss + relax * err.mean()
    return loss, idx


class MultiModeDenoiser(nn.Module):
    def __init__(self, cfg: DiffusionConfig, cond_dim: int):
        super().__init__()
        self.cfg = cfg
        self.net = ConditionalUnet1D(2, 2 * cfg.modes, cond_dim, widths=tuple(cfg.widths))
        self.train_scheduler = make_scheduler("ddpm", cfg)

    def predict_noise(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """x (B, L, 2), t (B,), cond (B, D) -> (B, N, L, 2)."""
        out = self.net(x.transpose(1, 2), t, cond)  # (B, 2N, L)
        b, _, length = out.shape
        return out.view(b, self.cfg.modes, 2, length).transpose(2, 3)

    def loss(self, x0: torch.Tensor, cond: torch.Tensor, generator: torch.Generator | None = None):
        noise = torch.randn(x0.shape, generator=generator, device=x0.device)
        t = torch.randint(0, self.cfg.train_steps, (len(x0),), generator=generator, device=x0.device)
        xt = self.train_scheduler.add_noise(x0, noise, t)
        return min_over_modes_loss(self.predict_noise(xt, t, cond), noise, self.cfg.relax)

    @torch.no_grad()
    def sample(
        self,
        cond: torch.Tensor,
        draws: int,
        generator: torch.Generator | None = None,
        guidance=None,
        guidance_scale: float = 0.0,
        scheduler: str | None = None,
        inference_steps: int | None = None,
    ) -> torch.Tensor:
        """cond (B, D) -> (B, draws * N, L, 2): every mode denoised from ``draws`` noises.

        ``scheduler`` / ``inference_steps`` override the config's sampling settings (DDPM and
        DDIM swap here, the trained model is the same).

        All B * draws * N chains run as one batch; chain j of mode n follows output n.
        ``generator``: one generator, or a list of B (one per world): each world's noise is then
        drawn from its own stream, exactly as a batch of that world alone draws it.
        ``guidance`` (chains' predicted clean samples (C, L, 2) -> (C,) scores, differentiable)
        steers sampling up the score's gradient (classifier guidance: the predicted noise is
        shifted by -scale * sqrt(1 - alpha_bar_t) * the score's gradient in x_t, normalized to unit
        RMS per chain)."""
        n = self.cfg.modes
        b = len(cond)
        chains = b * draws * n
        sched = make_scheduler(scheduler or self.cfg.scheduler, self.cfg)
        sched.set_timesteps(inference_steps or self.cfg.inference_steps)
        from diffusers import DDIMScheduler

        per_world = isinstance(generator, (list, tuple))
        if per_world and len(generator) != b:
            raise ValueError(f"{len(generator)} generators for {b} worlds")
        shape = (draws * n, self.cfg.horizon, 2)
        x = (
            torch.cat([torch.randn(shape, generator=g, device=cond.device) for g in generator])
            if per_world
            else torch.randn((chains, self.cfg.horizon, 2), generator=generator, device=cond.device)
        )
        # a scheduler that draws noise in its step (DDPM) steps each world with its own stream
        stochastic = per_world and b > 1 and not isinstance(sched, DDIMScheduler)
        world_rows = draws * n
        c = cond.repeat_interleave(draws * n, 0)
        mode = torch.arange(n, device=cond.device).repeat(b * draws)
        rows = torch.arange(chains, device=cond.device)
        guided = guidance is not None and guidance_scale != 0.0
        for t in sched.timesteps:
            tt = t.expand(chains).to(cond.device)
            if guided:
                with torch.enable_grad():
                    xg = x.detach().requires_grad_(True)
                    eps = self.predict_noise(xg, tt, c)[rows, mode]
                    a_bar = sched.alphas_cumprod[int(t)].to(x.device)
                    x0 = (xg - (1 - a_bar).sqrt() * eps) / a_bar.sqrt()
                    grad = torch.autograd.grad(guidance(x0).sum(), xg)[0]
                # normalized per chain (unit RMS): the raw gradient through x0 = (x - ...) / sqrt(alpha_bar)
                # explodes at high noise, so the scale is in units of the noise itself
                grad = grad / (grad.pow(2).mean((1, 2), keepdim=True).sqrt() + 1e-8)
                eps = eps.detach() - guidance_scale * (1 - a_bar).sqrt() * grad
            else:
                eps = self.predict_noise(x, tt, c)[rows, mode]
            if stochastic:  # a few elementwise ops per world
                x = torch.cat(
                    [
                        sched.step(eps[i : i + world_rows], t, x[i : i + world_rows], generator=g).prev_sample
                        for i, g in zip(range(0, chains, world_rows), generator)
                    ]
                )
            else:  # deterministic steps (DDIM) or one world: one call
                x = sched.step(eps, t, x, generator=generator[0] if per_world else generator).prev_sample
        return x.view(b, draws * n, self.cfg.horizon, 2)
