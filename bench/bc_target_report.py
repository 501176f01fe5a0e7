"""What the imitation baselines imitate: a* (the best safe candidate of each state under the
run's weights, ``mpa.method.data.per_state``) against the base plan stored with the state, on
the states `bc-safe` trains on. Along-track and lateral offsets of the final waypoint, each
plan's lateral offset from the route there (the route from the state's own landmarks), and the
weighted-return gap a* has over the base plan.

    python -m bench.bc_target_report --data out/r3/data/ad-mlp --data out/r3/data/ltf \
        --data out/r3/data/vad [--weights 0.25,1,20,1] [--out bench/results_bc_targets.json]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import typer

from mpa.policies.features import EGO_DIM, LANDMARKS

LANDMARK_START = EGO_DIM - 2 * LANDMARKS  # the route points ahead close the ego features


def lateral_from_route(points: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
    """(S,) the lateral (ego y) offset of ``points`` (S, 2) from the route, the route being the
    ego's position followed by its landmarks (S, L, 2), linear in x between them and held
    constant beyond the last (as ``np.interp``)."""
    route = np.concatenate([np.zeros((len(points), 1, 2)), landmarks], 1)
    order = np.argsort(route[..., 0], axis=1)
    xs = np.take_along_axis(route[..., 0], order, 1)
    ys = np.take_along_axis(route[..., 1], order, 1)
    x = np.clip(points[:, 0], xs[:, 0], xs[:, -1])
    hi = np.clip((xs < x[:, None]).sum(1), 1, xs.shape[1] - 1)
    x0, x1 = np.take_along_axis(xs, hi[:, None] - 1, 1)[:, 0], np.take_along_axis(xs, hi[:, None], 1)[:, 0]
    y0, y1 = np.take_along_axis(ys, hi[:, None] - 1, 1)[:, 0], np.take_along_axis(ys, hi[:, None], 1)[:, 0]
    t = np.where(x1 > x0, (x - x0) / np.maximum(x1 - x0, 1e-9), 0.0)
    return points[:, 1] - (y0 + t * (y1 - y0))


def target_report(data: dict, weights) -> dict:
    """The statistics (metres, weighted-return units) over the states with a safe a*."""
    from mpa.method.data import per_state

    table = per_state(data, np.asarray(weights, float))
    keep = np.flatnonzero(table["best_safe"])
    best, base = table["best"][keep], table["base_plan"][keep]
    final = best[:, -1] - base[:, -1]
    marks = data["state_features"][keep, LANDMARK_START : LANDMARK_START + 2 * LANDMARKS].reshape(-1, LANDMARKS, 2)
    pct = (5, 25, 50, 75, 95)

    def q(v) -> dict:
        return {f"p{p}": round(float(x), 2) for p, x in zip(pct, np.percentile(v, pct))}

    # the gap: a*'s weighted return over that of the stored transition that is the base plan
    s, w = data["state"], np.asarray(weights, float)
    unsafe = data["collided"] | (data["returns"][:, 2] < 0)
    total = np.where(unsafe, -np.inf, data["returns"] @ w)
    order = np.lexsort((-total, s))
    first = order[np.unique(s[order], return_index=True)[1]]  # each state's a* transition
    is_base = np.abs(data["plan"] - data["base_plan"]).max((1, 2)) < 0.05
    base_total = np.full(len(table["best_safe"]), np.nan)
    base_total[s[is_base]] = np.where(np.isfinite(total[is_base]), total[is_base], np.nan)
    gap = total[first] - base_total[s[first]]
    gap = gap[np.isfinite(gap)]
    return {
        "states": int(len(table["best_safe"])),
        "states_with_safe_a_star": int(len(keep)),
        "base_plan_safe_share": round(float(table["base_safe"][table["has_transitions"]].mean()), 4),
        "a_star_is_the_base_plan_share": round(float((np.abs(best - base).max((1, 2)) < 0.05).mean()), 4),
        "final_waypoint_distance_m": {
            "mean": round(float(np.linalg.norm(final, axis=1).mean()), 2),
            **q(np.linalg.norm(final, axis=1)),
        },
        "final_waypoint_along_track_m": q(final[:, 0]),
        "final_waypoint_lateral_m": q(final[:, 1]),
        "plan_length_m": {
            "a_star": round(float(np.linalg.norm(best[:, -1], axis=1).mean()), 2),
            "base": round(float(np.linalg.norm(base[:, -1], axis=1).mean()), 2),
        },
        "lateral_from_route_at_final_m": {
            "a_star": q(lateral_from_route(best[:, -1], marks)),
            "base": q(lateral_from_route(base[:, -1], marks)),
        },
        "weighted_return_gap_over_base_plan": q(gap),
    }


def main(
    data: list[Path] = typer.Option(..., help="counterfactual data folders (those the baselines train on)"),
    weights: str = typer.Option("0.25,1,20,1", help="the a* weights route,dist,collision,speed (the run's)"),
    out: Path = typer.Option(Path("bench/results_bc_targets.json"), help="where the statistics go"),
    seed: int = typer.Option(0, help="unused: no randomness (kept for the CLI rule)"),
) -> None:
    from mpa.errors import MPAError
    from mpa.method.data import load_counterfactual
    from mpa.sim.rewards import check_weights
    from mpa.storage.atomic import write_text

    try:
        report = target_report(load_counterfactual(data), check_weights(weights.split(","), "--weights"))
    except (MPAError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise typer.Exit(2) from None
    report = {"command": f"python -m bench.bc_target_report {' '.join(f'--data {d}' for d in data)}", **report}
    write_text(out, json.dumps(report, indent=1))
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    from mpa.threads import configure

    configure(1)
    typer.run(main)
