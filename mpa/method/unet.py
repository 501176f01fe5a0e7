"""A conditional 1D U-Net over the waypoint sequence (diffusion_policy's ConditionalUnet1D
design): residual conv blocks whose features are modulated by FiLM (per-channel scale and bias)
from the condition vector and a sinusoidal diffusion-step embedding."""

from __future__ import annotations

import math

import torch
from torch import nn


class SinusoidalStepEmbedding(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device) / max(half - 1, 1))
        args = t.float()[:, None] * freqs[None]
        return torch.cat([args.sin(), args.cos()], -1)


def _conv_block(cin: int, cout: int, k: int = 3) -> nn.Sequential:
    return nn.Sequential(nn.Conv1d(cin, cout, k, padding=k // 2), nn.GroupNorm(min(8, cout), cout), nn.Mish())


class FiLMResidualBlock(nn.Module):
    """conv -> FiLM(cond) -> conv, plus a residual path."""

    def __init__(self, cin: int, cout: int, cond_dim: int):
        super().__init__()
        self.block1, self.block2 = _conv_block(cin, cout), _conv_block(cout, cout)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * cout))
        self.skip = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.block1(x)
        scale, bias = self.film(cond)[..., None].chunk(2, dim=1)
        h = self.block2(h * (1 + scale) + bias)
        return h + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """x (B, C_in, L) noisy sequence, t (B,) diffusion steps, cond (B, D) -> (B, C_out, L).

    One down / up level (the sequence is only 6 waypoints long); the condition vector is the
    concatenation of the step embedding and ``cond``."""

    def __init__(self, in_channels: int, out_channels: int, cond_dim: int, widths=(64, 128), step_dim: int = 64):
        super().__init__()
        self.step_embed = nn.Sequential(
            SinusoidalStepEmbedding(step_dim),
            nn.Linear(step_dim, 2 * step_dim),
            nn.Mish(),
            nn.Linear(2 * step_dim, step_dim),
        )
        c_dim = cond_dim + step_dim
        w0, w1 = widths
        self.down0 = FiLMResidualBlock(in_channels, w0, c_dim)
        self.pool = nn.Conv1d(w0, w0, 3, stride=2, padding=1)
        self.mid = nn.ModuleList([FiLMResidualBlock(w0, w1, c_dim), FiLMResidualBlock(w1, w1, c_dim)])
        self.up = nn.ConvTranspose1d(w1, w1, 4, stride=2, padding=1)
        self.up0 = FiLMResidualBlock(w1 + w0, w0, c_dim)
        self.out = nn.Sequential(_conv_block(w0, w0), nn.Conv1d(w0, out_channels, 1))

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        c = torch.cat([self.step_embed(t), cond], -1)
        h0 = self.down0(x, c)
        h = self.pool(h0)
        for block in self.mid:
            h = block(h, c)
        h = self.up(h)[..., : h0.shape[-1]]
        h = self.up0(torch.cat([h, h0], 1), c)
        return self.out(h)
