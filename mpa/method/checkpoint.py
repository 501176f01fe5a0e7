"""Checkpoints of the method's models: ``model.safetensors`` + ``config.json`` (kind, config,
training summary). Loading checks the kind, every config field (``mpa.checks``) and every
tensor's name and shape."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from torch import nn

from mpa.checks import ConfigError, config_from_dict
from mpa.errors import FormatError, InputError
from mpa.policies.features import check_config_features
from mpa.storage.jsonfile import read_json
from mpa.weights import build_and_load, save_weights


def _kinds() -> dict:
    from mpa.method.adapter import AdapterConfig, ResidualAdapter
    from mpa.method.baselines import DiffusionPlanner, DiffusionPlannerConfig
    from mpa.method.qmodel import QConfig, QModel

    return {
        "adapter": (ResidualAdapter, AdapterConfig),
        "value": (QModel, QConfig),
        "diffusion-planner": (DiffusionPlanner, DiffusionPlannerConfig),
    }


def save_model(model: nn.Module, folder: str | Path, training: dict | None = None) -> Path:
    from mpa.storage.atomic import write_text

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    save_weights(model, folder / "model.safetensors")
    meta = {"kind": model.kind, "config": dataclasses.asdict(model.cfg)}
    if training:
        meta["training"] = training
    write_text(folder / "config.json", json.dumps(meta, indent=1, default=list))
    return folder


def load_model(folder: str | Path, kind: str, device: str | None = None) -> nn.Module:
    kinds = _kinds()
    if kind not in kinds:
        raise InputError(f"unknown checkpoint kind {kind!r}; known: {', '.join(kinds)}")
    folder = Path(folder)
    cfg_path, weights = folder / "config.json", folder / "model.safetensors"
    for p in (cfg_path, weights):
        if not p.is_file():
            raise FormatError(p, None, f"missing file of the {kind} checkpoint")
    meta = read_json(cfg_path, f"{kind} checkpoint config")
    if not isinstance(meta, dict):
        raise FormatError(cfg_path, None, f"expected a JSON object, got {type(meta).__name__}")
    if meta.get("kind") != kind:
        raise FormatError(cfg_path, "kind", f"a {meta.get('kind')!r} checkpoint, expected {kind!r}")
    if "config" not in meta:
        raise FormatError(cfg_path, "config", "missing")
    model_cls, cfg_cls = kinds[kind]
    try:
        cfg = config_from_dict(cfg_cls, meta["config"], "config.")
    except ConfigError as exc:
        raise FormatError(cfg_path, exc.field, exc.problem) from None
    except InputError as exc:
        raise FormatError(cfg_path, "config", f"invalid {kind} config ({exc})") from exc
    check_config_features(cfg, cfg_path, "config.")
    return build_and_load(model_cls, cfg, cfg_path, weights, kind, device)
