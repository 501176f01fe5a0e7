"""Whether the adapter's samples can brake where braking is what a* does: on the states of a
counterfactual dataset where the base plan is unsafe (it collides or is doomed within the
horizon) and a* is safe, how far each of K samples goes in the plan's 3 s against the base plan
(the distance to its last waypoint, as a ratio), beside the same ratio of a* (chosen as the
adapter's training chooses it: ``per_state`` with the a* weights).

    python -m bench.bench_adapter_braking --adapter out/r3/models/adapter-ltf --data out/r3/data/ltf \
        --data out/cfa_val_r3 --seed 0
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import typer

REPO = Path(__file__).resolve().parents[1]
QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)


def distance_ratio(plans: np.ndarray, base_plan: np.ndarray) -> np.ndarray:
    """plans (..., H, 2) against base_plan (B, H, 2) with plans' leading dim B: the distance to
    the last waypoint over the base plan's (floored at 0.5 m, a base plan that stands)."""
    base = np.maximum(np.linalg.norm(base_plan[:, -1], axis=-1), 0.5)
    shape = (len(base),) + (1,) * (plans.ndim - 3)
    return np.linalg.norm(plans[..., -1, :], axis=-1) / base.reshape(shape)


def summary(ratio: np.ndarray) -> dict:
    """Quantiles of every ratio and the share below one half (a hard brake in 3 s)."""
    return {
        "quantiles": dict(zip(map(str, QUANTILES), np.quantile(ratio, QUANTILES).round(3).tolist())),
        "share_below_half": float((ratio < 0.5).mean()),
    }


def main(
    adapter: Path = typer.Option(..., help="an adapter checkpoint folder"),
    data: list[Path] = typer.Option(..., "--data", help="counterfactual datasets of its base (repeat)"),
    samples: int = typer.Option(20, help="K samples per state"),
    states: int = typer.Option(200, help="at most this many states per dataset (the first ones)"),
    weights: str = typer.Option("0.25,1,20,1", help="a* weights route,dist,collision,speed"),
    seed: int = typer.Option(0, help="the samples' noise"),
    out: Path = typer.Option(REPO / "bench" / "results_adapter_braking.json", help="where the numbers go"),
) -> None:
    from mpa import threads

    threads.configure(1)
    import torch

    from mpa.method.checkpoint import load_model
    from mpa.method.data import load_counterfactual, per_state
    from mpa.method.train import _base_policy, base_encoding
    from mpa.sim.rewards import check_weights
    from mpa.storage.atomic import write_text

    w = np.asarray(check_weights(weights.split(","), "--weights"))
    model = load_model(adapter, "adapter", device="cpu").eval()
    policy, _ = _base_policy(model.cfg.base)
    results = {}
    for d in data:
        cf = load_counterfactual([d])
        table = per_state(cf, w)
        idx = np.flatnonzero(table["has_transitions"] & ~table["base_safe"] & table["best_safe"])[:states]
        if len(idx) == 0:
            results[str(d)] = {"states": 0}
            continue
        latent, bp = base_encoding(policy, cf["state_images"][idx], cf["state_features"][idx])
        ego = torch.as_tensor(cf["state_features"][idx])
        gen = [torch.Generator().manual_seed(seed * 100_003 + int(i)) for i in idx]  # one stream per state
        plans = model.sample(torch.as_tensor(latent), ego, torch.as_tensor(bp), samples, generator=gen).numpy()
        ratio = distance_ratio(plans, bp)  # (S, K)
        a_star = distance_ratio(table["best"][idx], bp)
        hard = a_star < 0.5
        results[str(d)] = {
            "states": int(len(idx)),
            "a_star": summary(a_star),
            "samples": summary(ratio),
            "states_with_a_sample_below_half": float((ratio.min(1) < 0.5).mean()),
            "where_a_star_below_half": {
                "states": int(hard.sum()),
                "states_with_a_sample_below_half": float((ratio[hard].min(1) < 0.5).mean()) if hard.any() else None,
                "median_smallest_sample": float(np.median(ratio[hard].min(1))) if hard.any() else None,
            },
        }
        print(d, json.dumps(results[str(d)]))
    write_text(
        out, json.dumps({"adapter": str(adapter), "samples": samples, "seed": seed, "results": results}, indent=1)
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    typer.run(main)
