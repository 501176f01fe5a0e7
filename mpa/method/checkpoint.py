"""Checkpoints of the method's models: ``model.safetensors`` + ``config.json`` (kind, config,
training summary). Loading checks the kind and every tensor's name and shape."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import torch
from torch import nn

from mpa.errors import FormatError, InputError


def _kinds() -> dict:
    from mpa.method.adapter import AdapterConfig, ResidualAdapter
    from mpa.method.baselines import DiffusionPlanner, DiffusionPlannerConfig
    from mpa.method.qmodel import QConfig, QModel

    return {
        "adapter": (ResidualAdapter, AdapterConfig),
        "value": (QModel, QConfig),
        "diffusion-planner": (DiffusionPlanner, DiffusionPlannerConfig),
    }


def config_from_dict(cls, raw: dict):
    """A (possibly nested) frozen config dataclass from JSON; lists become tuples."""
    import typing

    hints = typing.get_type_hints(cls)
    unknown = set(raw) - set(hints)
    if unknown:
        raise TypeError(f"unknown config field {sorted(unknown)[0]!r}")
    kwargs = {}
    for name, value in raw.items():
        t = hints[name]
        if dataclasses.is_dataclass(t) and isinstance(value, dict):
            value = config_from_dict(t, value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[name] = value
    return cls(**kwargs)


def save_model(model: nn.Module, folder: str | Path, training: dict | None = None) -> Path:
    from safetensors.torch import save_file

    from mpa.records.atomic import atomic_path, write_text

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with atomic_path(folder / "model.safetensors") as tmp:
        save_file({k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}, str(tmp))
    meta = {"kind": model.kind, "config": dataclasses.asdict(model.cfg)}
    if training:
        meta["training"] = training
    write_text(folder / "config.json", json.dumps(meta, indent=1, default=list))
    return folder


def load_model(folder: str | Path, kind: str, device: str | None = None) -> nn.Module:
    from safetensors.torch import load_file

    folder = Path(folder)
    cfg_path, weights = folder / "config.json", folder / "model.safetensors"
    for p in (cfg_path, weights):
        if not p.is_file():
            raise FormatError(p, None, f"missing file of the {kind} checkpoint")
    try:
        meta = json.loads(cfg_path.read_text())
    except json.JSONDecodeError as exc:
        raise FormatError(cfg_path, None, f"not JSON ({exc})") from exc
    if not isinstance(meta, dict) or meta.get("kind") != kind:
        got = meta.get("kind") if isinstance(meta, dict) else None
        raise FormatError(cfg_path, "kind", f"a {got!r} checkpoint, expected {kind!r}")
    model_cls, cfg_cls = _kinds()[kind]
    try:
        cfg = config_from_dict(cfg_cls, meta["config"])
    except (TypeError, KeyError, InputError) as exc:
        raise FormatError(cfg_path, "config", f"invalid {kind} config ({exc})") from exc
    model = model_cls(cfg)
    try:
        state = load_file(str(weights))
    except Exception as exc:
        raise FormatError(weights, None, f"cannot read safetensors ({exc})") from exc
    own = model.state_dict()
    for k, v in own.items():
        if k not in state:
            raise FormatError(weights, k, f"missing tensor for a {kind} model")
        if tuple(state[k].shape) != tuple(v.shape):
            raise FormatError(weights, k, f"shape {tuple(state[k].shape)} does not match the config ({tuple(v.shape)})")
    extra = set(state) - set(own)
    if extra:
        raise FormatError(weights, sorted(extra)[0], f"unexpected tensor: not a {kind} checkpoint")
    model.load_state_dict(state)
    dev = device or ("cuda" if torch.cuda.is_available() else "cpu")
    return model.to(dev).eval()
