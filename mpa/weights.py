"""Model weights in safetensors: atomic save, and a load that checks every tensor's name and
shape against the model built from the config (a clear error naming the file and tensor)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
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


# ===================================================================== checkpoints
# Every model is a folder of ``model.safetensors`` and ``config.json``:
#   {"format": CHECKPOINT_FORMAT, "kind": KIND, "config": {dataclass fields}, "training": {...}}
CHECKPOINT_FORMAT = "mpa-checkpoint/1"
CONFIG_FILE, WEIGHTS_FILE = "config.json", "model.safetensors"
_TOP_KEYS = ("format", "kind", "config", "training")
# how to rebuild a checkpoint of each kind (old-format files are refused with this hint)
REBUILD = {
    "policy": "mpa train base NAME` or `mpa train baseline NAME",
    "adapter": "mpa train adapter",
    "value": "mpa train value",
    "diffusion-planner": "mpa train baseline diffusion",
}


def save_checkpoint(model: torch.nn.Module, folder: str | Path, kind: str, training: dict | None = None) -> Path:
    """Write ``model`` (its ``cfg`` dataclass and weights) as a ``kind`` checkpoint in ``folder``;
    ``training`` (the trainer's summary) gains ``provenance`` (``mpa.provenance``) unless it has one."""
    import dataclasses
    import json

    from mpa.storage.atomic import write_text

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    save_weights(model, folder / WEIGHTS_FILE)
    meta = {"format": CHECKPOINT_FORMAT, "kind": kind, "config": dataclasses.asdict(model.cfg)}
    training = dict(training or {})
    if "provenance" not in training:  # code, command, data hashes, seed: how this model was made
        from mpa.provenance import provenance

        data = training.get("data", [])
        trainer = training.get("config")
        seed = trainer.get("seed") if isinstance(trainer, dict) else getattr(model.cfg, "seed", None)
        training["provenance"] = provenance(data if isinstance(data, (list, tuple)) else [data], seed)
    meta["training"] = training
    write_text(folder / CONFIG_FILE, json.dumps(meta, indent=1, default=list))
    return folder


def read_checkpoint_config(cfg_path: Path, kind: str, cfg_cls: type, check=None, rebuild: str | None = None):
    """The validated ``cfg_cls`` of a ``kind`` checkpoint's config.json; ``check(cfg, path, prefix)``
    is an extra hook (the feature layout), ``rebuild`` the command named when the format is old.
    A FormatError naming the file and field otherwise."""
    from mpa.checks import ConfigError, config_from_dict
    from mpa.errors import InputError
    from mpa.storage.jsonfile import read_json

    cfg_path = Path(cfg_path)
    meta = read_json(cfg_path, f"{kind} checkpoint config")
    if not isinstance(meta, dict):
        raise FormatError(cfg_path, None, f"expected a JSON object, got {type(meta).__name__}")
    if meta.get("format") != CHECKPOINT_FORMAT:
        found = f"format {meta['format']!r}" if "format" in meta else "an older checkpoint format (no 'format')"
        how = rebuild or REBUILD.get(kind, "mpa train ...")
        raise FormatError(cfg_path, "format", f"{found}, expected {CHECKPOINT_FORMAT!r}; rebuild it with `{how}`")
    if meta.get("kind") != kind:
        raise FormatError(cfg_path, "kind", f"a {meta.get('kind')!r} checkpoint, expected {kind!r}")
    extra = sorted(set(meta) - set(_TOP_KEYS))
    if extra:
        raise FormatError(cfg_path, extra[0], f"unknown checkpoint field; known: {', '.join(_TOP_KEYS)}")
    if "config" not in meta:
        raise FormatError(cfg_path, "config", "missing")
    try:
        cfg = config_from_dict(cfg_cls, meta["config"], "config.")
    except ConfigError as exc:
        raise FormatError(cfg_path, exc.field, exc.problem) from None
    except InputError as exc:
        raise FormatError(cfg_path, "config", f"invalid {kind} config ({exc})") from exc
    if check is not None:
        check(cfg, cfg_path, "config.")
    return cfg


_RECORDERS: list[list[Path]] = []  # the open recording_loads() lists


@contextmanager
def recording_loads() -> Iterator[list[Path]]:
    """A list that gains every checkpoint folder :func:`load_checkpoint` loads inside the block
    (resolved), so that a caller can tell which checkpoints an agent is made of."""
    folders: list[Path] = []
    _RECORDERS.append(folders)
    try:
        yield folders
    finally:
        _RECORDERS.remove(folders)


def load_checkpoint(
    folder: str | Path,
    kind: str,
    cfg_cls: type,
    build,
    device: str | None = None,
    check=None,
    label=None,
    rebuild: str | None = None,
) -> torch.nn.Module:
    """Load a ``kind`` checkpoint folder: both files present, the config validated
    (:func:`read_checkpoint_config`), the model built by ``build(cfg)`` and its weights checked.
    ``label(cfg)`` names the model in weight errors (``kind`` by default)."""
    folder = Path(folder)
    cfg_path, weights = folder / CONFIG_FILE, folder / WEIGHTS_FILE
    for p in (cfg_path, weights):
        if not p.is_file():
            raise FormatError(p, None, f"missing file of the {kind} checkpoint")
    cfg = read_checkpoint_config(cfg_path, kind, cfg_cls, check, rebuild)
    model = build_and_load(build, cfg, cfg_path, weights, label(cfg) if label else kind, device)
    for folders in _RECORDERS:
        folders.append(folder.resolve())
    return model
