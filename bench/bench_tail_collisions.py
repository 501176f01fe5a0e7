"""What the braking check's fallback runs into: at each world's first fallback step that counts
as a collision, what it is (an agent, a static obstacle, or leaving the drivable area, which the
collision principle also counts), for agents the nearest one (ahead or behind in the ego frame,
its controller), the ego's speed and the step. Generates ltf's counterfactual data with
``--tail`` on a few training scenes and watches every fallback
(``mpa.counterfactual.returns.candidate_returns(observe=...)``).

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

    hits = []  # per first hit: fallback step, kind, the nearest agent's x in the ego frame, ego speed, its controller
    seen = np.zeros(0, bool)  # the worlds of the current call whose first hit is recorded

    def observe(engine, k, state, out):
        nonlocal seen
        if k == 0:  # a new candidate_returns call
            seen = np.zeros(len(out.rewards), bool)
        first = (out.rewards[:, Principle.COLLISION] < 0) & ~seen
        seen |= first
        for b in np.flatnonzero(first):
            kind = "agent" if out.collision_agent[b] else "static" if out.collision_static[b] else "off_road"
            rel = world_to_ego(state.agents[b : b + 1, :, :2], state.ego_pose[b : b + 1])[0]
            dist = np.where(state.agent_valid[b], np.hypot(rel[:, 0], rel[:, 1]), np.inf)
            j = int(np.argmin(dist)) if np.isfinite(dist).any() else -1
            ctrl = CONTROLLERS[int(engine.ctx.agents.controller[j])] if j >= 0 else ""
            x = float(rel[j, 0]) if j >= 0 else np.nan
            hits.append({"step": k, "kind": kind, "x": x, "speed": float(state.ego[b, 3]), "controller": ctrl})

    gen.candidate_returns = functools.partial(candidate_returns, observe=observe)  # the generator's reference
    dirs = train_scene_dirs(30)[:nominal] + train_scene_dirs(20, split="train_adversarial")[:adversarial]
    cfg = gen.GenerateConfig(base="ltf", horizon=5, beams=2, frame_stride=16, seed=seed, tail=tail)
    with tempfile.TemporaryDirectory() as tmp:
        gen.generate(dirs, Path(tmp) / "data", cfg, workers=1, make_agent=make_agent)
    agent = [h for h in hits if h["kind"] == "agent"]
    results = {
        "scenes": [d.name for d in dirs],
        "fallback_collisions": len(hits),
        "kinds": {k: sum(h["kind"] == k for h in hits) for k in ("agent", "static", "off_road")},
        "agent_ahead": sum(h["x"] >= 0 for h in agent),
        "agent_behind": sum(h["x"] < 0 for h in agent),
        "agent_controllers": {c: sum(h["controller"] == c for h in agent) for c in CONTROLLERS},
        "ego_speed_mean": float(np.mean([h["speed"] for h in hits])) if hits else None,
        "fallback_step_median": float(np.median([h["step"] for h in hits])) if hits else None,
    }
    print(json.dumps(results, indent=1))
    write_text(out, json.dumps(results, indent=1))


if __name__ == "__main__":
    typer.run(main)
