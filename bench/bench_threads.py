"""Thread oversubscription (issue 15): wall time of one ``mpa:ltf`` episode on a quiet machine
and beside busy processes, with the old thread setup (torch and numba defaults: GNU OpenMP
pools that spin after each parallel region) and the new one (``mpa.threads.configure``).

Each episode runs in a fresh process (the OpenMP runtime reads its environment once, at load);
the time is that of ``run_episode`` (imports, model loading and JIT cache loading excluded).
The busy processes are plain Python loops burning one core each, bounded in time and killed
at the end. Results: bench/results_threads.json.

    python -m bench.bench_threads --seed 0
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import typer

REPO = Path(__file__).resolve().parents[1]
#: the variables configure() sets; the "old" setup removes them (what the code did before)
THREAD_ENV = (
    "OMP_WAIT_POLICY",
    "GOMP_SPINCOUNT",
    "KMP_BLOCKTIME",
    "NUMBA_THREADING_LAYER",
    "OMP_NUM_THREADS",
    "NUMBA_NUM_THREADS",
    "MPA_THREADS",
    "MPA_THREADS_SET",
)
#: setup -> (configure() or not, extra environment)
SETUPS = {
    "old": (False, {}),
    "new": (True, {}),
    "new-workqueue": (True, {"NUMBA_THREADING_LAYER": "workqueue"}),
    "new-1thread": (True, {"MPA_THREADS": "1"}),
    "old+passive": (False, {"OMP_WAIT_POLICY": "PASSIVE"}),
    "old+spin1k": (False, {"GOMP_SPINCOUNT": "1000"}),
    "old+spin10k": (False, {"GOMP_SPINCOUNT": "10000"}),
    "old+spin30k": (False, {"GOMP_SPINCOUNT": "30000"}),
    "old+workqueue": (False, {"NUMBA_THREADING_LAYER": "workqueue"}),
}
BURN = "import time\nend = time.time() + {s}\nwhile time.time() < end:\n    pass\n"


def episode(setup: str, agent: str, scene: str, max_steps: int, seed: int) -> dict:
    """One episode in this process (the child side of :func:`timed`)."""
    if SETUPS[setup][0]:
        from mpa.threads import configure

        configure()
    from mpa.config import SimConfig
    from mpa.episodes.runner import run_episode
    from mpa.registry import make_agent
    from mpa.scene.catalog import resolve_scene
    from mpa.scene.io import load_scene
    from mpa.threads import threads_now

    sc = load_scene(resolve_scene(scene))
    driver = make_agent(agent, seed=seed)
    t0 = time.perf_counter()
    rec = run_episode(sc, driver, seed=seed, config=SimConfig(max_steps=max_steps), agent_name=agent)
    seconds = time.perf_counter() - t0
    return {"seconds": seconds, "steps": int(rec.num_steps), "threads": threads_now()}


def timed(setup: str, agent: str, scene: str, max_steps: int, seed: int, timeout: float) -> dict:
    """One episode in a fresh process with ``setup``'s environment."""
    env = {k: v for k, v in os.environ.items() if k not in THREAD_ENV}
    env.update(SETUPS[setup][1])
    code = (
        "import json, sys\nfrom bench.bench_threads import episode\n"
        f"print('RESULT', json.dumps(episode({setup!r}, {agent!r}, {scene!r}, {max_steps}, {seed})))\n"
    )
    t0 = time.perf_counter()
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout, check=True
    )
    wall = time.perf_counter() - t0
    line = [x for x in out.stdout.splitlines() if x.startswith("RESULT ")][-1]
    return {**json.loads(line[len("RESULT ") :]), "process_seconds": wall}


def load() -> dict:
    """What else ran: the load average and the busiest other processes."""
    ps = subprocess.run(["ps", "-eo", "pcpu,args", "--sort=-pcpu"], capture_output=True, text=True).stdout
    top = [line.strip()[:120] for line in ps.splitlines()[1:6] if line.strip()]
    return {"loadavg": list(os.getloadavg()), "top": top}


def main(
    seed: int = typer.Option(0, help="episode seed"),
    agent: str = typer.Option("mpa:ltf", help="agent"),
    scene: str = typer.Option("straight_lead", help="scene"),
    max_steps: int = typer.Option(20, help="episode length"),
    repeats: int = typer.Option(2, help="episodes per (setup, condition)"),
    busy: int = typer.Option(2, help="busy processes beside the episode"),
    setups: list[str] = typer.Option(
        ["old", "new", "new-workqueue", "new-1thread"], "--setup", help=f"setups among {list(SETUPS)}"
    ),
    timeout: float = typer.Option(900.0, help="seconds one episode may take"),
    out: Path = REPO / "bench" / "results_threads.json",
) -> None:
    for s in setups:
        if s not in SETUPS:
            raise typer.BadParameter(f"--setup {s!r}: one of {list(SETUPS)}")
    timed(setups[0], agent, scene, 2, seed, timeout)  # warm the JIT cache and the disk cache
    results: dict = {
        "agent": agent,
        "scene": scene,
        "max_steps": max_steps,
        "seed": seed,
        "busy_processes": busy,
        "cores": len(os.sched_getaffinity(0)),
        "machine": platform.processor() or platform.machine(),
        "load_before": load(),
        "runs": {},
    }
    burners: list[subprocess.Popen] = []
    try:
        for condition in ("quiet", "busy"):
            for rep in range(repeats):
                for s in setups:  # interleaved, so a change of the machine's load hits every setup alike
                    if condition == "busy":
                        burners = [
                            subprocess.Popen([sys.executable, "-c", BURN.format(s=timeout)]) for _ in range(busy)
                        ]
                        time.sleep(0.5)
                    try:
                        r = timed(s, agent, scene, max_steps, seed, timeout)
                    finally:
                        for p in burners:
                            p.kill()
                            p.wait()
                        burners = []
                    r["load"] = load()
                    results["runs"].setdefault(s, {}).setdefault(condition, []).append(r)
                    print(f"{condition:5s} {s:14s} rep {rep}: {r['seconds']:.2f} s", flush=True)
    finally:
        for p in burners:
            p.kill()
            p.wait()
    summary = {}
    for s, by in results["runs"].items():
        quiet = float(np.median([r["seconds"] for r in by.get("quiet", [])]))
        busy_s = float(np.median([r["seconds"] for r in by.get("busy", [])]))
        summary[s] = {"quiet_s": quiet, "busy_s": busy_s, "busy_over_quiet": busy_s / quiet}
    results["summary"] = summary
    results["load_after"] = load()
    out.write_text(json.dumps(results, indent=1))
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    typer.run(main)
