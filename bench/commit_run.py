"""Commit a reproduce run's small results, so that a later session goes on from them.

    python -m bench.commit_run --run out/reproduce [--to docs/results]

Writes TO/run/ (the run's reproduce.json, every finished checkpoint, each dataset's content
fingerprint, the selection once frozen), TO/validation.csv (the finished validation episodes)
and TO/main.csv, TO/ablations.csv (the benchmark tables' finished episodes). ``mpa reproduce
--out NEW --committed docs/results`` on a fresh machine takes them back, trains nothing twice,
regenerates only the data a missing model needs and runs only the episodes not committed
(``mpa.evaluation.run_state``)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

from mpa.errors import MPAError

REPO = Path(__file__).resolve().parents[1]


def main(
    run: Path = typer.Option(..., help="an `mpa reproduce --out` folder"),
    to: Path = typer.Option(REPO / "docs" / "results", help="the committed results folder"),
    seed: int = typer.Option(0, help="unused: nothing is drawn (kept for the CLI rule)"),
) -> None:
    from mpa.evaluation.reproduce import frozen_difference
    from mpa.evaluation.run_state import save_run

    try:
        written = save_run(run, to, frozen_difference)
    except MPAError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    print(json.dumps(written))


if __name__ == "__main__":
    typer.run(main)
