"""The bundled scene catalog: scenes/manifest.json lists {"id", "split", "path"}."""

from __future__ import annotations

import json
from pathlib import Path

from mpa.errors import FormatError

REPO_SCENES = Path(__file__).resolve().parents[2] / "scenes"


def scenes_root() -> Path:
    return REPO_SCENES


def list_scenes(root: Path | None = None) -> list[dict]:
    """Entries of scenes/manifest.json; it may include a sub-manifest (the built suite)."""
    root = root or scenes_root()
    manifest = root / "manifest.json"
    if not manifest.is_file():
        raise FormatError(manifest, None, "scene manifest not found")
    try:
        entries = json.loads(manifest.read_text())["scenes"]
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise FormatError(manifest, "scenes", f"invalid manifest ({exc})") from exc
    out = []
    for i, e in enumerate(entries):
        for k in ("id", "split", "path"):
            if k not in e:
                raise FormatError(manifest, f"scenes[{i}].{k}", "missing")
        out.append({"id": e["id"], "split": e["split"], "path": str((root / e["path"]).resolve())})
    return out


def resolve_scene(name_or_path: str) -> Path:
    p = Path(name_or_path)
    if p.is_dir():
        return p
    for e in list_scenes():
        if e["id"] == name_or_path:
            return Path(e["path"])
    raise FormatError(name_or_path, None, "no such scene folder or bundled scene id")


def spread(rows: list, limit: int, key=lambda r: r["id"]) -> list:
    """``limit`` scenes taken round-robin over the layouts (the id between town and number), so a
    subset still covers every kind of road."""
    groups: dict[str, list] = {}
    for r in rows:
        parts = key(r).split("_")
        groups.setdefault("_".join(parts[1:-1]) or key(r), []).append(r)
    out: list = []
    while len(out) < min(limit, len(rows)):
        for g in groups.values():
            if g and len(out) < limit:
                out.append(g.pop(0))
    return out
