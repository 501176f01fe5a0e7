"""One generic trainer for every policy: open-loop imitation (L2 on waypoints + the policy's
auxiliary losses), Adam, fixed seed, loss curve as JSON + PNG, checkpoint in safetensors."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mpa.policies.dataset import load_dataset
from mpa.policies.models import BasePolicy, make_policy, save_policy


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 20
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 1e-4
    aux_weight: float = 0.5
    seed: int = 0
    max_minutes: float = 60.0  # a budget check only: stops between epochs (results stay deterministic per epoch count)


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
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    torch.set_num_threads(max(torch.get_num_threads(), 1))
    data = load_dataset(train_path)
    hw = tuple(data["attrs"]["image_hw"])
    policy = make_policy(name, image_hw=hw)
    policy.set_normalizer(data["ego"], data["target"])
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(cfg.epochs, 1))
    rng = np.random.default_rng(cfg.seed)
    n = len(data["ego"])
    history = []
    start = time.time()
    val = load_dataset(val_path) if val_path is not None and Path(val_path).exists() else None
    for epoch in range(cfg.epochs):
        policy.train()
        order = rng.permutation(n)
        sums: dict[str, float] = {}
        for s in range(0, n, cfg.batch_size):
            batch = _batch(data, order[s : s + cfg.batch_size])
            losses = policy.losses(batch)
            total = losses["l2"] + cfg.aux_weight * sum(v for k, v in losses.items() if k != "l2")
            opt.zero_grad()
            total.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), 5.0)
            opt.step()
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach()) * len(batch["ego"])
        sched.step()
        row = {"epoch": epoch + 1, **{k: v / n for k, v in sums.items()}}
        if val is not None:
            row["val_l2_3s"] = float(open_loop_l2(policy, val)[-1])
        history.append(row)
        if progress:
            progress(row)
        if (time.time() - start) / 60.0 > cfg.max_minutes:
            break
    extra = {
        "train": str(train_path),
        "epochs_run": len(history),
        "config": cfg.__dict__,
        "minutes": (time.time() - start) / 60.0,
        "history": history,
    }
    save_policy(policy, out, extra)
    _loss_png(history, out / "loss.png", name)
    (out / "history.json").write_text(json.dumps(history, indent=1))
    return extra


def _loss_png(history: list[dict], path: Path, title: str) -> None:
    import cv2

    w, h, m = 520, 300, 40
    img = np.full((h, w, 3), 255, np.uint8)
    keys = [k for k in history[0] if k != "epoch"] if history else []
    colors = [(200, 60, 40), (40, 120, 200), (40, 160, 60), (160, 60, 160), (120, 120, 0)]
    vals = np.log10(np.maximum(np.array([[r.get(k, np.nan) for k in keys] for r in history], float), 1e-4))
    if len(vals):
        vmin = np.nanmin(vals) - 0.05
        vals = vals - vmin
        vmax = np.nanmax(vals) * 1.05 + 1e-9
        for j, k in enumerate(keys):
            pts = [
                (int(m + (w - 2 * m) * i / max(len(vals) - 1, 1)), int(h - m - (h - 2 * m) * vals[i, j] / vmax))
                for i in range(len(vals))
                if np.isfinite(vals[i, j])
            ]
            if len(pts) > 1:
                cv2.polylines(img, [np.array(pts, np.int32)], False, colors[j % len(colors)], 2, cv2.LINE_AA)
            cv2.putText(
                img, k, (m + 90 * j, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colors[j % len(colors)], 1, cv2.LINE_AA
            )
    cv2.rectangle(img, (m, m), (w - m, h - m), (0, 0, 0), 1)
    if len(vals):
        cv2.putText(
            img, f"{10 ** (vmin + vmax):.3g}", (2, m + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA
        )
        cv2.putText(img, f"{10**vmin:.3g}", (2, h - m), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(
        img,
        f"{title}: loss per epoch (log scale)",
        (m, h - 10),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.45,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    ok, buf = cv2.imencode(".png", img[..., ::-1])
    path.write_bytes(buf.tobytes())
