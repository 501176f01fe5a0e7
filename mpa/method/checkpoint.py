"""Checkpoints of the method's models: ``model.safetensors`` + ``config.json`` (kind, config,
training summary). Loading checks the kind and every tensor's name and shape."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from torch import nn

from mpa.errors import FormatError, InputError
from mpa.weights import load_weights, save_weights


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
    from mpa.records.atomic import write_text

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    save_weights(model, folder / "model.safetensors")
    meta = {"kind": model.kind, "config": dataclasses.asdict(model.cfg)}
    if training:
        meta["training"] = training
    write_text(folder / "config.json", json.dumps(meta, indent=1, default=list))
    return folder


def load_model(folder: str | Path, kind: str, device: str | None = None) -> nn.Module:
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
    return load_weights(model_cls(cfg), weights, kind, device)
