"""Model weights in safetensors: atomic save, and a load that checks every tensor's name and
shape against the model built from the config (a clear error naming the file and tensor)."""

from __future__ import annotations

from pathlib import Path

import torch

from mpa.errors import FormatError


def save_weights(model: torch.nn.Module, path: Path) -> None:
    from safetensors.torch import save_file

    from mpa.storage.atomic import atomic_path

    with atomic_path(path) as tmp:
        save_file({k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}, str(tmp))


def load_weights(model: torch.nn.Module, path: Path, kind: str, device: str | None = None) -> torch.nn.Module:
    """Load ``path`` into ``model`` after checking it is a ``kind`` checkpoint of this shape;
    the model is moved to ``device`` (CUDA when present by default) in eval mode."""
    from safetensors.torch import load_file

    try:
        state = load_file(str(path))
    except Exception as exc:
        raise FormatError(path, None, f"cannot read safetensors ({exc})") from exc
    own = model.state_dict()
    for k, v in own.items():
        if k not in state:
            raise FormatError(path, k, f"missing tensor for a {kind} model")
        if tuple(state[k].shape) != tuple(v.shape):
            raise FormatError(path, k, f"shape {tuple(state[k].shape)} does not match the config ({tuple(v.shape)})")
    extra = set(state) - set(own)
    if extra:
        raise FormatError(path, sorted(extra)[0], f"unexpected tensor: not a {kind} checkpoint")
    model.load_state_dict(state)
    dev = device or ("cuda" if torch.cuda.is_available() else "cpu")
    return model.to(dev).eval()


def build_and_load(make, cfg, cfg_path: Path, weights: Path, kind: str, device: str | None) -> torch.nn.Module:
    """Build the model of a validated config and load (and check) its weights."""
    try:
        model = make(cfg)
    except (RuntimeError, ValueError, AssertionError, MemoryError) as exc:
        raise FormatError(cfg_path, "config", f"cannot build a {kind} model from it ({exc})") from exc
    try:
        model = load_weights(model, weights, kind, device)
    except (RuntimeError, ValueError, TypeError) as exc:
        if isinstance(exc, FormatError):
            raise
        raise FormatError(weights, None, f"cannot load the {kind} weights ({exc})") from exc
    for name, tensor in model.state_dict().items():
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            raise FormatError(weights, name, "holds NaN or infinite values")
    return model
