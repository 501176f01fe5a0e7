"""How often an MPA agent with ``+fallback`` drives the braking check's stop: over the episodes of
an ``mpa eval --out`` folder, per agent, the share of steps whose chosen candidate is the stop
(found by name: ``mpa.method.options.candidate_names``), and the ego's median speed at those steps
(a stop chosen at walking pace, again and again, is a stall).

    python -m bench.bench_fallback_choice --run out/val-fb3 --seed 0 \
        --out bench/results_fallback_choice_rounds_only.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import typer

REPO = Path(__file__).resolve().parents[1]
FALLBACK = "fallback: braking on the route"


def stop_speeds(chosen: np.ndarray, speed: np.ndarray, index: int) -> np.ndarray:
    """chosen (T,) candidate indices, speed (T,) m/s, ``index`` the stop's candidate -> the
    ego's speed at each step that chose the stop."""
    return np.asarray(speed, float)[np.asarray(chosen).astype(int) == index]


def main(
    run: Path = typer.Option(..., help="an `mpa eval --out` folder of +fallback agents"),
    seed: int = typer.Option(0, help="unused: the count is deterministic (kept for the CLI rule)"),
    out: Path = typer.Option(REPO / "bench" / "results_fallback_choice.json", help="where the numbers go"),
) -> None:
    from safetensors.numpy import load_file

    from mpa.method.options import candidate_names
    from mpa.storage.atomic import write_text

    per_agent: dict[str, dict] = {}
    for metrics in sorted((run / "episodes").glob("*/*/seed*/metrics.json")):
        agent = json.loads(metrics.read_text())["agent"]
        arrays = load_file(metrics.parent / "record.safetensors")
        names = candidate_names(agent, arrays["candidates"].shape[1])
        if names is None or FALLBACK not in names:
            print(f"error: {metrics}: agent {agent!r} has no fallback candidate", file=sys.stderr)
            raise SystemExit(2)
        speeds = stop_speeds(arrays["chosen"], arrays["ego_state"][:, 3], names.index(FALLBACK))
        acc = per_agent.setdefault(agent, {"episodes": 0, "steps": 0, "speeds": []})
        acc["episodes"] += 1
        acc["steps"] += len(arrays["chosen"])
        acc["speeds"] += speeds.tolist()
    if not per_agent:
        print(f"error: {run}: no episodes (episodes/AGENT/SCENE/seedS/metrics.json)", file=sys.stderr)
        raise SystemExit(2)
    result = {
        agent: {
            "episodes": a["episodes"],
            "steps": a["steps"],
            "share_stop": len(a["speeds"]) / a["steps"],
            "median_speed_at_stop": float(np.median(a["speeds"])) if a["speeds"] else None,
        }
        for agent, a in per_agent.items()
    }
    for agent, r in result.items():
        print(agent, json.dumps(r))
    write_text(out, json.dumps({"run": str(run), "agents": result}, indent=1))


if __name__ == "__main__":
    typer.run(main)
