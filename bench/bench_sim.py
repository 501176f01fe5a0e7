"""Simulation-core benchmarks (issue 2). Prints rates and ratios; writes bench/results_sim.json.

python -m bench.bench_sim --seed 0
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import typer

from bench.hugsim_loop_scorer import score as loop_score
from bench.scenes import busy_straight
from mpa.metrics.hugsim import score_episode
from mpa.records.hugsim_format import episode_from_hugsim
from mpa.sim.engine import Engine
from mpa.sim.tracker import ILQRTracker

REF = Path(__file__).resolve().parents[1] / "tests" / "data" / "hugsim_episodes" / "case4"


def _rate(fn, repeats: int) -> float:
    """Best-of-3 seconds per call (the machine is noisy; the best run is the least disturbed)."""
    fn()
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(repeats):
            fn()
        best = min(best, (time.perf_counter() - t0) / repeats)
    return best


def main(
    seed: int = typer.Option(0, help="random seed for the benchmark plans"), out: Path = Path("bench/results_sim.json")
) -> None:
    rng = np.random.default_rng(seed)
    eng = Engine(busy_straight(20))
    results = {}

    def plans_for(b):
        v = rng.uniform(4, 9, (b, 1, 1))
        return np.stack([np.arange(1, 7) * 0.5, np.zeros(6)], -1)[None] * [1, 0] * v + rng.normal(0, 0.05, (b, 6, 2))

    for b, key in ((1, "single_world"), (256, "batched_256")):
        plans = plans_for(b)
        state = {"s": eng.reset(b, seed=seed)}

        def step_plan(state=state, b=b, plans=plans):
            s = state["s"]
            if s.step[0] >= 150:
                s = eng.reset(b, seed=seed)
            state["s"], _ = eng.step_plans(s, plans)

        def step_ctrl(state=state, b=b):
            s = state["s"]
            if s.step[0] >= 150:
                s = eng.reset(b, seed=seed)
            state["s"], _ = eng.step(s, np.zeros((b, 2)))

        results[f"{key}_plan_world_steps_per_s"] = b / _rate(step_plan, 40)
        results[f"{key}_control_world_steps_per_s"] = b / _rate(step_ctrl, 40)

    tracker = ILQRTracker()
    p21 = plans_for(21)
    results["tracker_21_plans_ms"] = 1e3 * _rate(lambda: tracker.track(p21, 6.0, 0.0), 50)
    results["tracker_21_plans_numpy_ms"] = 1e3 * _rate(lambda: ILQRTracker(backend="numpy").track(p21, 6.0, 0.0), 3)

    ep = episode_from_hugsim(REF)
    ours = score_episode(ep).as_dict()
    loop = loop_score(ep)
    assert all(abs(ours[k] - loop[k]) < 1e-9 for k in ours), (ours, loop)
    results["score_200_frames_ms"] = 1e3 * _rate(lambda: score_episode(ep), 5)
    results["score_200_frames_shapely_loop_ms"] = 1e3 * _rate(lambda: loop_score(ep), 1)
    results["score_speedup_vs_loop"] = results["score_200_frames_shapely_loop_ms"] / results["score_200_frames_ms"]
    out.write_text(json.dumps(results, indent=1))
    for k, v in results.items():
        print(f"{k:<44} {v:12.2f}")


if __name__ == "__main__":
    typer.run(main)
