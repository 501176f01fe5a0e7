"""Run settings stored with a resumable run and checked on resume.

A resumable command (``mpa eval``, ``mpa counterfactual generate``, ...) stores the settings
that decide its results, with a canonical hash, in its output folder. Resuming with other
settings is refused, naming each setting that differs: old results are never reused under a
new label."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from mpa.errors import FormatError, InputError
from mpa.storage.atomic import write_text
from mpa.storage.jsonfile import read_json


def canonical(settings: dict) -> str:
    return json.dumps(settings, sort_keys=True, separators=(",", ":"), allow_nan=False, default=list)


def settings_hash(settings: dict) -> str:
    return hashlib.sha256(canonical(settings).encode()).hexdigest()[:16]


def _diff(old: dict, new: dict, prefix: str = "") -> list[str]:
    out = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key, "<unset>"), new.get(key, "<unset>")
        if isinstance(a, dict) and isinstance(b, dict):
            out += _diff(a, b, f"{prefix}{key}.")
        elif json.loads(canonical({"v": a})) != json.loads(canonical({"v": b})):
            out.append(f"{prefix}{key}: {json.dumps(a, default=list)} in the folder, {json.dumps(b, default=list)} now")
    return out


def check_settings(path: str | Path, settings: dict, command: str) -> str:
    """Store ``settings`` at ``path`` on the first run; on a resume, refuse other settings.

    Returns the settings hash."""
    path = Path(path)
    settings = json.loads(canonical(settings))
    digest = settings_hash(settings)
    if path.is_file():
        old = read_json(path, "run settings file")
        if not isinstance(old, dict) or not isinstance(old.get("settings"), dict):
            raise FormatError(path, "settings", "missing or not an object")
        if old.get("hash") != digest:
            diff = _diff(old["settings"], settings) or ["(hash differs)"]
            raise InputError(
                f"{path.parent}: resuming `{command}` with other settings than the run in this folder: "
                + "; ".join(diff)
                + ". Use another --out (or the folder's settings)"
            )
        return digest
    write_text(path, json.dumps({"command": command, "hash": digest, "settings": settings}, indent=1))
    return digest
