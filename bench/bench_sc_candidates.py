"""What an oracle's candidates held when a hazard came: for each recorded episode of an oracle
agent (``mpa sim run --agent oracle:...``: its records hold every candidate's true values), the
step where the first candidate turns unsafe (true collision value below 0) and the step where
the last safe one is gone, with the candidates' speeds then: the distance to each plan's last
waypoint (3 s ahead) over the ego's speed x 3 s, so 1 is holding the speed and 0 a stop.

    python -m bench.bench_sc_candidates --records out/sc-rec/oracle-mpa --seed 0 \
        --out bench/results_sc_candidates_oracle_mpa.json

``--steps`` adds each episode's step by step course: the ego's speed, how many candidates are
unsafe, and the chosen and the slowest candidate's ratio (how a safe set shrinks).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import typer

REPO = Path(__file__).resolve().parents[1]
PLAN_SECONDS = 3.0  # H = 6 waypoints at 0.5 s
UNSAFE = -1e-6  # a true collision value below this: the candidate collides (or is doomed)


def speed_ratio(candidates: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """candidates (T, K, H, 2), ego speed (T,) -> (T, K): each plan's distance to its last
    waypoint over the distance at the current speed (floored at 1 m/s)."""
    hold = np.maximum(speed, 1.0) * PLAN_SECONDS
    return np.linalg.norm(candidates[:, :, -1], axis=-1) / hold[:, None]


def hazard_steps(collision_q: np.ndarray) -> tuple[int | None, int | None]:
    """collision_q (T, K) true collision values (NaN: not computed): the first step with an
    unsafe candidate and the first step with no safe one (None where there is none)."""
    known = ~np.isnan(collision_q)
    unsafe = known & (collision_q < UNSAFE)
    some = np.flatnonzero(unsafe.any(1))
    none_safe = np.flatnonzero(known.any(1) & ~(known & ~unsafe).any(1))
    return (int(some[0]) if len(some) else None, int(none_safe[0]) if len(none_safe) else None)


def step_table(arrays: dict) -> list[dict]:
    """Per step of one record: the ego's speed, the number of unsafe candidates (true collision
    value below 0) of all, the chosen candidate's collision value and ratio (None where the
    base plan was driven) and the slowest candidate's ratio."""
    ratio = speed_ratio(arrays["candidates"], arrays["ego_state"][:, 3])
    q = arrays["candidate_q_true"][:, :, 2]
    unsafe = (q < UNSAFE).sum(1)
    return [
        {
            "step": t,
            "speed": float(arrays["ego_state"][t, 3]),
            "unsafe": int(unsafe[t]),
            "candidates": int(q.shape[1]),
            "chosen_collision": float(q[t, k]) if k >= 0 else None,
            "chosen_ratio": float(ratio[t, k]) if k >= 0 else None,
            "min_ratio": float(ratio[t].min()),
        }
        for t, k in enumerate(arrays["chosen"].astype(int))
    ]


def episode_summary(arrays: dict) -> dict:
    """The hazard steps of one record and the candidates' speed ratios at them."""
    ratio = speed_ratio(arrays["candidates"], arrays["ego_state"][:, 3])
    first, gone = hazard_steps(arrays["candidate_q_true"][:, :, 2])
    out = {"steps": int(len(ratio)), "first_unsafe_step": first, "no_safe_step": gone}
    for name, t in (("at_first_unsafe", first), ("before_no_safe", None if gone in (None, 0) else gone - 1)):
        if t is not None:
            k = int(arrays["chosen"][t])  # -1: the base plan was driven, not a candidate
            out[name] = {"min_ratio": float(ratio[t].min()), "chosen_ratio": float(ratio[t, k]) if k >= 0 else None}
    return out


def main(
    records: Path = typer.Option(..., help="a folder of `mpa sim run` output folders (one per scene)"),
    seed: int = typer.Option(0, help="unused: the summary is deterministic (kept for the CLI rule)"),
    out: Path = typer.Option(REPO / "bench" / "results_sc_candidates.json", help="where the numbers go"),
    steps: bool = typer.Option(False, help="also write each episode's step by step course"),
) -> None:
    from safetensors.numpy import load_file

    from mpa.storage.atomic import write_text

    episodes = {}
    for folder in sorted(p for p in records.iterdir() if (p / "record.safetensors").is_file()):
        arrays = load_file(folder / "record.safetensors")
        summary = episode_summary(arrays)
        summary["termination"] = json.loads((folder / "metrics.json").read_text())["termination"]
        if steps:
            summary["steps_table"] = step_table(arrays)
        episodes[folder.name] = summary
        print(folder.name, json.dumps(summary))
    gone = [e for e in episodes.values() if "before_no_safe" in e]
    total = {
        "episodes": len(episodes),
        "collided": sum(e["termination"].startswith("collision") for e in episodes.values()),
        "with_a_step_without_a_safe_candidate": len(gone),
        "median_min_ratio_before_no_safe": float(np.median([e["before_no_safe"]["min_ratio"] for e in gone]))
        if gone
        else None,
        "median_chosen_ratio_before_no_safe": float(
            np.median(
                [e["before_no_safe"]["chosen_ratio"] for e in gone if e["before_no_safe"]["chosen_ratio"] is not None]
            )
        )
        if gone
        else None,
    }
    print(json.dumps(total))
    write_text(out, json.dumps({"records": str(records), "total": total, "episodes": episodes}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    typer.run(main)
