"""One generic trainer for every model in the project (base policies, adapter, Q model,
baselines): the model (or a ``loss_fn``) returns a dict with the total under ``"loss"`` plus
components to log; AdamW + cosine schedule, gradient clipping, a seeded permutation per epoch,
optional per-epoch validation, a wall-clock budget checked between epochs.

Devices: CPU by default, CUDA when present (``device="auto"``). Under ``torchrun`` (WORLD_SIZE >
1) every rank takes its share of each epoch's permutation and gradients are averaged across
ranks by all-reduce after each backward pass (synchronous data parallelism, as DDP does; done
by hand because the models train through ``losses()``, not ``forward()``, which DDP's hooks
need). Rank 0 alone should write checkpoints (``is_main_process``)."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mpa.training.state import Resume, TrainingParts, load_state, save_state


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 20
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 1e-4
    aux_weight: float = 0.5  # base policies: weight of the auxiliary losses
    seed: int = 0
    grad_clip: float = 5.0
    # a wall-clock budget, checked between epochs (None: none, the default). Where it stops
    # depends on the machine's load, so a training that must be reproducible is budgeted in
    # epochs only
    max_minutes: float | None = None


def resolve_device(device: str = "auto") -> torch.device:
    if device == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        return torch.device("cpu")
    return torch.device(device)


def _world() -> tuple[int, int]:
    """(rank, world size); initializes the process group under torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    import torch.distributed as dist

    if not dist.is_initialized():
        import atexit

        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
        # an undestroyed gloo group aborts the interpreter at exit ("terminate called without an
        # active exception"), and so does one torn down while a peer still talks to it: every
        # rank waits for the others, then tears it down
        atexit.register(_leave_process_group)
    return dist.get_rank(), dist.get_world_size()


def _leave_process_group() -> None:
    import torch.distributed as dist

    if dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()


def is_main_process() -> bool:
    return int(os.environ.get("RANK", "0")) == 0


def device_of(model: torch.nn.Module) -> torch.device:
    for t in list(model.parameters()) + list(model.buffers()):
        return t.device
    return torch.device("cpu")


def fit(
    model: torch.nn.Module,
    n: int,
    make_batch: Callable[[np.ndarray], dict],
    cfg: TrainConfig = TrainConfig(),
    loss_fn: Callable[[torch.nn.Module, dict], dict] | None = None,
    validate: Callable[[torch.nn.Module], dict] | None = None,
    progress: Callable[[dict], None] | None = None,
    device: str | None = None,
    after_epoch: Callable[[torch.nn.Module, list[dict]], None] | None = None,
    resume: Resume | None = None,
) -> list[dict]:
    """Train ``model`` on ``n`` examples; ``make_batch(indices)`` returns a dict of tensors.
    Returns the per-epoch history (mean of every logged component, plus validation).
    ``after_epoch(model, history)`` runs after each epoch, the model in eval mode (snapshots).
    ``resume``: the run's state is saved there after every epoch (after ``after_epoch``), and a
    run that finds it goes on after its last epoch (the caller removes it with the checkpoint)."""
    torch.manual_seed(cfg.seed)
    rank, world = _world()
    if device is not None:
        model.to(resolve_device(device))
    loss_fn = loss_fn or (lambda m, b: m.losses(b))
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(cfg.epochs, 1))
    rng = np.random.default_rng(cfg.seed)
    dev = device_of(model)
    if world > 1:
        import torch.distributed as dist

        for t in model.state_dict().values():  # every rank starts from rank 0's weights
            dist.broadcast(t, 0)
    history: list[dict] = []
    earlier = 0.0  # seconds of the sessions before (the max_minutes budget spans them)
    parts = TrainingParts(cfg, n, model, opt, sched, rng)  # what the state file saves and restores
    if resume is not None and resume.path is not None and resume.path.is_file():
        history, earlier = load_state(resume, parts)
    start = time.time() - earlier
    for epoch in range(len(history), cfg.epochs):
        model.train()
        order = rng.permutation(n)
        if world > 1:  # the same permutation on every rank, dealt out in equal shares
            order = order[: n - n % world][rank::world]
        sums: dict[str, float] = {}
        for s in range(0, len(order), cfg.batch_size):
            idx = order[s : s + cfg.batch_size]
            batch = {k: v.to(dev) if torch.is_tensor(v) else v for k, v in make_batch(idx).items()}
            losses = loss_fn(model, batch)
            opt.zero_grad()
            losses["loss"].backward()
            if world > 1:
                for p in params:
                    if p.grad is None:
                        p.grad = torch.zeros_like(p)
                    dist.all_reduce(p.grad)
                    p.grad /= world
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach()) * len(idx)
        sched.step()
        seen = len(order)
        if world > 1:  # epoch means over all ranks
            packed = torch.tensor([seen, *sums.values()], dtype=torch.float64, device=dev)
            dist.all_reduce(packed)
            seen, sums = float(packed[0]), dict(zip(sums, packed[1:].tolist()))
        row = {"epoch": epoch + 1, **{k: v / max(seen, 1) for k, v in sums.items()}}
        if validate is not None:
            model.eval()
            row.update(validate(model))
        history.append(row)
        if progress:
            progress(row)
        if after_epoch is not None:
            model.eval()
            after_epoch(model, history)
        if resume is not None and resume.path is not None and rank == 0:
            save_state(resume, parts, history, time.time() - start)
        elapsed = (time.time() - start) / 60.0
        over = torch.tensor(float(cfg.max_minutes is not None and elapsed > cfg.max_minutes), device=dev)
        if world > 1:  # rank 0 decides, so every rank stops after the same epoch
            dist.broadcast(over, 0)
        if over:
            break
    if world > 1:
        dist.barrier()  # every rank leaves training together (no rank exits mid-collective)
    model.eval()
    return history


def loss_curve_figure(history: list[dict], title: str):
    """The matplotlib Figure of :func:`loss_curve_png` (no pyplot: no shared state): one line per
    logged component over the epochs, on a log axis (values clipped at 1e-4)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.2, 3.0), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    keys = [k for k in history[0] if k != "epoch"] if history else []
    epochs = [r.get("epoch", i + 1) for i, r in enumerate(history)]
    for k in keys:
        values = np.maximum(np.array([r.get(k, np.nan) for r in history], float), 1e-4)
        ax.plot(epochs, values, lw=1.5, marker="o" if len(history) < 12 else None, ms=3, label=k)
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("per epoch (log scale)")  # losses, and metrics a training logs (val_l2_3s)
    ax.grid(alpha=0.3, which="both")
    if keys:
        ax.legend(fontsize=7, ncol=3, frameon=False)
    ax.set_title(f"{title}: training log", fontsize=10)
    return fig


def loss_curve_png(history: list[dict], path: Path, title: str) -> None:
    """Every logged component per epoch on a log scale, as a PNG (written atomically)."""
    from mpa.storage.atomic import atomic_path

    fig = loss_curve_figure(history, title)
    with atomic_path(Path(path)) as tmp:
        fig.savefig(tmp, format="png")
