"""Cost of the attackers' lattice search per engine step (issue 17: the oracle forks 21 worlds
and rolls each out for T + tail steps, so the search runs tens of times per decision): the
search over every agent of the scene (before) against the attacker columns only (now), on a
safety-critical attacker scene of the suite, B worlds at once. Both give the same attacker rows
(tests/test_engine.py); this measures the rate.

    python -m bench.bench_attacker --seed 0
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import typer

from mpa.errors import MPAError


def _rate(fn, repeats: int) -> float:
    fn()  # warm up
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return repeats / (time.perf_counter() - t0)


def main(
    scene: str = typer.Option("A_straight_sc_attacker_410004", help="scene id or folder with an attacker"),
    worlds: int = typer.Option(21, min=1, max=256, help="B: the oracle's forks"),
    repeats: int = typer.Option(20, min=1, max=10_000, help="timed calls per variant"),
    seed: int = typer.Option(0, min=0, help="traffic seed of the worlds"),
    out: Path = Path("bench/results_attacker.json"),
) -> None:
    from mpa.scene.catalog import resolve_scene
    from mpa.scene.io import load_scene
    from mpa.sim.agents import ATTACKER, attacker_step
    from mpa.sim.engine import Engine
    from mpa.threads import configure

    configure(1)
    try:
        eng = Engine(load_scene(resolve_scene(scene)))
    except MPAError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    cols = np.flatnonzero(eng.ctx.agents.controller == ATTACKER)
    if not len(cols):
        typer.echo(f"error: {scene}: no attacker agent", err=True)
        raise typer.Exit(2)
    st = eng.reset(worlds, seed=seed)
    args = (eng.ctx.agents, st.agents, st.agent_valid, st.ego, eng.config.dt, 0.0)
    every = _rate(lambda: attacker_step(*args), repeats)
    only = _rate(lambda: attacker_step(*args, cols), repeats)
    step_rate = _rate(lambda: eng.step(st, np.zeros((worlds, 2))), repeats)
    result = {
        "scene": scene,
        "worlds": worlds,
        "agents": int(eng.ctx.agents.num_agents),
        "attackers": int(len(cols)),
        "search_every_agent_per_s": every,
        "search_attackers_only_per_s": only,
        "speedup": only / every,
        "engine_steps_per_s_now": step_rate,
        "command": "python -m bench.bench_attacker --seed 0",
    }
    out.write_text(json.dumps(result, indent=1) + "\n")
    typer.echo(json.dumps(result, indent=1))


if __name__ == "__main__":
    typer.run(main)
