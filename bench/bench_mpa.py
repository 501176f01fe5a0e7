"""MPA decision latency (issue 7): one decision = base policy forward, K = 20 adapter samples
(10 DDIM steps), Q scoring of the 21 candidates (the samples and the base plan), selection;
cameras are rendered before (they are the observation, timed separately). Also the training times stored in the shipped checkpoints.

    python -m bench.bench_mpa --seed 0
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import typer

REPO = Path(__file__).resolve().parents[1]


def main(
    seed: int = typer.Option(0, help="seed"),
    repeats: int = typer.Option(30, help="decisions timed per agent"),
    out: Path = REPO / "bench" / "results_mpa.json",
) -> None:
    import torch

    from mpa.registry import BASELINES, make_agent
    from mpa.scene.catalog import resolve_scene
    from mpa.scene.io import load_scene
    from mpa.sim.engine import Engine

    torch.set_num_threads(1)
    scene = load_scene(resolve_scene("straight_lead"))
    engine = Engine(scene)
    state = engine.reset(1, seed=seed)
    results: dict = {"threads": 1, "scene": scene.id}
    for base in ("ad-mlp", "ltf", "vad"):
        agent = make_agent(f"mpa:{base}", seed=seed)
        agent.reset(engine, state)
        images, feats = agent.base.observe(engine, state, images=True)
        # time the decision, not the cameras
        agent.base.observe = lambda e, s, images=False, _i=images, _f=feats: (_i, _f)
        for _ in range(3):
            agent.act(engine, state)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            d = agent.act(engine, state)
            times.append(time.perf_counter() - t0)
        results[f"mpa:{base}"] = {
            "candidates": d.num_candidates,
            "ddim_steps": agent.adapter.denoiser.cfg.inference_steps,
            "decision_ms_median": 1e3 * float(np.median(times)),
            "decision_ms_p90": 1e3 * float(np.percentile(times, 90)),
        }
    from mpa.render.observer import SceneRenderer

    r = SceneRenderer(scene)
    t = []
    for _ in range(10):
        t0 = time.perf_counter()
        r.render(state.ego[0], state.agents[0], state.agent_valid[0], 48, 84)
        t.append(time.perf_counter() - t0)
    results["cameras_48x84_ms_median"] = 1e3 * float(np.median(t))
    training = {}
    for folder in [
        *(REPO / "assets" / "mpa").iterdir(),
        *(REPO / "assets" / "policies" / n for n in BASELINES),
    ]:
        cfg = folder / "config.json"
        if cfg.is_file():
            info = json.loads(cfg.read_text()).get("training", {})
            training[folder.name] = {
                "minutes": round(float(info.get("minutes", float("nan"))), 2),
                "epochs": info.get("epochs_run"),
                "examples": info.get("states") or info.get("transitions"),
            }
    results["training"] = training
    out.write_text(json.dumps(results, indent=1))
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    typer.run(main)
