"""A results folder of ``mpa eval`` (or a ``mpa benchmark`` folder: every results folder in it)
as a sortable list of episodes for the viewer."""

from __future__ import annotations

import json
import math
from pathlib import Path

from mpa.errors import FormatError

SORT_KEYS = ("hdscore", "agent", "scene")


def load_results(folder: str | Path) -> list[dict]:
    """Every finished episode's metrics row, with the path of its record (and, in a benchmark
    folder, the results folder it belongs to as ``part``)."""
    folder = Path(folder).expanduser()
    if not folder.is_dir():
        raise FormatError(folder, None, "no such results folder")
    meta = folder / "eval.json"
    if meta.is_file():
        return _episodes(folder, "")
    nested = sorted(p.parent for pattern in ("*/eval.json", "studies/*/eval/eval.json") for p in folder.glob(pattern))
    if not nested:
        raise FormatError(meta, None, "not an `mpa eval` results folder or `mpa benchmark` folder (no eval.json)")
    return [r for sub in nested for r in _episodes(sub, str(sub.relative_to(folder)))]


def _check_row(row: object, path: Path) -> dict:
    """The fields the list shows and sorts by, checked (a FormatError naming the file and field)."""
    if not isinstance(row, dict):
        raise FormatError(path, None, f"must hold a JSON object, not {type(row).__name__}")
    for key, kinds, what in (("hdscore", (int, float), "a number"), ("agent", str, "text"), ("scene", str, "text")):
        v = row.get(key)
        if not isinstance(v, kinds) or isinstance(v, bool) or (key == "hdscore" and not math.isfinite(v)):
            raise FormatError(path, key, f"must be {what}, not {v!r:.60}")
    seed = row.get("seed")
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise FormatError(path, "seed", f"must be an integer, not {seed!r:.60}")
    return row


def _episodes(folder: Path, part: str) -> list[dict]:
    rows = []
    for m in sorted((folder / "episodes").glob("*/*/seed*/metrics.json")):
        try:
            row = json.loads(m.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise FormatError(m, None, f"not JSON ({exc})") from exc
        except OSError as exc:
            raise FormatError(m, None, f"cannot read ({exc.strerror or exc})") from exc
        row = _check_row(row, m)
        old_layout = m.parent / "record"  # results written before the one episode writer
        row["record"] = str(old_layout if (old_layout / "record.json").is_file() else m.parent)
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
