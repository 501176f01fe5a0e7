"""Offline selection quality of Q models on held-out counterfactual data (the adversarial
train-town scenes none of the models saw): unsafe-pick rate, regret, rank correlation.

    python -m bench.bench_q_selection --data out/cf_sc_ltf_v2 --value assets/mpa/value --value out/value_v3 --seed 0
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
import typer

REPO = Path(__file__).resolve().parents[1]


def main(
    data: list[Path] = typer.Option(..., "--data", help="held-out counterfactual data"),
    value: list[Path] = typer.Option(..., "--value", help="Q checkpoint folders (repeat)"),
    seed: int = typer.Option(0, help="unused: the check is deterministic (kept for the CLI rule)"),
    out: Path = typer.Option(REPO / "bench" / "results_q_selection.json", help="where the numbers go"),
) -> None:
    from mpa.method.checkpoint import load_model
    from mpa.method.diagnostics import selection_quality
    from mpa.storage.atomic import write_text

    torch.manual_seed(seed)
    results = {}
    for v in value:
        results[str(v)] = selection_quality(load_model(v, "value", device="cpu"), data)
        print(v, json.dumps(results[str(v)]))
    write_text(out, json.dumps({"data": [str(d) for d in data], "results": results}, indent=1))


if __name__ == "__main__":
    typer.run(main)
