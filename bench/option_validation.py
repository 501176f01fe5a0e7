"""An MPA option added in a second round of validation (``+comfort``, ``+augment``) against the
same agent without it: each agent of an ``mpa eval`` run whose name ends in ``+OPTION`` is paired
scene by scene with its twin in the committed validation episodes (same scenes, seed,
checkpoints), and the protocol's rule is applied: per variant, the mean over the bases of the
validation HDScore.

    python -m bench.option_validation --option comfort --run out/val-comfort --seed 0
    python -m bench.option_validation --option augment --run out/val-augment --seed 0 \
        --committed docs/results/validation.csv --out bench/results_augment_validation.json
    python -m bench.option_validation --option "ensemble=3+pessimism=1" --run out/val-paper-ensemble \
        --seed 0 --out bench/results_paper_ensemble_validation.json

``--committed`` repeats: the twins' rows of several CSVs together (the validation split's and a
second round's, e.g. ``docs/results/validation-paper-ensemble.csv``).

With ``--instead OLD`` the twin is the agent with ``+OLD`` in place of ``+OPTION`` (another Q
model: ``--option value=value-bev-final --instead value=value-final``).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import typer

REPO = Path(__file__).resolve().parents[1]
METRICS = ("hdscore", "rc", "nc", "dac", "ttc", "com")


def main(
    option: str = typer.Option("comfort", help="the MPA option the run's agents end in (comfort, augment)"),
    instead: str = typer.Option("", help="the twin has +INSTEAD where the agent has +OPTION ('': the twin lacks it)"),
    run: Path = typer.Option(..., help="an `mpa eval --out` folder of +OPTION agents on the validation split"),
    committed: list[Path] = typer.Option(
        [REPO / "docs" / "results" / "validation.csv"], "--committed", help="their twins' episodes (repeat)"
    ),
    seed: int = typer.Option(0, help="bootstrap seed of the intervals"),
    out: Path = typer.Option(REPO / "bench" / "results_comfort_validation.json", help="where the numbers go"),
) -> None:
    from mpa.errors import MPAError

    try:
        compare(option, run, committed, seed, out, instead)
    except MPAError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


def _same_checkpoints(mine: list[dict], twin: str, other: list[dict], run: Path) -> bool:
    """Whether the twin's committed episodes were made with the checkpoints this run used: the
    same fingerprint, or (for an option that loads more checkpoints, e.g. an ensemble's other
    members) the twin's fingerprint as the run's model folders give it now."""
    from mpa.evaluation.committed import agent_fingerprint
    from mpa.storage.jsonfile import read_json

    theirs = {r["models_sha256"] for r in other}
    if {r["models_sha256"] for r in mine} == theirs:
        return True
    settings = run / "settings.json"
    if len(theirs) != 1 or not settings.is_file():
        return False
    models = read_json(settings, "evaluation settings", kind=dict).get("settings", {}).get("models") or []
    return agent_fingerprint(twin, tuple(models)) in theirs


def twin_of(agent: str, option: str, instead: str = "") -> str | None:
    """The agent ``agent`` is compared with: without its final ``+option`` or, with ``instead``,
    with ``+instead`` in its place; None where ``agent`` has no such option."""
    suffix = f"+{option}"
    if not instead:
        return agent.removesuffix(suffix) if agent.endswith(suffix) else None
    parts = agent.split("+")
    opts = option.split("+")
    for i in range(1, len(parts) - len(opts) + 1):  # whole options only: value=v does not match value=v2
        if parts[i : i + len(opts)] == opts:
            return "+".join(parts[:i] + instead.split("+") + parts[i + len(opts) :])
    return None


def compare(option: str, run: Path, committed: list[Path], seed: int, out: Path, instead: str = "") -> None:
    """The comparison ``main`` runs; an InputError for a run or twin that cannot be paired.
    ``committed``: the episodes CSVs of the twins (their rows together)."""
    from mpa.errors import InputError
    from mpa.evaluation.committed import finished_rows, read_committed
    from mpa.evaluation.tables import bootstrap_interval, scene_means
    from mpa.method.options import MPAConfig
    from mpa.storage.atomic import write_text

    suffix = f"+{option}"
    MPAConfig.parse(f"mpa:ltf{suffix}+paper")  # an option MPA knows (an InputError names the known ones)
    ours = [r for r in finished_rows(run) if r["split"] == "validation"]
    files = [Path(c) for c in committed]
    theirs = [r for f in files for r in read_committed(f) if r["split"] == "validation"]
    agents = sorted({r["agent"] for r in ours if twin_of(r["agent"], option, instead)})
    if not agents:
        raise InputError(f"{run}: no finished validation episodes of a {suffix} agent")
    results: dict = {}
    per_scene: dict = {}  # options -> scene -> [difference of each base]
    for agent in agents:
        twin = twin_of(agent, option, instead)
        mine = [r for r in ours if r["agent"] == agent]
        other = [r for r in theirs if r["agent"] == twin]
        if not _same_checkpoints(mine, twin, other, run):
            where = ", ".join(map(str, files))
            raise InputError(f"{agent}: its checkpoints differ from its twin's in {where}: not a paired comparison")
        row: dict = {"twin": twin}
        for metric in METRICS:
            a, b = scene_means(mine, metric), scene_means(other, metric)
            common = sorted(set(a) & set(b))
            diffs = np.array([a[s] - b[s] for s in common])
            low, high = bootstrap_interval(diffs, seed=seed)
            row[metric] = {
                "with": float(np.mean([a[s] for s in common])),
                "without": float(np.mean([b[s] for s in common])),
                "difference": float(diffs.mean()),
                "ci": [low, high],
                "scenes": len(common),
            }
        results[agent] = row
        a, b = scene_means(mine, "hdscore"), scene_means(other, "hdscore")
        options = agent.removeprefix(f"mpa:{MPAConfig.parse(agent).base}")
        for s in set(a) & set(b):
            per_scene.setdefault(options, {}).setdefault(s, []).append(a[s] - b[s])
        h = row["hdscore"]
        print(
            f"{agent}: HDScore {h['with']:.1f} vs {h['without']:.1f} without, {h['difference']:+.1f} "
            f"[{h['ci'][0]:+.1f}, {h['ci'][1]:+.1f}] over {h['scenes']} scenes; COM "
            f"{row['com']['with']:.1f} vs {row['com']['without']:.1f}; NC {row['nc']['with']:.1f} vs "
            f"{row['nc']['without']:.1f}"
        )
    variants: dict = {}  # the options after the base, with and without +OPTION: mean over the bases
    for agent, row in results.items():
        base = MPAConfig.parse(agent).base
        options = agent.removeprefix(f"mpa:{base}")
        variants.setdefault(options, {})[base] = row["hdscore"]["with"]
        variants.setdefault(row["twin"].removeprefix(f"mpa:{base}"), {})[base] = row["hdscore"]["without"]
    rule = {v: {"mean": float(np.mean(list(per.values()))), "per_base": per} for v, per in variants.items()}
    for v, r in rule.items():
        print(f"{v}: mean validation HDScore over the bases {r['mean']:.2f}")
    for v, scenes in per_scene.items():  # the gain averaged over the bases, paired over scenes
        n_bases = max(len(d) for d in scenes.values())
        diffs = [float(np.mean(d)) for d in scenes.values() if len(d) == n_bases]
        low, high = bootstrap_interval(diffs, seed=seed)
        rule[v]["difference_over_bases"] = {"mean": float(np.mean(diffs)), "ci": [low, high], "scenes": len(diffs)}
        print(f"{v}: minus its twin, bases averaged per scene: {np.mean(diffs):+.1f} [{low:+.1f}, {high:+.1f}]")
    text = json.dumps(
        {
            "command": f"python -m bench.option_validation --option {option} --run {run} "
            + " ".join(f"--committed {f}" for f in files)
            + f" --seed {seed} --out {out}"
            + (f" --instead {instead}" if instead else ""),
            "agents": results,
            "variants": rule,
        },
        indent=1,
    )
    write_text(out, text)


if __name__ == "__main__":
    typer.run(main)
