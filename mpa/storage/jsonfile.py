"""Reading a JSON file that a user (or a damaged disk) may have handed us: missing, huge, not
UTF-8, not JSON, 5000-digit integers or deep nesting are one FormatError naming the file."""

from __future__ import annotations

import json
import os
from pathlib import Path

from mpa.errors import FormatError

MAX_JSON_BYTES = 64 * 2**20
_KIND_NAMES = {dict: "object", list: "array"}


def read_json(path: str | os.PathLike, what: str, max_bytes: int = MAX_JSON_BYTES, kind: type | None = None):
    """The JSON value of ``path``; a FormatError naming it when it is missing, too large, not
    UTF-8 or not JSON."""
    path = Path(path)
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise FormatError(path, None, f"missing file of the {what}") from None
    except OSError as exc:
        raise FormatError(path, None, f"cannot read the {what} ({exc})") from exc
    if size > max_bytes:
        raise FormatError(path, None, f"{size} bytes: too large for a {what} (at most {max_bytes})")
    try:
        value = json.loads(path.read_bytes().decode("utf-8"))
    except (OSError, ValueError, RecursionError) as exc:  # ValueError: not UTF-8, not JSON, a 5000-digit int
        raise FormatError(path, None, f"the {what} is not JSON ({type(exc).__name__}: {exc})") from exc
    if kind is not None and not isinstance(value, kind):
        raise FormatError(
            path, None, f"expected a JSON {_KIND_NAMES.get(kind, kind.__name__)}, got {type(value).__name__}"
        )
    return value
