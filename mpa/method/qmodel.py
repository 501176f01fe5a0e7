"""The multi-principle Q model: Q_i(s, a) regresses the per-principle T-step discounted returns
(route, dist, collision, speed) of executing plan a in state s; Q = sum_i w_i Q_i.

State: a frozen image encoder, copied into this model and never updated, gives BEV tokens and
a predicted BEV raster (drivable, lanes, route, vehicles, pedestrians, ego): ``encoder="ltf"``
the camera backbone, BEV lift and BEV-semantics head of the trained LTF base policy,
``encoder="perception"`` the geometric BEV perception (``mpa.policies.perception``), whose
raster follows the road and the traffic where LTF's is one prior map. The ego history is
encoded by an MLP. Action: the candidate plan, plus the predicted raster looked up along it (at
its waypoints and midpoints, on and 1 m beside the path: a cost-map read-out, as in planners
that score trajectories on a learned BEV), encoded by an MLP, queries the BEV tokens by
attention. Four heads read [action query, attended scene, history]."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from mpa import checks as c
from mpa.method.adapter import _mlp
from mpa.policies import features as F
from mpa.policies.models import ImageBackbone, PolicyConfig
from mpa.policies.perception import BEVPerception, PerceptionConfig
from mpa.sim.rewards import PRINCIPLE_NAMES, Principle

ENCODERS = ("ltf", "perception")
# the Q model's settings a perception encoder shares (the Q model's name: the perception's)
PERCEPTION_FIELDS = {
    "image_hw": "image_hw",
    "token_dim": "width",
    "bev_grid": "bev_grid",
    "bev_size": "bev_size",
    "bev_res": "bev_res",
    "bev_channels": "bev_channels",
}


@dataclass(frozen=True)
class QConfig:
    encoder: str = "ltf"  # the frozen scene encoder: "ltf" (the base policy's) or "perception"
    image_hw: tuple[int, int] = (48, 84)
    token_dim: int = 64
    bev_grid: int = 8
    hidden: int = 128
    ego_dim: int = F.EGO_DIM
    horizon: int = F.HORIZON
    bev_size: int = 32  # the LTF raster: BEVRasterObserver(32, 1.5), ego at 3/4 height facing up
    bev_res: float = 1.5
    bev_channels: int = 6
    lookup_offsets: tuple[float, ...] = (-1.0, 0.0, 1.0)  # [m] beside the path

    def __post_init__(self) -> None:
        c.check_choice(self.encoder, "encoder", ENCODERS)
        c.set_checked(self, "image_hw", c.check_ints(self.image_hw, "image_hw", 2, 1, c.MAX_IMAGE))
        c.check_int(self.token_dim, "token_dim", 4, c.MAX_WIDTH, multiple=4)  # 4 attention heads
        c.check_int(self.bev_grid, "bev_grid", 1, c.MAX_GRID)
        c.check_int(self.hidden, "hidden", 4, c.MAX_WIDTH, multiple=4)
        c.check_int(self.ego_dim, "ego_dim", 1, c.MAX_DIM)
        c.check_int(self.horizon, "horizon", 1, c.MAX_HORIZON)
        c.check_int(self.bev_size, "bev_size", self.bev_grid, c.MAX_RASTER, multiple=self.bev_grid)
        c.check_float(self.bev_res, "bev_res", 0.0, 100.0, lo_open=True)
        c.check_int(self.bev_channels, "bev_channels", 1, c.MAX_CHANNELS)
        c.set_checked(self, "lookup_offsets", c.check_floats(self.lookup_offsets, "lookup_offsets", 16, -100.0, 100.0))

    def perception(self) -> PerceptionConfig:
        """The configuration of the perception encoder this Q model holds (``encoder="perception"``):
        the raster and token layout are the Q model's, the rest the perception's defaults."""
        return PerceptionConfig(**{theirs: getattr(self, ours) for ours, theirs in PERCEPTION_FIELDS.items()})

    @staticmethod
    def for_perception(p: PerceptionConfig, **more) -> QConfig:
        """The Q model's settings that hold a perception of settings ``p``."""
        return QConfig(
            encoder="perception", **{ours: getattr(p, theirs) for ours, theirs in PERCEPTION_FIELDS.items()}, **more
        )


class BEVEncoder(nn.Module):
    """LTF's camera backbone + learned BEV queries + lift + BEV head: images -> tokens
    (B, G*G, C) and BEV logits (B, 6, S, S)."""

    PARTS = ("backbone", "bev_queries", "lift", "bev_head")

    def __init__(self, cfg: QConfig):
        super().__init__()
        pc = PolicyConfig(name="ltf", image_hw=tuple(cfg.image_hw), width=cfg.token_dim, bev_grid=cfg.bev_grid)
        c = cfg.token_dim
        self.grid = cfg.bev_grid
        self.backbone = ImageBackbone(pc)
        self.bev_queries = nn.Parameter(torch.zeros(cfg.bev_grid**2, c))
        self.lift = nn.TransformerDecoder(nn.TransformerDecoderLayer(c, 4, 2 * c, dropout=0.0, batch_first=True), 2)
        self.bev_head = nn.Sequential(
            nn.Conv2d(c, c, 3, 1, 1),
            nn.GELU(),
            nn.Upsample(scale_factor=cfg.bev_size // cfg.bev_grid, mode="bilinear"),
            nn.Conv2d(c, cfg.bev_channels, 3, 1, 1),
        )

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = images.permute(0, 1, 4, 2, 3).float() / 255.0 - 0.5
        tokens = self.backbone(x)
        bev = self.lift(self.bev_queries[None].expand(len(tokens), -1, -1), tokens)
        bev_map = bev.transpose(1, 2).reshape(len(bev), -1, self.grid, self.grid)
        return bev, self.bev_head(bev_map)

    def load_from_policy(self, policy) -> None:
        own = {k: v for k, v in policy.state_dict().items() if k.split(".")[0] in self.PARTS}
        self.load_state_dict(own)


class QModel(nn.Module):
    kind = "value"

    def __init__(self, cfg: QConfig):
        super().__init__()
        self.cfg = cfg
        h = cfg.hidden
        self.encoder = BEVEncoder(cfg) if cfg.encoder == "ltf" else BEVPerception(cfg.perception())
        self.encoder.requires_grad_(False)
        self.token_proj = nn.Linear(cfg.token_dim, h)
        self.token_pos = nn.Parameter(torch.randn(cfg.bev_grid**2, h) * 0.02)
        self.history = _mlp([cfg.ego_dim, h, h])
        lookups = 2 * cfg.horizon * len(cfg.lookup_offsets) * cfg.bev_channels
        self.action = _mlp([2 * cfg.horizon + 2 * (cfg.horizon - 1) + lookups, h, h])
        self.attn = nn.MultiheadAttention(h, 4, batch_first=True)
        self.heads = nn.ModuleList([_mlp([3 * h, h, 1]) for _ in PRINCIPLE_NAMES])
        self.register_buffer("ego_mean", torch.zeros(cfg.ego_dim))
        self.register_buffer("ego_std", torch.ones(cfg.ego_dim))
        self.register_buffer("plan_scale", torch.ones(cfg.horizon, 2))
        self.register_buffer("ret_mean", torch.zeros(len(PRINCIPLE_NAMES)))
        self.register_buffer("ret_std", torch.ones(len(PRINCIPLE_NAMES)))

    def train(self, mode: bool = True):
        super().train(mode)
        self.encoder.eval()  # frozen: never in training mode
        return self

    def set_normalizer(self, ego: np.ndarray, plans: np.ndarray, returns: np.ndarray) -> None:
        F.set_feature_normalizer(self.ego_mean, self.ego_std, ego)
        self.plan_scale.copy_(torch.as_tensor(np.maximum(np.abs(plans).mean(0), 0.5)))
        self.ret_mean.copy_(torch.as_tensor(returns.mean(0)))
        self.ret_std.copy_(torch.as_tensor(np.maximum(returns.std(0), 1e-3)))

    @torch.no_grad()
    def scene(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Frozen encoding of (B, 6, H, W, 3) uint8 images: tokens (B, T, C) and the predicted
        BEV raster as probabilities (B, 6, S, S)."""
        # one world at a time: a world's encoding must not depend on the batch (the BEV lift's
        # attention and the BEV head's convolutions differ in the last bits between 1 and B)
        parts = [self.encoder(images[i : i + 1]) for i in range(len(images))]
        tokens, logits = torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])
        return tokens, torch.sigmoid(logits)

    def lookup(self, bev: torch.Tensor, plans: torch.Tensor) -> torch.Tensor:
        """The raster (B, C, S, S) read bilinearly along plans (B, K, H, 2) -> (B, K, 2H*O*C)."""
        cfg = self.cfg
        b, k, h = plans.shape[:3]
        plans = plans.float()
        pts = torch.cat([torch.zeros_like(plans[:, :, :1]), plans], 2)
        pts = torch.stack([(pts[:, :, 1:] + pts[:, :, :-1]) / 2, pts[:, :, 1:]], 3).flatten(2, 3)  # (B, K, 2H, 2)
        offs = torch.as_tensor(cfg.lookup_offsets, dtype=pts.dtype, device=pts.device)
        pts = pts[:, :, :, None].repeat(1, 1, 1, len(offs), 1)
        pts[..., 1] = pts[..., 1] + offs
        n, res = cfg.bev_size, cfg.bev_res
        col = n / 2 - pts[..., 1] / res  # pixel-edge coordinates: left is +y, the ego at 3/4 height
        row = 0.75 * n - pts[..., 0] / res
        grid = torch.stack([col / n * 2 - 1, row / n * 2 - 1], -1).view(b, -1, 1, 2)
        val = torch.nn.functional.grid_sample(bev.float(), grid, align_corners=False, padding_mode="zeros")
        return val.view(b, cfg.bev_channels, k, -1).permute(0, 2, 3, 1).flatten(2)

    def _normalized(self, tokens, bev, ego, plans, rowwise: bool = False) -> torch.Tensor:
        """tokens (B, T, C), bev (B, 6, S, S), ego (B, D), plans (B, K, H, 2) -> normalized Q (B, K, 4)."""
        b, k = plans.shape[:2]
        p = plans.float() / self.plan_scale
        steps = torch.diff(torch.cat([torch.zeros_like(p[:, :, :1]), p], 2), dim=2)[:, :, 1:]
        q = self.action(torch.cat([p.flatten(2), steps.flatten(2), self.lookup(bev, plans)], -1))  # (B, K, h)
        e = (ego.float() - self.ego_mean) / self.ego_std
        # inference: one world at a time, so a world's Q does not depend on the batch (BLAS rows)
        hist = torch.cat([self.history(e[i : i + 1]) for i in range(b)]) if rowwise else self.history(e)
        hist = hist[:, None].expand(-1, k, -1)
        mem = self.token_proj(tokens) + self.token_pos
        att, _ = self.attn(q + hist, mem, mem)
        z = torch.cat([q, att, hist], -1)
        if rowwise:  # the heads' last layer has one output: BLAS's matrix-vector kernel, not batch-invariant
            return torch.cat([torch.cat([head(z[i : i + 1]) for head in self.heads], -1) for i in range(b)])
        return torch.cat([head(z) for head in self.heads], -1)

    def forward(self, tokens, bev, ego, plans) -> torch.Tensor:
        """Per-principle Q in return units, (B, K, 4)."""
        return self._normalized(tokens, bev, ego, plans, rowwise=True) * self.ret_std + self.ret_mean

    def losses(self, batch: dict) -> dict[str, torch.Tensor]:
        """Squared errors of the normalized returns, per principle, colliding transitions weighed
        up on the collision head. A batch of states (``plan`` (S, K, H, 2) with ``mask`` (S, K):
        every candidate of each state) adds ``within_state_weight`` times the error of each
        candidate's difference from its state's mean (``grouped_losses``)."""
        if batch["plan"].dim() == 4:
            return self.grouped_losses(batch)
        pred = self._normalized(batch["tokens"], batch["bev"], batch["ego"], batch["plan"][:, None])[:, 0]
        target = (batch["returns"] - self.ret_mean) / self.ret_std
        err = (pred - target) ** 2
        if "collision_weight" in batch:  # collisions are rare (a few % of transitions): weigh them up
            c = int(Principle.COLLISION)
            w = 1.0 + batch["collision_weight"] * (batch["returns"][:, c] < 0).float()
            err = torch.cat([err[:, :c], err[:, c : c + 1] * w[:, None] / w.mean(), err[:, c + 1 :]], 1)
        per = err.mean(0)
        out = {"loss": per.sum()}
        out.update({f"q_{name}": per[i].detach() for i, name in enumerate(PRINCIPLE_NAMES)})
        return out

    def grouped_losses(self, batch: dict) -> dict[str, torch.Tensor]:
        """The losses of a batch of states: ``plan`` (S, K, H, 2), ``returns`` (S, K, 4), ``mask``
        (S, K) true where a candidate is there. The pointwise term equals ``losses`` on the same
        transitions one by one. The within-state term compares each candidate's value minus its
        state's mean, predicted and true: the only part a selection within a state uses. A
        pointwise error spends the model on what differs between states; where no candidate
        collides, this term asks for equal collision values, where some do, for their gap."""
        mask = batch["mask"].float()
        pred = self._normalized(batch["tokens"], batch["bev"], batch["ego"], batch["plan"])  # (S, K, 4)
        target = (batch["returns"] - self.ret_mean) / self.ret_std
        target = torch.where(mask[..., None] > 0, target, torch.zeros_like(target))  # padding: finite
        n = mask.sum()
        w = mask[..., None].repeat(1, 1, len(PRINCIPLE_NAMES))
        if "collision_weight" in batch:  # as in ``losses``: colliding transitions weighed up
            c = int(Principle.COLLISION)
            wc = mask * (1.0 + batch["collision_weight"] * (batch["returns"][..., c] < 0).float())
            w[..., c] = wc * n / wc.sum()
        per = (((pred - target) ** 2) * w).sum((0, 1)) / n
        count = mask.sum(1, keepdim=True).clamp(min=1.0)[..., None]  # (S, 1, 1)

        def centred(x):
            return x - (x * mask[..., None]).sum(1, keepdim=True) / count

        within = (((centred(pred) - centred(target)) ** 2) * mask[..., None]).sum((0, 1)) / n
        weight = batch.get("within_state_weight", torch.tensor(0.0))
        out = {"loss": per.sum() + weight * within.sum(), "within_state": within.sum().detach()}
        out.update({f"q_{name}": per[i].detach() for i, name in enumerate(PRINCIPLE_NAMES)})
        return out
