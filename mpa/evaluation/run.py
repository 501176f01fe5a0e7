"""Run every (agent, scene, seed) episode of an evaluation, resumably.

    RESULTS/
      eval.json                               format, agents, scenes, seeds (checked on resume)
      episodes/AGENT/SCENE/seedS/             record (ours), hugsim/ (HUGSIM's format), metrics.json
      summary.json, tables.md, tables.csv     (``mpa.evaluation.tables``)

An episode's metrics.json is written last and atomically, so an interrupted run resumes by
skipping the episodes that have one."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

from mpa.errors import FormatError, InputError

FORMAT = "mpa-eval/1"
METRICS = ("rc", "nc", "dac", "ttc", "com", "hdscore")


@dataclass(frozen=True)
class EvalJob:
    agent: str
    scene: str
    path: str
    split: str
    seed: int
    max_steps: int = 200
    models: tuple[str, ...] = ()  # checkpoint folders searched before assets/ (scaling studies)


def safe_agent_dir(agent: str) -> str:
    return agent.replace(":", "_").replace("+", "_").replace("=", "")


def episode_dir(out: Path, job: EvalJob) -> Path:
    return Path(out) / "episodes" / safe_agent_dir(job.agent) / job.scene / f"seed{job.seed}"


def run_job(job: EvalJob, out: str) -> dict:
    """One episode (or its stored metrics when already done)."""
    import torch

    from mpa.agents import make_agent
    from mpa.config import SimConfig
    from mpa.records.atomic import write_text
    from mpa.records.hugsim_format import write_hugsim
    from mpa.scene.io import load_scene
    from mpa.sim.runner import run_episode

    folder = episode_dir(Path(out), job)
    done = folder / "metrics.json"
    if done.is_file():
        return json.loads(done.read_text())
    torch.set_num_threads(1)
    scene = load_scene(job.path)
    rec = run_episode(
        scene,
        make_agent(job.agent, seed=job.seed, models=job.models),
        job.seed,
        SimConfig(max_steps=job.max_steps),
        job.agent,
    )
    rec.save(folder / "record")
    write_hugsim(folder / "hugsim", rec.hugsim_frames(), rec.arrays["ground_points"], rec.arrays["obstacle_points"])
    row = {
        **asdict(job),
        "models": list(job.models),
        **rec.meta["metrics"],
        "termination": rec.meta["termination"],
        "steps": rec.num_steps,
    }
    write_text(done, json.dumps(row))
    return row


def check_agents(agents: list[str], models: tuple[str, ...] = ()) -> None:
    """Every agent name resolves and its checkpoints load, before any episode runs."""
    from mpa.agents import make_agent

    for a in agents:
        try:
            make_agent(a, models=models)
        except KeyError as exc:
            raise InputError(str(exc).strip("'\"")) from exc


def plan_jobs(
    agents: list[str], scenes: list[tuple[str, str, str]], seeds: list[int], max_steps: int, models: tuple = ()
) -> list[EvalJob]:
    models = tuple(str(m) for m in models)
    return [
        EvalJob(a, sid, path, split, s, max_steps, models) for a in agents for sid, path, split in scenes for s in seeds
    ]


def evaluate(
    agents: list[str],
    scenes: list[tuple[str, str, str]],
    seeds: list[int],
    out: Path,
    workers: int = 1,
    ray_address: str | None = None,
    max_steps: int = 200,
    progress: Callable[[dict], None] | None = None,
    models: tuple = (),
) -> list[dict]:
    """All episodes; returns their metric rows in job order. ``models``: checkpoint folders
    searched before assets/ (agent options ``adapter=NAME`` / ``value=NAME``)."""
    from mpa.records.atomic import write_text

    if not agents or not scenes or not seeds:
        raise InputError("an evaluation needs at least one agent, one scene and one seed")
    check_agents(agents, tuple(str(m) for m in models))
    out = Path(out)
    spec = {"format": FORMAT, "max_steps": max_steps}
    meta_path = out / "eval.json"
    if meta_path.is_file():
        try:
            old = json.loads(meta_path.read_text())
        except json.JSONDecodeError as exc:
            raise FormatError(meta_path, None, f"not JSON ({exc})") from exc
        if old.get("format") != FORMAT:
            raise FormatError(
                meta_path, "format", f"results of another version ({old.get('format')!r}, want {FORMAT!r})"
            )
        if old.get("max_steps") != max_steps:
            raise FormatError(meta_path, "max_steps", f"{old.get('max_steps')} in the folder, {max_steps} asked")
    out.mkdir(parents=True, exist_ok=True)
    write_text(meta_path, json.dumps({**spec, "agents": agents, "seeds": seeds, "scenes": [s[0] for s in scenes]}))
    jobs = plan_jobs(agents, scenes, seeds, max_steps, models)
    from mpa.parallel import run_tasks

    rows = run_tasks(run_job, jobs, str(out), workers=workers, ray_address=ray_address, progress=progress)
    return rows
