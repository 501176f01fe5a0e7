"""Episodes kept as CSV between working sessions, and an evaluation that resumes from them.

The full benchmark takes longer than one session, and its output folder does not outlive the
machine. What does outlive it is the small result: each part's ``episodes.csv`` (one row per
episode: agent, split, scene, seed, steps, termination, the six metrics, the step limit, the
fingerprint of the checkpoints and the code's commit), committed under ``docs/results/``.

``evaluate(..., committed=CSV)`` takes a committed row as a finished episode of this run when its
agent, scene and seed are a job's and its step limit and checkpoint fingerprint are this run's:
it writes that episode's ``metrics.json`` from the row (marked ``imported_from``) and runs only
the rest. A row made with other checkpoints is not an episode of this run and is left out
(counted in the returned report), so a retrained model never inherits old numbers. Imported
episodes have no record, frames or HUGSIM files: the tables, which read only metrics, are the
same as from a run in one session.

The checkpoint fingerprint (:func:`models_fingerprint`) is the sha256 over every checkpoint file
(``model.safetensors``, ``config.json``) in ``assets/policies``, ``assets/mpa`` and the run's
model folders, each under its role and name. Code changes are not part of it (the commit is
recorded per row, and the report lists the commits its rows came from)."""

from __future__ import annotations

import csv
import hashlib
import math
from pathlib import Path

from mpa.errors import FormatError

CHECKPOINT_FILES = ("model.safetensors", "config.json")
KEY_COLUMNS = ("agent", "scene", "seed", "max_steps", "models_sha256")


def models_fingerprint(models: tuple[str, ...] = ()) -> str:
    """16 hex digits: the checkpoints every agent of a run can load (shipped and ``models``)."""
    from mpa.provenance import sha256_file
    from mpa.resources import assets_dir

    roots = [(f"assets/{kind}", assets_dir(kind)) for kind in ("policies", "mpa")]
    roots += [(f"models{i}", Path(m)) for i, m in enumerate(models)]
    h = hashlib.sha256()
    for role, root in roots:
        if not root.is_dir():
            continue
        for f in sorted(p for p in root.glob("*/*") if p.name in CHECKPOINT_FILES and p.is_file()):
            h.update(f"{role}/{f.parent.name}/{f.name} {sha256_file(f)}\n".encode())
    return h.hexdigest()[:16]


def read_committed(path: Path) -> list[dict]:
    """The rows of a committed ``episodes.csv``, each field checked (a FormatError naming the
    file, row and column otherwise)."""
    from mpa.evaluation.run import METRICS

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FormatError(path, None, "no such file (a committed episodes.csv)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise FormatError(path, None, f"unreadable ({exc})") from exc
    reader = csv.DictReader(text.splitlines())
    wanted = (*KEY_COLUMNS, "split", "steps", "termination", *METRICS)
    missing = [c for c in wanted if c not in (reader.fieldnames or ())]
    if missing:
        raise FormatError(path, "header", f"missing columns {missing}")
    return [_checked_row(r, path, f"line {i}") for i, r in enumerate(reader, start=2)]


def _checked_row(r: dict, path: Path, at: str) -> dict:
    """One episode's row (a CSV line or a metrics.json), each field checked (a FormatError naming
    ``path``, ``at`` and the column otherwise)."""
    from mpa.evaluation.run import METRICS
    from mpa.storage.names import check_name

    where = lambda col: f"{at}, {col}" if at else col  # noqa: E731
    r = {**r, "termination": r.get("termination") or ""}  # None: an episode that ran to its step limit
    for col in ("agent", "scene", "split", "termination", "models_sha256"):
        if not isinstance(r.get(col), str):
            raise FormatError(path, where(col), f"expected text, got {r.get(col)!r}")
    check_name(r["agent"], "agent name", path, where("agent"))
    check_name(r["scene"], "scene id", path, where("scene"))
    row = {"agent": r["agent"], "scene": r["scene"], "split": r["split"], "termination": r["termination"]}
    for col in ("seed", "max_steps", "steps"):
        v = r.get(col)
        try:
            if isinstance(v, (bool, float)):
                raise ValueError
            row[col] = int(v)
        except (TypeError, ValueError):
            raise FormatError(path, where(col), f"expected an integer, got {v!r}") from None
    for col in METRICS:
        try:
            row[col] = float(r.get(col))
        except (TypeError, ValueError):
            row[col] = math.nan
        if not math.isfinite(row[col]) or not 0.0 <= row[col] <= 100.0:
            raise FormatError(path, where(col), f"expected a number in 0..100, got {r.get(col)!r}")
    row["models_sha256"] = r["models_sha256"]
    row["code"] = r.get("code") or ""
    return row


def finished_rows(folder: Path) -> list[dict]:
    """The rows of every finished episode of an ``mpa eval`` folder (its episodes' metrics.json,
    each checked), so that a run stopped half-way can commit what it has."""
    from mpa.storage.jsonfile import read_json

    rows = []
    for path in sorted(Path(folder).glob("episodes/*/*/seed*/metrics.json")):
        rows.append(_checked_row(read_json(path, "episode's metrics", kind=dict), path, ""))
    return rows


def import_committed(out: Path, jobs: list, committed: Path, fingerprint: str) -> dict:
    """Write metrics.json for every job without one that a committed row finishes; returns
    {"imported", "other_checkpoints", "not_in_run"} row counts."""
    import json

    from mpa.episodes.writer import METRICS_JSON
    from mpa.evaluation.run import episode_dir
    from mpa.storage.atomic import write_text

    rows = read_committed(committed)
    by_key = {}
    for r in rows:
        key = (r["agent"], r["scene"], r["seed"], r["max_steps"])
        if key in by_key and by_key[key]["models_sha256"] == r["models_sha256"]:
            raise FormatError(committed, "rows", f"episode {key[:3]} is listed twice")
        if r["models_sha256"] == fingerprint or key not in by_key:
            by_key[key] = r
    report = {"imported": 0, "other_checkpoints": 0, "not_in_run": len(rows)}
    for job in jobs:
        r = by_key.get((job.agent, job.scene, job.seed, job.max_steps))
        if r is None:
            continue
        report["not_in_run"] -= 1
        if r["models_sha256"] != fingerprint:
            report["other_checkpoints"] += 1
            continue
        target = episode_dir(Path(out), job) / METRICS_JSON
        if target.is_file():
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        row = {**r, "split": job.split, "path": job.path, "models": list(job.models)}
        write_text(target, json.dumps({**row, "imported_from": str(committed)}, indent=1))
        report["imported"] += 1
    return report


def merge_committed(new: list[dict], dst: Path) -> int:
    """DST (a committed episodes CSV) rewritten with the episodes ``new`` and those DST already
    holds of the same checkpoints that ``new`` lacks (an earlier session's share of the run);
    rows of other checkpoints go (another run). Returns the rows written; without new rows
    nothing is written (0)."""
    from mpa.evaluation.tables import episodes_csv
    from mpa.storage.atomic import write_text

    if not new:
        return 0
    runs = {r["models_sha256"] for r in new}
    key = lambda r: (r["agent"], r["scene"], r["seed"], r["max_steps"])  # noqa: E731
    keys = {key(r) for r in new}
    old = [r for r in (read_committed(dst) if Path(dst).is_file() else []) if r["models_sha256"] in runs]
    rows = new + [r for r in old if key(r) not in keys]
    Path(dst).parent.mkdir(parents=True, exist_ok=True)
    write_text(Path(dst), episodes_csv(rows))
    return len(rows)
