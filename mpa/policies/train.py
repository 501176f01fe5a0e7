"""Base-policy imitation (L2 on waypoints + the policy's auxiliary losses) through the generic
trainer (`mpa.training.fit`); loss curve as JSON + PNG, checkpoint in safetensors."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from mpa.policies.dataset import load_dataset
from mpa.policies.models import BasePolicy, make_policy, save_policy
from mpa.training import TrainConfig, fit, loss_curve_png

__all__ = ["TrainConfig", "open_loop_l2", "raster_bce", "train_perception", "train_policy"]


def _batch(data: dict, idx: np.ndarray) -> dict[str, torch.Tensor]:
    return {k: torch.as_tensor(data[k][idx]) for k in ("images", "ego", "target", "bev", "agents", "lanes")}


def open_loop_l2(policy: BasePolicy, data: dict, batch_size: int = 64) -> np.ndarray:
    """Mean L2 error (m) per waypoint (6,) over a dataset."""
    policy.eval()
    errs = []
    for s in range(0, len(data["ego"]), batch_size):
        idx = np.arange(s, min(s + batch_size, len(data["ego"])))
        pred = policy.predict(data["images"][idx], data["ego"][idx])
        errs.append(np.linalg.norm(pred - data["target"][idx], axis=-1))
    return np.concatenate(errs).mean(0) if errs else np.full(6, np.nan)


def train_policy(
    name: str,
    train_path: Path,
    out: Path,
    cfg: TrainConfig = TrainConfig(),
    val_path: Path | None = None,
    progress=None,
) -> dict:
    np.random.seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    data = load_dataset(train_path)
    hw = tuple(data["attrs"]["image_hw"])
    policy = make_policy(name, image_hw=hw)
    policy.set_normalizer(data["ego"], data["target"])
    val = load_dataset(val_path) if val_path is not None and Path(val_path).exists() else None
    start = time.time()
    history = fit(
        policy,
        len(data["ego"]),
        lambda idx: _batch(data, idx),
        cfg,
        loss_fn=lambda m, b: policy_loss(m, b, cfg.aux_weight),
        validate=(lambda m: {"val_l2_3s": float(open_loop_l2(m, val)[-1])}) if val is not None else None,
        progress=progress,
    )
    history = [{k: v for k, v in row.items() if k != "loss"} for row in history]
    extra = {
        "train": str(train_path),
        "epochs_run": len(history),
        "config": cfg.__dict__,
        "minutes": (time.time() - start) / 60.0,
        "history": history,
    }
    save_policy(policy, out, extra)
    loss_curve_png(history, out / "loss.png", name)
    (out / "history.json").write_text(json.dumps(history, indent=1))
    return extra


def policy_loss(policy: BasePolicy, batch: dict, aux_weight: float) -> dict:
    """Imitation: L2 on the waypoints + ``aux_weight`` x the policy's auxiliary losses."""
    losses = policy.losses(batch)
    total = losses["l2"] + aux_weight * sum(v for k, v in losses.items() if k != "l2")
    return {"loss": total, **{k: v.detach() for k, v in losses.items()}}


@torch.no_grad()
def raster_bce(model, data: dict, batch_size: int = 64) -> float:
    """Mean BCE of a perception's raster on a dataset's true rasters."""
    model.eval()
    total = 0.0
    for s in range(0, len(data["bev"]), batch_size):
        _, logits = model(torch.as_tensor(data["images"][s : s + batch_size]))
        target = torch.as_tensor(data["bev"][s : s + batch_size]).float()
        total += float(torch.nn.functional.binary_cross_entropy_with_logits(logits, target, reduction="sum"))
    return total / max(data["bev"].size, 1)


def train_perception(
    train_path: Path,
    out: Path,
    cfg: TrainConfig = TrainConfig(epochs=15, batch_size=16, lr=2e-3),
    val_path: Path | None = None,
    progress=None,
) -> dict:
    """The geometric BEV perception (``mpa.policies.perception``) on an expert dataset's cameras
    and true rasters (BCE); the validation set's BCE is logged per epoch. The last epoch ships:
    nothing is chosen on the validation numbers."""
    from mpa.policies.perception import BEVPerception, PerceptionConfig, save_perception

    np.random.seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    data = load_dataset(train_path)
    model = BEVPerception(PerceptionConfig(image_hw=tuple(data["attrs"]["image_hw"])))
    val = load_dataset(val_path) if val_path is not None and Path(val_path).exists() else None
    start = time.time()
    history = fit(
        model,
        len(data["bev"]),
        lambda idx: {k: torch.as_tensor(data[k][idx]) for k in ("images", "bev")},
        cfg,
        validate=(lambda m: {"val_bce": raster_bce(m, val)}) if val is not None else None,
        progress=progress,
    )
    history = [{k: v for k, v in row.items() if k != "loss"} for row in history]
    extra = {
        "train": str(train_path),
        "data": [str(train_path)],
        "epochs_run": len(history),
        "config": cfg.__dict__,
        "minutes": (time.time() - start) / 60.0,
        "history": history,
    }
    save_perception(model, out, extra)
    loss_curve_png(history, out / "loss.png", "BEV perception")
    (out / "history.json").write_text(json.dumps(history, indent=1))
    return extra
