"""The one validator of every config dataclass (policies, adapter, Q model, baselines, ...).

``check_int`` / ``check_float`` / ``check_choice`` / ``check_ints`` / ``check_floats`` raise a
:class:`ConfigError` naming the field; every size that allocates memory is bounded (a
``cond_dim`` of 1e7 in a config.json is a clear error, not an exhausted machine). A bottom-layer
module: it imports nothing of ``mpa`` but ``mpa.errors``."""

from __future__ import annotations

import dataclasses
import math
import numbers

from mpa.errors import InputError

MAX_DIM = 4096  # MLP widths, latent / condition / feature sizes
MAX_WIDTH = 1024  # attention and convolution channels (their cost grows with the square)
MAX_MODES = 64
MAX_HORIZON = 64
MAX_IMAGE = 1024  # image height / width [px]
MAX_GRID = 64  # BEV query grid side
MAX_RASTER = 128  # BEV raster side [px]
MAX_CHANNELS = 64
MAX_CAMERAS = 16
MAX_QUERIES = 256
MAX_BATCH = 64  # episodes run as the worlds of one engine (each agent keeps its models once)
MAX_DIFFUSION_STEPS = 10_000
MAX_SEED = 2**32 - 1


class ConfigError(InputError):
    """A config value of the wrong type or out of bounds; ``field`` names it (dotted inside
    nested configs, e.g. ``diffusion.modes``)."""

    def __init__(self, field: str, problem: str):
        self.field = field
        self.problem = problem
        super().__init__(f"config field '{field}': {problem}")

    def __reduce__(self):  # cross process boundaries intact
        return (type(self), (self.field, self.problem))


def _show(value: object) -> str:
    text = repr(value)
    return (text if len(text) <= 60 else text[:57] + "...") + f" ({type(value).__name__})"


def check_int(value: object, name: str, lo: int, hi: int, multiple: int = 1) -> int:
    """``value`` as an int in [lo, hi] (a multiple of ``multiple``); bools and floats are refused."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ConfigError(name, f"must be an integer in [{lo}, {hi}], got {_show(value)}")
    if not lo <= value <= hi:
        raise ConfigError(name, f"must be an integer in [{lo}, {hi}], got {value}")
    if value % multiple:
        raise ConfigError(name, f"must be a multiple of {multiple}, got {value}")
    return int(value)


def check_float(value: object, name: str, lo: float, hi: float, lo_open: bool = False) -> float:
    """``value`` as a finite float in [lo, hi] (or (lo, hi] with ``lo_open``)."""
    try:
        v = float(value) if isinstance(value, numbers.Real) and not isinstance(value, bool) else math.nan
    except OverflowError:  # an integer beyond float range
        v = math.inf
    if not (math.isfinite(v) and (lo < v if lo_open else lo <= v) and v <= hi):
        span = f"{'(' if lo_open else '['}{lo}, {hi}]"
        raise ConfigError(name, f"must be a finite number in {span}, got {_show(value)}")
    return v


def check_choice(value: object, name: str, choices: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in choices:
        raise ConfigError(name, f"must be one of {', '.join(map(repr, choices))}, got {_show(value)}")
    return value


def check_ints(value: object, name: str, count: int, lo: int, hi: int) -> tuple[int, ...]:
    """Exactly ``count`` integers in [lo, hi], as a tuple."""
    if not isinstance(value, (list, tuple)) or len(value) != count:
        raise ConfigError(name, f"must be a list of {count} integers, got {_show(value)}")
    return tuple(check_int(v, f"{name}[{i}]", lo, hi) for i, v in enumerate(value))


def check_floats(value: object, name: str, max_count: int, lo: float, hi: float) -> tuple[float, ...]:
    """1 to ``max_count`` finite floats in [lo, hi], as a tuple."""
    if not isinstance(value, (list, tuple)) or not 1 <= len(value) <= max_count:
        raise ConfigError(name, f"must be a list of 1 to {max_count} numbers, got {_show(value)}")
    return tuple(check_float(v, f"{name}[{i}]", lo, hi) for i, v in enumerate(value))


def set_checked(obj: object, name: str, value: object) -> None:
    """Store a normalized value (e.g. a list turned tuple) on a frozen config dataclass."""
    object.__setattr__(obj, name, value)


def check_nested(obj: object, name: str, cls: type) -> None:
    if not isinstance(getattr(obj, name), cls):
        raise ConfigError(name, f"must be a {cls.__name__}, got {_show(getattr(obj, name))}")


def config_from_dict(cls, raw: object, prefix: str = "", require_all: bool = True):
    """A (possibly nested) frozen config dataclass from JSON: every field present (with
    ``require_all``), no unknown field, every value checked by the class's ``__post_init__``.
    Errors are :class:`ConfigError` with the dotted field name."""
    import typing

    if not isinstance(raw, dict):
        raise ConfigError(prefix.rstrip(".") or "config", f"must be a JSON object, got {_show(raw)}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    for key in raw:
        if key not in hints:
            raise ConfigError(f"{prefix}{key}", "unknown config field")
    if require_all:
        for key in names:
            if key not in raw:
                raise ConfigError(f"{prefix}{key}", "missing")
    kwargs = {}
    for name, value in raw.items():
        t = hints[name]
        if dataclasses.is_dataclass(t):
            value = config_from_dict(t, value, f"{prefix}{name}.", require_all)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        raise ConfigError(f"{prefix}{exc.field}", exc.problem) from None
