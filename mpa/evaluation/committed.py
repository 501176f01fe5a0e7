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

The checkpoint fingerprint (:func:`agent_fingerprint`) is an agent's own: the sha256 over the
files (``model.safetensors``, ``config.json``) of the checkpoints that building the agent loads,
each under its folder's name. Training or adding another model leaves the episodes of the agents
that do not load it valid; retraining one a row's agent loads makes that row another run's. Code
changes are not part of it (the commit is recorded per row, and the report lists the commits its
rows came from)."""

from __future__ import annotations

import csv
import hashlib
import math
from pathlib import Path

from mpa.errors import FormatError

CHECKPOINT_FILES = ("model.safetensors", "config.json")
KEY_COLUMNS = ("agent", "scene", "seed", "max_steps", "models_sha256")


def checkpoint_fingerprint(folders: list[Path]) -> str:
    """16 hex digits: the sha256 over the checkpoint files of ``folders``, each under its
    folder's name (so the same checkpoints give the same fingerprint on any machine)."""
    from mpa.provenance import sha256_file

    lines = {
        f"{Path(d).name}/{f.name} {sha256_file(f)}"
        for d in folders
        for f in (Path(d) / n for n in CHECKPOINT_FILES)
        if f.is_file()
    }
    return hashlib.sha256("".join(f"{line}\n" for line in sorted(lines)).encode()).hexdigest()[:16]


def agent_fingerprint(agent: str, models: tuple[str, ...] = ()) -> str:
    """16 hex digits: the checkpoints that building ``agent`` loads (``models`` searched before
    the shipped assets, as the evaluation does)."""
    from mpa.registry import make_agent
    from mpa.weights import recording_loads

    with recording_loads() as folders:
        make_agent(agent, models=tuple(models))
    return checkpoint_fingerprint(folders)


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


def import_committed(out: Path, jobs: list, committed: Path) -> dict:
    """Write metrics.json for every job without one that a committed row of the same checkpoints
    (the job's ``models_sha256``) finishes; returns {"imported", "other_checkpoints",
    "not_in_run"} row counts."""
    import json

    from mpa.episodes.writer import METRICS_JSON
    from mpa.evaluation.run import episode_dir
    from mpa.storage.atomic import write_text

    rows = read_committed(committed)
    by_key: dict[tuple, list[dict]] = {}
    for r in rows:
        key = (r["agent"], r["scene"], r["seed"], r["max_steps"])
        if any(o["models_sha256"] == r["models_sha256"] for o in by_key.get(key, [])):
            raise FormatError(committed, "rows", f"episode {key[:3]} is listed twice")
        by_key.setdefault(key, []).append(r)
    report = {"imported": 0, "other_checkpoints": 0, "not_in_run": len(rows)}
    for job in jobs:
        listed = by_key.get((job.agent, job.scene, job.seed, job.max_steps), [])
        report["not_in_run"] -= len(listed)
        same = [r for r in listed if r["models_sha256"] == job.models_sha256]
        report["other_checkpoints"] += len(listed) - len(same)
        if not same:
            continue
        target = episode_dir(Path(out), job) / METRICS_JSON
        if target.is_file():
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        row = {**same[0], "split": job.split, "path": job.path, "models": list(job.models)}
        write_text(target, json.dumps({**row, "imported_from": str(committed)}, indent=1))
        report["imported"] += 1
    return report


def merge_committed(new: list[dict], dst: Path) -> int:
    """DST (a committed episodes CSV) rewritten with the episodes ``new`` and those DST already
    holds that ``new`` lacks (an earlier session's share of the run), except an agent's rows made
    with other checkpoints than that agent's rows in ``new`` (a retrained model: another run).
    Returns the rows written; without new rows nothing is written (0)."""
    from mpa.evaluation.tables import episodes_csv
    from mpa.storage.atomic import write_text

    if not new:
        return 0
    runs: dict[str, set[str]] = {}
    for r in new:
        runs.setdefault(r["agent"], set()).add(r["models_sha256"])
    key = lambda r: (r["agent"], r["scene"], r["seed"], r["max_steps"])  # noqa: E731
    keys = {key(r) for r in new}
    old = read_committed(dst) if Path(dst).is_file() else []
    kept = [r for r in old if key(r) not in keys and r["models_sha256"] in runs.get(r["agent"], {r["models_sha256"]})]
    rows = new + kept
    Path(dst).parent.mkdir(parents=True, exist_ok=True)
    write_text(Path(dst), episodes_csv(rows))
    return len(rows)
