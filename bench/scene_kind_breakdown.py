"""Where a difference between two agents comes from: the paired difference of HDScore (and the
share of episodes ending in a collision) per town and per kind of safety-critical scene, from
the committed per-episode results alone (no simulation).

python -m bench.scene_kind_breakdown --agent "mpa:ltf+paper+route=0.25+value=value-final" --reference ltf \
    --seed 0 --out bench/results_scene_kind_breakdown.json
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import typer

KIND = re.compile(r"_sc_([a-z_]+)_\d+$")


def kind_of(scene: str) -> str:
    found = KIND.search(scene)
    return found.group(1) if found else "nominal"


def breakdown(rows: list[dict], agent: str, reference: str, split: str, seed: int = 0) -> dict:
    """{group: {"difference": {mean, low, high, scenes}, "collisions": {agent: share}}} for the
    groups "all", "town A", "town B", each kind of scene and "all but KIND" for each kind (a
    group without scenes is left out)."""
    from mpa.evaluation.tables import bootstrap_interval, row_name, scene_means

    rows = [r for r in rows if r["split"] == split and row_name(r["agent"]) in (agent, reference)]
    by_agent = {a: [r for r in rows if row_name(r["agent"]) == a] for a in (agent, reference)}
    scores = {a: scene_means(by_agent[a], "hdscore") for a in (agent, reference)}
    scenes = sorted(set(scores[agent]) & set(scores[reference]))
    if not scenes:
        raise typer.BadParameter(f"no {split} scene that both {agent!r} and {reference!r} drove")
    kinds = sorted({kind_of(s) for s in scenes})
    groups = {"all": lambda s: True, "town A": lambda s: s.startswith("A_"), "town B": lambda s: s.startswith("B_")}
    for k in kinds:
        groups[k] = lambda s, k=k: kind_of(s) == k
        groups[f"all but {k}"] = lambda s, k=k: kind_of(s) != k
    out = {}
    for name, keep in groups.items():
        chosen = [s for s in scenes if keep(s)]
        if not chosen:  # e.g. town B on the validation split
            continue
        diffs = [scores[agent][s] - scores[reference][s] for s in chosen]
        low, high = bootstrap_interval(diffs, seed)
        share = {
            a: float(np.mean([r["termination"].startswith("collision") for r in by_agent[a] if keep(r["scene"])]))
            for a in (agent, reference)
        }
        out[name] = {
            "difference": {"mean": float(np.mean(diffs)), "low": low, "high": high, "scenes": len(chosen)},
            "collisions": share,
        }
    return out


def main(
    agent: str = typer.Option(..., help="the agent (its training seeds pooled)"),
    reference: str = typer.Option(..., help="the agent it is compared with, scene by scene"),
    split: str = typer.Option("safety_critical"),
    results: list[Path] = typer.Option(
        [Path("docs/results/main.csv")], help="committed per-episode results (repeat the flag for several)"
    ),
    seed: int = typer.Option(0, help="the bootstrap's seed"),
    out: Path = typer.Option(Path("bench/results_scene_kind_breakdown.json")),
) -> None:
    from mpa.evaluation.committed import read_committed
    from mpa.storage.atomic import write_text

    rows = [r for path in results for r in read_committed(path)]
    table = breakdown(rows, agent, reference, split, seed)
    for name, g in table.items():
        d = g["difference"]
        crashes = ", ".join(f"{a} {100 * v:.0f} %" for a, v in g["collisions"].items())
        print(
            f"{name:>28}: {d['mean']:+6.1f} [{d['low']:+.1f}, {d['high']:+.1f}] on {d['scenes']} scenes; collisions {crashes}"
        )
    existing = json.loads(out.read_text()) if out.is_file() else {}
    existing[f"{agent} vs {reference} ({split})"] = table
    write_text(out, json.dumps(existing, indent=1))


if __name__ == "__main__":
    typer.run(main)
