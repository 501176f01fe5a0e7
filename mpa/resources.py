"""Where the shipped data lives: model checkpoints and meshes (``assets/``) and the bundled
scenes (``scenes/``).

An installed wheel carries both as package data (``mpa/_data/assets``, ``mpa/_data/scenes``:
pyproject maps the top-level folders there), found with ``importlib.resources`` from any
working folder; a source checkout or editable install uses the top-level folders themselves.
``MPA_ASSETS`` overrides the assets folder (a folder with ``policies/``, ``mpa/``, ``meshes/``);
commands that take ``--models`` search those folders first. A bottom-layer module."""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

ASSET_KINDS = ("policies", "mpa", "meshes")


def _data(name: str) -> Path:
    packaged = resources.files("mpa") / "_data" / name
    if packaged.is_dir():
        return Path(str(packaged))
    return Path(__file__).resolve().parents[1] / name


def assets_root() -> Path:
    env = os.environ.get("MPA_ASSETS")
    return Path(env).expanduser() if env else _data("assets")


def assets_dir(kind: str) -> Path:
    """``assets/policies`` (base policies, baselines), ``assets/mpa`` (adapters, Q models) or
    ``assets/meshes``."""
    if kind not in ASSET_KINDS:
        raise ValueError(f"unknown asset kind {kind!r}; known: {', '.join(ASSET_KINDS)}")
    return assets_root() / kind


def bundled_scenes() -> Path:
    """The bundled scenes folder (``scenes/``: demo scenes, the manifest, a built suite)."""
    return _data("scenes")
