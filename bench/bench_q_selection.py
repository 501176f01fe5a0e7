"""Offline selection quality of Q models on held-out counterfactual data (the adversarial
train-town scenes none of the models saw): unsafe-pick rate, regret, rank correlation.

    python -m bench.bench_q_selection --data out/cf_sc_ltf_v2 --value assets/mpa/value --value out/value_v3 --seed 0
    python -m bench.bench_q_selection --data out/cfa_val_r3 --value out/r3/models/value-dagger2 --members 3 \
        --weights 0.25,1,20,1 --out bench/results_q_selection_r3.json
    python -m bench.bench_q_selection --data out/cfa_val_r3 --value out/r3/models/value-dagger2 --members 3 \
        --weights 0.25,1,20,1 --ctol 0 --ctol 0.05 --ctol 0.1 --ctol 0.2 --ctol 0.4 --out bench/results_q_ctol_r3.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

REPO = Path(__file__).resolve().parents[1]


def main(
    data: list[Path] = typer.Option(..., "--data", help="held-out counterfactual data"),
    value: list[Path] = typer.Option(..., "--value", help="Q checkpoint folders (repeat)"),
    seed: int = typer.Option(0, help="unused: the check is deterministic (kept for the CLI rule)"),
    out: Path = typer.Option(REPO / "bench" / "results_q_selection.json", help="where the numbers go"),
    members: int = typer.Option(1, min=1, help="also rank each --value V as the ensemble V, V-e1 .. V-e{N-1}"),
    pessimism: float = typer.Option(1.0, min=0.0, help="the ensemble's ranking: mean - pessimism x std"),
    weights: str = typer.Option(
        "1,1,20,1", help="principle weights R,D,C,S the Q totals are ranked by (a run's --weights)"
    ),
    cores: int = typer.Option(1, min=1, max=256, help="cores this check may use (torch's threads)"),
    ctol: list[float] = typer.Option(
        [0.0], "--ctol", min=0.0, help="collision tolerances D to rank with (repeat; 0: the paper's weighted sum)"
    ),
) -> None:
    from mpa.threads import configure

    configure(cores)  # before torch loads: threads that spin on a busy machine cost 10x
    import torch

    from mpa.errors import MPAError
    from mpa.method.checkpoint import load_model
    from mpa.method.diagnostics import selection_quality
    from mpa.sim.rewards import check_weights
    from mpa.storage.atomic import write_text

    try:
        w = check_weights(tuple(float(x) for x in weights.split(",")), "--weights")
    except (ValueError, MPAError) as exc:
        raise typer.BadParameter(f"--weights: four comma-separated numbers R,D,C,S, not {weights!r} ({exc})") from None

    torch.manual_seed(seed)
    results = {}
    for v in value:
        folders = [v] + [v.with_name(f"{v.name}-e{i}") for i in range(1, members)]
        try:
            single = load_model(v, "value", device="cpu")
            ensemble = [load_model(f, "value", device="cpu") for f in folders] if members > 1 else None
        except MPAError as exc:  # a missing or broken checkpoint (e.g. an ensemble member): exit 2
            print(f"error: {exc}", file=sys.stderr)
            raise SystemExit(2) from None
        for d in ctol:
            tag = f", ctol {d:g}" if d else ""
            results[f"{v}{tag}"] = selection_quality(single, data, weights=w, collision_tolerance=d)
            print(f"{v}{tag}", json.dumps(results[f"{v}{tag}"]), flush=True)
            if ensemble:
                key = f"{v} (ensemble of {members}, pessimism {pessimism}){tag}"
                results[key] = selection_quality(ensemble, data, weights=w, pessimism=pessimism, collision_tolerance=d)
                print(key, json.dumps(results[key]), flush=True)
    write_text(out, json.dumps({"data": [str(d) for d in data], "weights": list(w), "results": results}, indent=1))


if __name__ == "__main__":
    typer.run(main)
