"""Carry committed episodes over from the run-wide checkpoint fingerprint to the per-agent one.

    python -m bench.migrate_fingerprints --csv docs/results/validation.csv \\
        --models docs/results/run/models --to NEW.csv

Episodes used to record one fingerprint per run: the sha256 over every checkpoint in
``assets/policies``, ``assets/mpa`` and the run's model folder, loaded by the agent or not (see
:func:`run_wide_fingerprint`, the old definition). Training one more model changed it, and every
earlier episode became "made with other checkpoints". Now a row records the fingerprint of the
checkpoints its agent loads (``mpa.evaluation.committed.agent_fingerprint``).

A row keeps its numbers only where that is proven: its run-wide fingerprint must equal the one
computed now over the assets and a subset of the run's checkpoints (whole families: a model and
its ``-eN`` seeds), and that subset must hold every checkpoint the row's agent loads. Then the
files the agent loads are the bytes the episode ran with, and the row gets the agent's
fingerprint. Any other row is written unchanged (an evaluation leaves it out and runs the
episode again). TO is a new file (never the CSV read): look at the report, then replace."""

from __future__ import annotations

import hashlib
import itertools
import json
import re
import sys
from pathlib import Path

import typer

from mpa.errors import MPAError
from mpa.evaluation.committed import CHECKPOINT_FILES


def _checkpoint_lines(role: str, root: Path) -> dict[Path, list[str]]:
    """checkpoint folder -> its lines of the run-wide hash (role/name/file sha)."""
    from mpa.provenance import sha256_file

    lines: dict[Path, list[str]] = {}
    if root.is_dir():
        for f in sorted(p for p in root.glob("*/*") if p.name in CHECKPOINT_FILES and p.is_file()):
            lines.setdefault(f.parent.resolve(), []).append(f"{role}/{f.parent.name}/{f.name} {sha256_file(f)}\n")
    return lines


def run_wide_fingerprint(lines: dict[Path, list[str]], folders: list[Path]) -> str:
    """The old ``models_fingerprint`` over ``folders`` (in the order the old one hashed)."""
    h = hashlib.sha256()
    for folder in folders:
        for line in lines[folder]:
            h.update(line.encode())
    return h.hexdigest()[:16]


def proven_subsets(models: Path) -> dict[str, set[Path]]:
    """run-wide fingerprint -> the checkpoint folders (assets + a subset of whole model families
    of ``models``) that give it."""
    from mpa.resources import assets_dir

    assets: dict[Path, list[str]] = {}
    for kind in ("policies", "mpa"):
        assets.update(_checkpoint_lines(f"assets/{kind}", assets_dir(kind)))
    run = _checkpoint_lines("models0", models)
    lines = {**assets, **run}
    family = {folder: re.sub(r"-e\d+$", "", folder.name) for folder in run}
    names = sorted(set(family.values()))
    found = {}
    for n in range(len(names) + 1):
        for chosen in itertools.combinations(names, n):
            folders = [f for f in run if family[f] in chosen]  # in the old hash's order (its files' paths)
            found[run_wide_fingerprint(lines, [*assets, *folders])] = {*assets, *folders}
    return found


def migrate(csv_path: Path, models: Path) -> tuple[list[dict], dict]:
    """The rows of ``csv_path`` with every proven row's fingerprint the per-agent one; a report."""
    from mpa.evaluation.committed import checkpoint_fingerprint, read_committed
    from mpa.registry import make_agent
    from mpa.weights import recording_loads

    rows = read_committed(csv_path)
    subsets = proven_subsets(models)
    loads: dict[str, list[Path]] = {}
    report = {"rows": len(rows), "migrated": 0, "already": 0, "unproven": 0, "runs": {}}
    out = []
    for r in rows:
        agent = r["agent"]
        if agent not in loads:
            with recording_loads() as folders:
                make_agent(agent, models=(str(models),))
            loads[agent] = folders
        mine = checkpoint_fingerprint(loads[agent])
        subset = subsets.get(r["models_sha256"])
        if r["models_sha256"] == mine:
            report["already"] += 1
        elif subset is not None and set(loads[agent]) <= subset:
            report["runs"].setdefault(r["models_sha256"], sorted({f.name for f in subset}))
            r = {**r, "models_sha256": mine}
            report["migrated"] += 1
        else:
            report["unproven"] += 1
        out.append(r)
    return out, report


def main(
    csv: Path = typer.Option(..., help="a committed episodes CSV (docs/results/PART.csv)"),
    models: Path = typer.Option(..., help="the run's model folder (docs/results/run/models)"),
    to: Path = typer.Option(..., help="the migrated CSV: a new file"),
    seed: int = typer.Option(0, help="unused: nothing is drawn (kept for the CLI rule)"),
) -> None:
    from mpa.evaluation.tables import episodes_csv
    from mpa.storage.atomic import write_text

    try:
        if to.exists():
            raise MPAError(f"{to}: exists; the migrated rows go to a new file")
        rows, report = migrate(csv, models)
        write_text(to, episodes_csv(rows))
    except MPAError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    typer.run(main)
