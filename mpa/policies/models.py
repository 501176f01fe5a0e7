"""Three base policies behind one interface (torch).

``ad-mlp``: ego status and history only (AD-MLP). ``ltf``: a camera backbone whose tokens are
lifted into a BEV latent by learned BEV queries, with an auxiliary BEV-semantics head, and a
waypoint head (in the spirit of Latent TransFuser). ``vad``: query-based: agent and map queries
decode the image tokens (auxiliary detection / map losses, matched by the Hungarian method) and
a planning query attends to them (in the spirit of VAD). Normalizers live in the policy; every
policy exposes ``encode`` (its scene encoding, for the adapter) and ``predict``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from mpa import checks as c
from mpa.errors import InputError
from mpa.policies import features as F
from mpa.weights import load_checkpoint, read_checkpoint_config, save_checkpoint

POLICY_NAMES = ("ad-mlp", "ltf", "vad")


@dataclass(frozen=True)
class PolicyConfig:
    name: str
    image_hw: tuple[int, int] = (48, 84)
    cameras: int = 6
    ego_dim: int = F.EGO_DIM
    horizon: int = F.HORIZON
    width: int = 64
    latent_dim: int = 128
    bev_grid: int = 8
    bev_channels: int = 6
    bev_size: int = 32
    queries: int = 8

    def __post_init__(self) -> None:
        if self.name not in POLICY_NAMES:  # the message the CLI has always given
            raise c.ConfigError("name", f"unknown policy {self.name!r}; known: {', '.join(POLICY_NAMES)}")
        c.set_checked(self, "image_hw", c.check_ints(self.image_hw, "image_hw", 2, 1, c.MAX_IMAGE))
        c.check_int(self.cameras, "cameras", 1, c.MAX_CAMERAS)
        c.check_int(self.ego_dim, "ego_dim", 1, c.MAX_DIM)
        c.check_int(self.horizon, "horizon", 1, c.MAX_HORIZON)
        c.check_int(self.width, "width", 4, c.MAX_WIDTH, multiple=4)  # 4 attention heads
        c.check_int(self.latent_dim, "latent_dim", 1, c.MAX_DIM)
        c.check_int(self.bev_grid, "bev_grid", 1, c.MAX_GRID)
        c.check_int(self.bev_channels, "bev_channels", 1, c.MAX_CHANNELS)
        c.check_int(self.bev_size, "bev_size", self.bev_grid, c.MAX_RASTER, multiple=self.bev_grid)
        c.check_int(self.queries, "queries", 1, c.MAX_QUERIES)

    @staticmethod
    def from_json(path: Path) -> PolicyConfig:
        """The validated config of a policy checkpoint's config.json; a FormatError naming the
        file and field otherwise."""
        return read_checkpoint_config(Path(path), "policy", PolicyConfig, F.check_config_features)


class BasePolicy(nn.Module):
    uses_images = True

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.cfg = cfg
        self.register_buffer("ego_mean", torch.zeros(cfg.ego_dim))
        self.register_buffer("ego_std", torch.ones(cfg.ego_dim))
        self.register_buffer("wp_scale", torch.ones(cfg.horizon, 2))

    def set_normalizer(self, ego: np.ndarray, target: np.ndarray) -> None:
        F.set_feature_normalizer(self.ego_mean, self.ego_std, ego)
        self.wp_scale.copy_(torch.as_tensor(np.maximum(np.abs(target).mean(0), 0.5)))

    def _ego(self, ego: torch.Tensor) -> torch.Tensor:
        return (ego - self.ego_mean) / self.ego_std

    def _images(self, images: torch.Tensor) -> torch.Tensor:
        if images.ndim != 5:
            raise InputError(f"images must be (B, cameras, H, W, 3), got {tuple(images.shape)}")
        b, c, h, w, _ = images.shape
        if (h, w) != tuple(self.cfg.image_hw) or c != self.cfg.cameras:
            want = ", ".join(map(str, (self.cfg.cameras, *self.cfg.image_hw, 3)))
            raise InputError(f"images must be (B, {want}), got {tuple(images.shape)}")
        return images.permute(0, 1, 4, 2, 3).float() / 255.0 - 0.5

    def forward(self, images: torch.Tensor, ego: torch.Tensor) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def for_seed(self, seed: int) -> BasePolicy:
        """The policy for an episode with this seed: itself (only a policy with randomness of its
        own returns a seeded copy sharing the weights)."""
        return self

    def forward_worlds(self, images: torch.Tensor, ego: torch.Tensor) -> dict[str, torch.Tensor]:
        """``forward`` for the B worlds of a batched episode, each world's outputs bit-identical to
        its own ``forward``: one world at a time. BLAS computes one row with another kernel than
        many (the small MLPs), and the attention kernels' blocking depends on the batch (the Q
        model's BEV lift differs in the last bits between one world and three), so no part of a
        world's forward pass is batched with other worlds'."""
        outs = [self.forward(images[i : i + 1], ego[i : i + 1]) for i in range(len(ego))]
        return {k: torch.cat([o[k] for o in outs]) for k in outs[0]}

    @torch.no_grad()
    def predict_worlds(self, images: np.ndarray, ego: np.ndarray) -> np.ndarray:
        """``predict`` for B worlds through ``forward_worlds`` (each world as alone)."""
        if ego.ndim != 2 or ego.shape[1] != self.cfg.ego_dim:
            raise InputError(f"ego features must be (B, {self.cfg.ego_dim}), got {ego.shape}")
        dev = self.ego_mean.device
        images = torch.as_tensor(images, device=dev)
        out = self.forward_worlds(images, torch.as_tensor(ego, device=dev, dtype=torch.float32))
        return out["waypoints"].cpu().numpy().astype(np.float64)

    def encode(self, images: torch.Tensor, ego: torch.Tensor) -> torch.Tensor:
        return self.forward(images, ego)["latent"]

    def aux_losses(self, out: dict, batch: dict) -> dict[str, torch.Tensor]:
        return {}

    def losses(self, batch: dict) -> dict[str, torch.Tensor]:
        out = self.forward(batch["images"], batch["ego"])
        losses = {"l2": ((out["waypoints"] - batch["target"]) ** 2).sum(-1).mean()}
        losses.update(self.aux_losses(out, batch))
        return losses

    @torch.no_grad()
    def predict(self, images: np.ndarray, ego: np.ndarray) -> np.ndarray:
        """(B, 6, H, W, 3) uint8 images and (B, EGO_DIM) features -> (B, 6, 2) waypoints."""
        if ego.ndim != 2 or ego.shape[1] != self.cfg.ego_dim:
            raise InputError(f"ego features must be (B, {self.cfg.ego_dim}), got {ego.shape}")
        dev = self.ego_mean.device
        out = self.forward(torch.as_tensor(images, device=dev), torch.as_tensor(ego, device=dev, dtype=torch.float32))
        return out["waypoints"].cpu().numpy().astype(np.float64)

    def _decode_waypoints(self, z: torch.Tensor) -> torch.Tensor:
        return self.head(z).view(-1, self.cfg.horizon, 2) * self.wp_scale


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), nn.GELU()]
    return nn.Sequential(*layers[:-1])


class ADMLP(BasePolicy):
    uses_images = False

    def __init__(self, cfg: PolicyConfig):
        super().__init__(cfg)
        self.body = _mlp([cfg.ego_dim, 256, 256, cfg.latent_dim])
        self.head = _mlp([cfg.latent_dim, 128, cfg.horizon * 2])

    def forward(self, images, ego):
        z = torch.nn.functional.gelu(self.body(self._ego(ego)))
        return {"waypoints": self._decode_waypoints(z), "latent": z}


class ImageBackbone(nn.Module):
    """A small shared CNN per camera -> tokens (B, cameras * h * w, width) + embeddings."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        c = cfg.width
        self.net = nn.Sequential(
            nn.Conv2d(3, 32, 5, 2, 2),
            nn.GELU(),
            nn.Conv2d(32, 48, 3, 2, 1),
            nn.GELU(),
            nn.Conv2d(48, c, 3, 2, 1),
            nn.GELU(),
            nn.Conv2d(c, c, 3, 2, 1),
            nn.GELU(),
        )
        h, w = cfg.image_hw
        for _ in range(4):
            h, w = (h + 1) // 2, (w + 1) // 2
        self.tokens_per_cam = h * w
        self.cam_embed = nn.Parameter(torch.randn(cfg.cameras, 1, c) * 0.02)
        self.pos_embed = nn.Parameter(torch.randn(1, h * w, c) * 0.02)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        b, n = images.shape[:2]
        f = self.net(images.flatten(0, 1))  # (B*N, C, h, w)
        f = f.flatten(2).transpose(1, 2).view(b, n, -1, f.shape[1]) + self.pos_embed[None] + self.cam_embed[None]
        return f.flatten(1, 2)


class LTF(BasePolicy):
    def __init__(self, cfg: PolicyConfig):
        super().__init__(cfg)
        c = cfg.width
        self.backbone = ImageBackbone(cfg)
        self.bev_queries = nn.Parameter(torch.randn(cfg.bev_grid**2, c) * 0.02)
        self.lift = nn.TransformerDecoder(nn.TransformerDecoderLayer(c, 4, 2 * c, dropout=0.0, batch_first=True), 2)
        scale = cfg.bev_size // cfg.bev_grid
        self.bev_head = nn.Sequential(
            nn.Conv2d(c, c, 3, 1, 1),
            nn.GELU(),
            nn.Upsample(scale_factor=scale, mode="bilinear"),
            nn.Conv2d(c, cfg.bev_channels, 3, 1, 1),
        )
        self.ego_enc = _mlp([cfg.ego_dim, 128, c])
        self.fuse = _mlp([2 * c, cfg.latent_dim])
        self.head = _mlp([cfg.latent_dim, 128, cfg.horizon * 2])

    def forward(self, images, ego):
        tokens = self.backbone(self._images(images))
        q = self.bev_queries[None].expand(len(tokens), -1, -1)
        bev = self.lift(q, tokens)  # (B, G*G, C)
        g = self.cfg.bev_grid
        bev_map = bev.transpose(1, 2).reshape(len(bev), -1, g, g)
        z = torch.nn.functional.gelu(self.fuse(torch.cat([bev.mean(1), self.ego_enc(self._ego(ego))], -1)))
        return {"waypoints": self._decode_waypoints(z), "latent": z, "bev_logits": self.bev_head(bev_map)}

    def aux_losses(self, out, batch):
        # the raster's rows run far -> near with the ego at 3/4 height; same layout here
        return {"bev": nn.functional.binary_cross_entropy_with_logits(out["bev_logits"], batch["bev"].float())}


class VAD(BasePolicy):
    def __init__(self, cfg: PolicyConfig):
        super().__init__(cfg)
        c = cfg.width
        self.backbone = ImageBackbone(cfg)
        self.agent_q = nn.Parameter(torch.randn(cfg.queries, c) * 0.02)
        self.map_q = nn.Parameter(torch.randn(cfg.queries, c) * 0.02)
        self.decoder = nn.TransformerDecoder(nn.TransformerDecoderLayer(c, 4, 2 * c, dropout=0.0, batch_first=True), 2)
        self.agent_head = _mlp([c, c, 7])
        self.map_head = _mlp([c, c, F.LANE_POINTS * 2])
        self.ego_enc = _mlp([cfg.ego_dim, 128, c])
        self.plan_attn = nn.MultiheadAttention(c, 4, batch_first=True)
        self.fuse = _mlp([2 * c, cfg.latent_dim])
        self.head = _mlp([cfg.latent_dim, 128, cfg.horizon * 2])

    def forward(self, images, ego):
        tokens = self.backbone(self._images(images))
        b = len(tokens)
        q = torch.cat([self.agent_q, self.map_q])[None].expand(b, -1, -1)
        dec = self.decoder(q, tokens)
        n = self.cfg.queries
        agents, lanes = dec[:, :n], dec[:, n:]
        e = self.ego_enc(self._ego(ego))[:, None]
        plan, _ = self.plan_attn(e, dec, dec)
        z = torch.nn.functional.gelu(self.fuse(torch.cat([plan[:, 0], e[:, 0]], -1)))
        return {
            "waypoints": self._decode_waypoints(z),
            "latent": z,
            "agents": self.agent_head(agents) * torch.tensor([20.0, 20.0, 1, 1, 4.5, 1.9, 1.0]),
            "lanes": self.map_head(lanes).view(b, n, F.LANE_POINTS, 2) * 20.0,
        }

    def aux_losses(self, out, batch):
        from scipy.optimize import linear_sum_assignment

        pa, ga = out["agents"], batch["agents"]
        pl, gl = out["lanes"], batch["lanes"]
        det, mp, ex = [], [], []
        for i in range(len(pa)):  # per-sample Hungarian matching (DETR-style), tiny sets
            exist = ga[i, :, 6] > 0.5
            target_exist = torch.zeros(len(pa[i]))
            if exist.any():
                cost = torch.cdist(pa[i, :, :2].detach(), ga[i, exist, :2])
                r, c = linear_sum_assignment(cost.numpy())
                det.append(nn.functional.l1_loss(pa[i, r, :6] / 5.0, ga[i, exist][c, :6] / 5.0))
                target_exist[r] = 1.0
            ex.append(nn.functional.binary_cross_entropy_with_logits(pa[i, :, 6], target_exist))
            cost = torch.cdist(pl[i].detach().flatten(1), gl[i].flatten(1))
            r, c = linear_sum_assignment(cost.numpy())
            mp.append(nn.functional.l1_loss(pl[i, r] / 10.0, gl[i, c] / 10.0))
        zero = torch.zeros(())
        return {
            "det": torch.stack(det).mean() if det else zero,
            "exist": torch.stack(ex).mean(),
            "map": torch.stack(mp).mean(),
        }


MODELS = {"ad-mlp": ADMLP, "ltf": LTF, "vad": VAD}


def make_policy(name: str, **overrides) -> BasePolicy:
    cfg = PolicyConfig(name=name, **overrides)
    return MODELS[name](cfg)


def save_policy(policy: BasePolicy, folder: str | Path, extra: dict | None = None) -> Path:
    """Write a base policy (or a policy baseline) as a ``policy`` checkpoint; ``extra`` is its
    training summary."""
    return save_checkpoint(policy, folder, "policy", extra)


def load_policy(folder: str | Path, device: str | None = None) -> BasePolicy:
    folder = Path(folder)
    return load_checkpoint(
        folder,
        "policy",
        PolicyConfig,
        lambda cfg: MODELS[cfg.name](cfg),
        device,
        check=F.check_config_features,
        label=lambda cfg: f"{cfg.name} policy",
        rebuild=f"mpa train base {folder.name}" if folder.name in POLICY_NAMES else None,
    )
