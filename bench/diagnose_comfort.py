"""Why plans fail HUGSIM's comfort metric (COM), from the episode records of an ``mpa eval`` run:
per agent, the share of frames whose executed plan fails each comfort check, and for agents that
rank candidates, the share of candidates that pass every check and of frames where at least one
does (what a comfort-aware selection, ``mpa:BASE+comfort``, could choose from).

    python -m bench.diagnose_comfort --run out/diag-comfort --seed 0
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import typer

REPO = Path(__file__).resolve().parents[1]


def main(
    run: Path = typer.Option(..., help="an `mpa eval --out` folder (its episodes/*/*/seed*/ records)"),
    seed: int = typer.Option(0, help="unused: the count is deterministic (kept for the CLI rule)"),
    out: Path = typer.Option(REPO / "bench" / "results_comfort_diagnosis.json", help="where the numbers go"),
) -> None:
    from mpa.metrics.hugsim import COMFORT_CHECKS, plan_comfort
    from mpa.records.episode import EpisodeRecord
    from mpa.storage.atomic import write_text

    by_agent: dict[str, dict[str, list]] = {}
    for path in sorted((run / "episodes").glob("*/*/seed*/record.json")):
        rec = EpisodeRecord.load(path.parent)
        a, dt = rec.arrays, float(rec.meta.get("plan_dt", 0.5))
        acc = by_agent.setdefault(rec.meta["agent"], {"executed": [], "candidates": [], "scenes": []})
        acc["executed"].append(plan_comfort(a.plan, dt))
        acc["scenes"].append(rec.meta["scene"])
        if a.candidates.shape[1]:
            acc["candidates"].append(plan_comfort(a.candidates, dt).all(-1))  # (T, K)
    results = {}
    for agent, acc in sorted(by_agent.items()):
        executed = np.concatenate(acc["executed"])  # (frames, checks)
        row = {
            "episodes": len(acc["scenes"]),
            "frames": int(len(executed)),
            "executed_comfortable": float(executed.all(-1).mean()),
            "executed_fails": {c: float((~executed[:, i]).mean()) for i, c in enumerate(COMFORT_CHECKS)},
        }
        if acc["candidates"]:
            ok = np.concatenate(acc["candidates"])  # (frames, K)
            row |= {
                "candidates_per_frame": int(ok.shape[1]),
                "candidates_comfortable": float(ok.mean()),
                "frames_with_a_comfortable_candidate": float(ok.any(1).mean()),
                "first_candidate_comfortable": float(ok[:, 0].mean()),  # the base plan where it competes
            }
        results[agent] = row
        print(agent, json.dumps(row))
    write_text(
        out, json.dumps({"command": f"python -m bench.diagnose_comfort --run {run}", "agents": results}, indent=1)
    )


if __name__ == "__main__":
    typer.run(main)
