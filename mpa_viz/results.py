"""A results folder of ``mpa eval`` (or a ``mpa benchmark`` folder: every results folder in it)
as a sortable list of episodes for the viewer."""

from __future__ import annotations

import json
from pathlib import Path

from mpa.errors import FormatError

SORT_KEYS = ("hdscore", "agent", "scene")


def load_results(folder: str | Path) -> list[dict]:
    """Every finished episode's metrics row, with the path of its record (and, in a benchmark
    folder, the results folder it belongs to as ``part``)."""
    folder = Path(folder).expanduser()
    meta = folder / "eval.json"
    if meta.is_file():
        return _episodes(folder, "")
    nested = sorted(p.parent for pattern in ("*/eval.json", "studies/*/eval/eval.json") for p in folder.glob(pattern))
    if not nested:
        raise FormatError(meta, None, "not an `mpa eval` results folder or `mpa benchmark` folder (no eval.json)")
    return [r for sub in nested for r in _episodes(sub, str(sub.relative_to(folder)))]


def _episodes(folder: Path, part: str) -> list[dict]:
    rows = []
    for m in sorted((folder / "episodes").glob("*/*/seed*/metrics.json")):
        try:
            row = json.loads(m.read_text())
        except json.JSONDecodeError as exc:
            raise FormatError(m, None, f"not JSON ({exc})") from exc
        row["record"] = str(m.parent / "record")
        row["part"] = part
        rows.append(row)
    return rows


def sort_rows(rows: list[dict], key: str = "hdscore") -> list[dict]:
    if key not in SORT_KEYS:
        raise ValueError(f"sort by one of {SORT_KEYS}, not {key!r}")
    if key == "hdscore":
        return sorted(rows, key=lambda r: (-r["hdscore"], r["agent"], r["scene"], r["seed"]))
    other = "scene" if key == "agent" else "agent"
    return sorted(rows, key=lambda r: (r[key], r[other], r["seed"]))


def label(row: dict) -> str:
    part = f" | {row['part']}" if row.get("part") else ""
    return f"{row['hdscore']:5.1f} | {row['agent']} | {row['scene']} | seed {row['seed']}{part}"
