"""What the braking check's fallback collides with: at each world's first colliding fallback step,
the agent nearest the ego (ahead or behind in the ego frame, its controller), the ego's speed and the
step. Generates ltf's counterfactual data with ``--tail`` on a few training scenes and watches
every fallback (``mpa.counterfactual.returns.candidate_returns(observe=...)``).

    python -m bench.bench_tail_collisions --nominal 4 --adversarial 3 --seed 0
"""

from __future__ import annotations

import functools
import json
import tempfile
from pathlib import Path

import numpy as np
import typer

REPO = Path(__file__).resolve().parents[1]


def main(
    nominal: int = typer.Option(4, min=0, help="training scenes (spread over the split)"),
    adversarial: int = typer.Option(3, min=0, help="train_adversarial scenes"),
    tail: int = typer.Option(28, min=1, help="fallback steps"),
    seed: int = typer.Option(0, help="seed of the data generation"),
    out: Path = typer.Option(REPO / "bench" / "results_tail_collisions.json", help="where the numbers go"),
) -> None:
    import mpa.counterfactual.generate as gen
    from mpa.counterfactual.returns import candidate_returns
    from mpa.evaluation.studies import train_scene_dirs
    from mpa.geometry import world_to_ego
    from mpa.registry import make_agent
    from mpa.sim.agents import CONTROLLERS
    from mpa.sim.rewards import Principle
    from mpa.storage.atomic import write_text

    hits = []  # (fallback step, x, y of the nearest agent in the ego frame, ego speed, controller)

    seen = np.zeros(0, bool)  # the worlds of the current call that have collided already

    def observe(engine, k, state, rewards):
        nonlocal seen
        if k == 0:  # a new candidate_returns call
            seen = np.zeros(len(rewards), bool)
        first = (rewards[:, Principle.COLLISION] < 0) & ~seen  # each world's first fallback collision
        seen |= first
        for b in np.flatnonzero(first):
            rel = world_to_ego(state.agents[b : b + 1, :, :2], state.ego_pose[b : b + 1])[0]
            dist = np.where(state.agent_valid[b], np.hypot(rel[:, 0], rel[:, 1]), np.inf)
            j = int(np.argmin(dist))
            hits.append((k, rel[j, 0], rel[j, 1], state.ego[b, 3], int(engine.ctx.agents.controller[j])))

    gen.candidate_returns = functools.partial(candidate_returns, observe=observe)  # the generator's reference
    dirs = train_scene_dirs(30)[:nominal] + train_scene_dirs(20, split="train_adversarial")[:adversarial]
    cfg = gen.GenerateConfig(base="ltf", horizon=5, beams=2, frame_stride=16, seed=seed, tail=tail)
    with tempfile.TemporaryDirectory() as tmp:
        gen.generate(dirs, Path(tmp) / "data", cfg, workers=1, make_agent=make_agent)
    h = np.array(hits, float).reshape(-1, 5)
    results = {
        "scenes": [d.name for d in dirs],
        "fallback_collisions": len(h),
        "nearest_agent_ahead": float((h[:, 1] >= 0).mean()),
        "nearest_agent_behind": float((h[:, 1] < 0).mean()),
        "ego_speed_mean": float(h[:, 3].mean()),
        "fallback_step_median": float(np.median(h[:, 0])),
        "controllers": {CONTROLLERS[int(c)]: int((h[:, 4] == c).sum()) for c in np.unique(h[:, 4])},
    }
    print(json.dumps(results, indent=1))
    write_text(out, json.dumps(results, indent=1))


if __name__ == "__main__":
    typer.run(main)
