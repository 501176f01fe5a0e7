"""What the braking check changes in a dataset made with ``--tail``: the share of candidates it
marks as doomed, and in how many states it changes a* (the adapter's target, chosen as in
training: ``mpa.method.data.per_state`` with the a* weights) against the plain T-step returns of
the same candidates. Given two datasets of the same scenes and settings that differ only in
``--tail-counts``, also where their a* differ from each other.

    python -m bench.bench_tail_counts --data out/t28/data/ltf --data out/t28a/data/ltf \
        --weights 0.25,1,20,1 --seed 0
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import typer

REPO = Path(__file__).resolve().parents[1]


def main(
    data: list[Path] = typer.Option(..., "--data", help="counterfactual datasets made with --tail (repeat)"),
    weights: str = typer.Option("0.25,1,20,1", help="a* weights route,dist,collision,speed"),
    seed: int = typer.Option(0, help="unused: the count is deterministic (kept for the CLI rule)"),
    out: Path = typer.Option(REPO / "bench" / "results_tail_counts.json", help="where the numbers go"),
) -> None:
    from mpa.method.data import load_counterfactual, per_state, without_braking_check
    from mpa.sim.rewards import Principle, check_weights
    from mpa.storage.atomic import write_text
    from mpa.storage.jsonfile import read_json

    w = np.asarray(check_weights(weights.split(","), "--weights"))
    col = int(Principle.COLLISION)
    results, a_star = {}, {}
    for d in data:
        stored = load_counterfactual([d])
        plain = without_braking_check(load_counterfactual([d]), [d])
        doomed = ~np.isclose(stored["returns"][:, col], plain["returns"][:, col], atol=1e-6)
        checked, unchecked = per_state(stored, w), per_state(plain, w)
        has = checked["has_transitions"]
        changed = has & ~np.all(np.isclose(checked["best"], unchecked["best"], atol=1e-6), axis=(1, 2))
        a_star[str(d)] = checked
        settings = read_json(d / "settings.json", "dataset settings", kind=dict)["settings"]
        results[str(d)] = {
            "tail": settings.get("tail", 0),
            "tail_counts": settings.get("tail_counts", "collision_or_off_road"),
            "candidates": int(len(doomed)),
            "doomed_share": float(doomed.mean()),
            "collided_within_T_share": float(stored["collided"].mean()),
            "states": int(has.sum()),
            "a_star_changed_by_the_check": int(changed.sum()),
            "states_with_a_safe_a_star": {
                "checked": int(checked["best_safe"].sum()),
                "plain": int(unchecked["best_safe"].sum()),
            },
        }
        print(d, json.dumps(results[str(d)]))
    pairs = {}
    names = list(a_star)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            x, y = a_star[a], a_star[b]
            if len(x["best"]) != len(y["best"]):
                continue  # not the same states
            both = x["has_transitions"] & y["has_transitions"]
            differ = both & ~np.all(np.isclose(x["best"], y["best"], atol=1e-6), axis=(1, 2))
            pairs[f"{a} | {b}"] = {"states": int(both.sum()), "a_star_differs": int(differ.sum())}
    write_text(out, json.dumps({"weights": w.tolist(), "datasets": results, "pairs": pairs}, indent=1))


if __name__ == "__main__":
    typer.run(main)
