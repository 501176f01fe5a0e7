"""Evaluation throughput (issue 15): batched episodes, workers, a busy machine.

Three measurements, each in fresh processes (so model loading, imports and the JIT cache are
paid as a user pays them), results in bench/results_eval.json:

* ``decision``: the mean decision time (the agent's ``act``) per world-step of ``mpa:ltf`` and
  ``ltf`` with B = 1 and B = 8 worlds of the straight demo scene (steps 2..N, after warm-up).
* ``cli``: ``mpa eval`` of 4 episodes (the straight demo scene, 4 seeds: one batch of 4 worlds)
  against 4 separate ``mpa sim run`` calls of the same episodes; wall time of the commands.
* ``throughput``: episodes per hour of ``mpa eval`` (2 demo scenes x 8 seeds) for each agent,
  batch 1 / 8, 1 / 2 workers, on a quiet machine and beside one busy process (a Python loop
  burning a core), and the projected wall time of the full benchmark (every split of the suite,
  3 seeds, every agent of the main and ablation tables, 200-step episodes: an upper bound, the
  step limit) from the measured world-steps per hour.

    python -m bench.bench_eval --seed 0                       # all three
    python -m bench.bench_eval --seed 0 --part decision --steps 12
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import typer

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results_eval.json"
BURN = "import time\nend = time.time() + {s}\nwhile time.time() < end:\n    pass\n"
DEMO = ("straight_lead", "intersection_left")


def act_times(scene, agent: str, seeds: list[int], steps: int, models=(), clock=time.perf_counter) -> list[float]:
    """``clock`` time of each of ``steps`` decisions (``act``) of ``agent`` driving the worlds
    ``seeds`` of the scene loaded from folder ``scene``, each decision's plans then stepped."""
    from mpa.registry import make_agent
    from mpa.scene.io import load_scene
    from mpa.sim.engine import Engine

    engine = Engine(load_scene(scene))
    state = engine.reset_worlds(seeds)
    driver = make_agent(agent, seed=seeds[0], models=tuple(models))
    driver.reset(engine, state, seeds=seeds)
    times = []
    for _ in range(steps):
        t0 = clock()
        decision = driver.act(engine, state)
        times.append(clock() - t0)
        state = engine.step_plans(state, decision.plan)[0]
    return times


def _decision_child(agent: str, batch: int, steps: int, seed: int) -> dict:
    """In this process: mean act() time per world-step over steps 2..steps."""
    from mpa.threads import configure

    configure()
    import numpy as np

    from mpa.scene.catalog import resolve_scene

    times = act_times(resolve_scene(DEMO[0]), agent, [seed + i for i in range(batch)], steps)
    per_world = float(np.mean(times[2:])) / batch
    return {"agent": agent, "batch": batch, "ms_per_world_step": 1e3 * per_world}


def _run(cmd: list[str], busy: int = 0) -> float:
    """Wall time of a command, beside ``busy`` core-burning processes."""
    burners = [subprocess.Popen([sys.executable, "-c", BURN.format(s=3600)]) for _ in range(busy)]
    try:
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, cwd=REPO, stdout=subprocess.DEVNULL)
        return time.perf_counter() - t0
    finally:
        for p in burners:
            p.kill()


def _child(*args: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-m", "bench.bench_eval", "child", *args], check=True, cwd=REPO, capture_output=True, text=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def decision(agents: list[str], steps: int, seed: int) -> list[dict]:
    rows = []
    for agent in agents:
        for batch in (1, 8):
            rows.append(_child(agent, str(batch), str(steps), str(seed)))
            print(json.dumps(rows[-1]), file=sys.stderr)
    return rows


def cli(agent: str, steps: int, seed: int) -> dict:
    """4 episodes of the straight demo scene (seeds seed..seed+3): 4 ``mpa sim run`` calls against
    one ``mpa eval`` (which runs them as one batch of 4 worlds)."""
    import shutil

    mpa = [sys.executable, "-m", "mpa.cli"]
    seeds = [str(s) for s in range(seed, seed + 4)]
    with tempfile.TemporaryDirectory() as tmp:
        shutil.copytree(REPO / "scenes" / "demo" / DEMO[0], f"{tmp}/scenes/{DEMO[0]}")
        separate = sum(
            _run(
                [*mpa, "sim", "run", "--agent", agent, "--scene", DEMO[0], "--seed", s, "--max-steps", str(steps)]
                + ["--out", f"{tmp}/run{s}"]
            )
            for s in seeds
        )
        batched = _run(
            [*mpa, "eval", "--agents", agent, "--scenes", f"{tmp}/scenes", "--seeds", *seeds]
            + ["--max-steps", str(steps), "--out", f"{tmp}/eval"]
        )
    row = {"agent": agent, "episodes": 4, "steps": steps, "separate_s": separate, "eval_s": batched}
    row["throughput_ratio"] = separate / batched
    print(json.dumps(row), file=sys.stderr)
    return row


#: (agent, busy, workers, batch) of the throughput table: every setting quiet for mpa:ltf and
#: ltf, and beside a busy process for the batched settings
SETTINGS = [
    *[(a, 0, w, b) for a in ("mpa:ltf", "ltf") for w in (1, 2) for b in (1, 8)],
    *[(a, 1, w, 8) for a in ("mpa:ltf", "ltf") for w in (1, 2)],
    ("mpa:ltf", 1, 1, 1),
]


def throughput(steps: int, seed: int, done: list[dict], save) -> list[dict]:
    """The settings not in ``done`` yet, each saved as it finishes (the run resumes)."""
    mpa = [sys.executable, "-m", "mpa.cli"]
    seeds = [str(s) for s in range(seed, seed + 8)]
    rows = list(done)
    have = {(r["agent"], r["busy"], r["workers"], r["batch"]) for r in rows}
    for agent, busy, workers, batch in SETTINGS:
        if (agent, busy, workers, batch) in have:
            continue
        with tempfile.TemporaryDirectory() as tmp:
            cmd = [*mpa, "eval", "--agents", agent, "--scenes", str(REPO / "scenes" / "demo")]
            cmd += ["--seeds", *seeds, "--max-steps", str(steps), "--out", f"{tmp}/e"]
            cmd += ["--workers", str(workers), "--batch", str(batch)]
            wall = _run(cmd, busy)
            rows_done = [json.loads(p.read_text()) for p in Path(tmp).glob("e/episodes/*/*/*/metrics.json")]
        world_steps = sum(int(r["steps"]) for r in rows_done)
        row = {
            "agent": agent,
            "busy": busy,
            "workers": workers,
            "batch": batch,
            "episodes": len(rows_done),
            "world_steps": world_steps,
            "wall_s": wall,
            "episodes_per_hour": 3600 * len(rows_done) / wall,
            "world_steps_per_hour": 3600 * world_steps / wall,
        }
        rows.append(row)
        save(rows)
        print(json.dumps(row), file=sys.stderr)
    return rows


def projection(rows: list[dict]) -> dict:
    """Wall time of the full benchmark's main + ablation tables from measured rates (quiet
    machine, the best batch / workers setting): 200-step episodes, every suite scene of the
    tables' splits, 3 seeds for the main table and the ablations' own seeds (1)."""
    from mpa.evaluation.benchmark import BenchmarkConfig
    from mpa.evaluation.presets import PRESETS
    from mpa.scene.catalog import list_scenes

    per_split: dict[str, int] = {}
    for e in list_scenes():
        per_split[e["split"]] = per_split.get(e["split"], 0) + 1
    cfg = BenchmarkConfig()
    rate = {}
    for r in rows:
        if r["busy"] == 0:
            kind = "mpa" if r["agent"].startswith("mpa:") else "policy"
            key = (kind, r["workers"], r["batch"])
            rate[key] = r["world_steps_per_hour"]
    out = {}
    for workers, batch in ((1, 1), (2, 1), (2, 8)):
        if ("mpa", workers, batch) not in rate or ("policy", workers, batch) not in rate:
            continue
        hours = 0.0
        for part, seeds in (("main", cfg.seeds), ("ablations", cfg.ablation_seeds)):
            p = PRESETS[part]
            scenes = sum(per_split.get(s, 0) for s in p["splits"])
            for agent in p["agents"]():
                kind = "mpa" if agent.startswith("mpa:") or agent.startswith("oracle:") else "policy"
                hours += scenes * len(seeds) * 200 / rate[(kind, workers, batch)]
        out[f"workers={workers},batch={batch}"] = {"hours": hours}
    out["scenes_per_split"] = per_split
    return out


app = typer.Typer(add_completion=False)


@app.command()
def main(
    seed: int = typer.Option(0, help="first episode seed"),
    part: list[str] = typer.Option(["decision", "cli", "throughput"], help="decision, cli, throughput"),
    steps: int = typer.Option(30, help="steps per episode (decision: steps timed)"),
    child: list[str] = typer.Option(None, hidden=True),
) -> None:
    results = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}
    results["machine"] = {"cpus": os.cpu_count(), "platform": platform.platform()}
    agents = ["mpa:ltf", "ltf"]
    if "decision" in part:
        results["decision"] = {"steps": steps, "rows": decision(agents, max(steps, 6), seed)}
    if "cli" in part:
        results["cli"] = cli("mpa:ltf", steps, seed)
    results["command"] = "python -m bench.bench_eval " + " ".join(sys.argv[1:])

    def save(rows=None) -> None:
        if rows is not None:
            results["throughput"] = {"steps": steps, "rows": rows, "projection": projection(rows)}
        RESULTS.write_text(json.dumps(results, indent=1) + "\n")

    if "throughput" in part:
        old = results.get("throughput", {})
        done = old.get("rows", []) if old.get("steps") == steps else []
        save(throughput(steps, seed, done, save))
    save()
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "child":
        agent, batch, steps, seed = sys.argv[2:6]
        print(json.dumps(_decision_child(agent, int(batch), int(steps), int(seed))))
    else:
        app()
