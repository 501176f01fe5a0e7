"""CPU seconds per world step of an agent's decision (``act``: rendering, policy, adapter, Q) on
one scene of the suite, one thread, steps 2..N. Process time, not wall time, so the figure
holds beside other jobs (up to cache effects).

    python -m bench.bench_step_cost --agent ltf --agent mpa:ltf --batch 1 --batch 8 \
        --scene scenes/suite/A_curve_300001 --models out/r3/models --seed 0
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import typer

REPO = Path(__file__).resolve().parents[1]


def main(
    agent: list[str] = typer.Option(..., "--agent", help="agent names (repeat)"),
    batch: list[int] = typer.Option([1], "--batch", help="worlds per act (repeat)"),
    scene: Path = typer.Option(..., help="a scene folder"),
    models: list[Path] = typer.Option([], "--models", help="checkpoint folders searched before assets/"),
    steps: int = typer.Option(8, min=2, help="steps measured (the first is left out: warm-up)"),
    seed: int = typer.Option(0, help="the first world's seed"),
    out: Path = typer.Option(REPO / "bench" / "results_step_cost.json", help="where the numbers go"),
) -> None:
    from mpa.threads import configure

    configure(1)  # before torch loads
    from bench.bench_eval import act_times
    from mpa.storage.atomic import write_text

    rows = []
    for name in agent:
        for b in batch:
            times = act_times(scene, name, list(range(seed, seed + b)), steps, models, clock=time.process_time)
            row = {"agent": name, "batch": b, "cpu_s_per_world_step": sum(times[1:]) / (len(times) - 1) / b}
            rows.append(row)
            print(json.dumps(row))
    write_text(out, json.dumps({"scene": str(scene), "steps": steps, "rows": rows}, indent=1))


if __name__ == "__main__":
    typer.run(main)
