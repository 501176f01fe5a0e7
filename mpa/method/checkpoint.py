"""Checkpoints of the method's models (kinds ``adapter``, ``value``, ``diffusion-planner``), in
the one checkpoint format of :mod:`mpa.weights`: ``model.safetensors`` + ``config.json``
(format, kind, config, training summary). Loading checks the format, the kind, every config
field (``mpa.checks``), the feature layout and every tensor's name and shape."""

from __future__ import annotations

from pathlib import Path

from torch import nn

from mpa.errors import InputError
from mpa.policies.features import check_config_features
from mpa.weights import load_checkpoint, save_checkpoint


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
    return save_checkpoint(model, folder, model.kind, training)


def load_model(folder: str | Path, kind: str, device: str | None = None) -> nn.Module:
    kinds = _kinds()
    if kind not in kinds:
        raise InputError(f"unknown checkpoint kind {kind!r}; known: {', '.join(kinds)}")
    model_cls, cfg_cls = kinds[kind]
    return load_checkpoint(folder, kind, cfg_cls, model_cls, device, check=check_config_features)
