"""Names that become path components (scene ids, agent names, checkpoint names, shard names).

One charset for all of them: letters, digits and ``. _ - + = :``, starting with a letter or
digit, at most 128 characters, never ``..``. Together with :func:`inside`, which checks that a
resolved output path lies inside its output folder, no id read from a file or sent by a client
can address a path outside the folder it is meant for."""

from __future__ import annotations

import os
import re
from pathlib import Path

from mpa.errors import FormatError, InputError

_SAFE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._+=:-]{0,127}")
RULE = "letters, digits and . _ - + = : (starting with a letter or digit, at most 128, no '..')"


def is_safe_name(value: object) -> bool:
    return isinstance(value, str) and _SAFE.fullmatch(value) is not None and ".." not in value


def check_name(value: object, what: str, path: object = None, field: str | None = None) -> str:
    """``value`` if it is a safe path component; otherwise an error naming ``what`` (and the
    file and field it came from, when given)."""
    if is_safe_name(value):
        return value  # type: ignore[return-value]
    problem = f"{what} {value!r} is not a safe name: use {RULE}"
    if path is not None:
        raise FormatError(path, field, problem)
    raise InputError(problem)


def inside(root: str | os.PathLike, path: str | os.PathLike) -> Path:
    """``path`` (resolved, symlinks followed) if it lies inside ``root``; an error otherwise."""
    root_r = Path(root).resolve()
    path_r = Path(path).resolve()
    if path_r != root_r and root_r not in path_r.parents:
        raise InputError(f"{path} resolves to {path_r}, outside the output folder {root_r}")
    return Path(path)
