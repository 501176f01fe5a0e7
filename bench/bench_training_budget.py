"""The training budgets of a reproduce run: MPA's per training seed (an adapter and the Q models
of every round, whose minutes and epochs its checkpoints record) beside each baseline's.

    python -m bench.bench_training_budget --run out/r3 --seed 0

A checkpoint's minutes are its own training's wall time, two or three trainings sharing the two
cores, so they compare with each other only when measured under the same sharing (the run
trains ``--workers`` at a time): read them as budgets, not as speeds."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

from mpa.errors import MPAError

REPO = Path(__file__).resolve().parents[1]


def _minutes(folder: Path) -> dict | None:
    """{minutes, epochs} of a finished checkpoint, None without one."""
    from mpa.storage.jsonfile import read_json

    path = folder / "config.json"
    if not path.is_file():
        return None
    training = read_json(path, "checkpoint config", kind=dict).get("training", {})
    return {"minutes": round(float(training.get("minutes", 0.0)), 2), "epochs": training.get("epochs_run")}


def budgets(run: Path) -> dict:
    """MPA's minutes per (training seed, base) and the baselines' per checkpoint of ``run``."""
    from mpa.evaluation.reproduce import (
        FINAL_VALUE,
        ReproduceConfig,
        adapter_names,
        dagger_value,
        epochs_folder,
        value_names,
    )
    from mpa.storage.jsonfile import read_json

    raw = read_json(run / "reproduce.json", "reproduce configuration", kind=dict)
    members, rounds = int(raw.get("members", 1)), int(raw.get("onpolicy_rounds", 1)) if raw.get("onpolicy", True) else 0
    epochs = int(raw.get("baseline_epochs", 20))
    cfg = ReproduceConfig(bases=tuple(raw["bases"]), members=members, baseline_epochs=epochs, baseline_snapshots=())
    models = run / "models"
    q_firsts = ["value", *(dagger_value(r) for r in range(1, rounds + 1))]
    if rounds and raw.get("final_value_within_state_weight", ReproduceConfig().final_value_within_state_weight):
        q_firsts.append(FINAL_VALUE)
    mpa = {}
    for i in range(members):
        qs = {value_names(cfg, q)[i]: _minutes(models / value_names(cfg, q)[i]) for q in q_firsts}
        for base in cfg.bases:
            adapter = adapter_names(cfg, base)[i]
            parts = {adapter: _minutes(models / adapter), **qs}
            done = all(v is not None for v in parts.values())
            total = round(sum(v["minutes"] for v in parts.values() if v), 2) if done else None
            mpa[f"{base}, training seed {i}"] = {"parts": parts, "minutes": total}
    baselines = {}
    for name in raw.get("baselines", []):
        budget = _minutes(models / epochs_folder(cfg, name=name) / name)  # its own budget's checkpoint
        baselines[name] = {"budget": budget or _minutes(models / name), "chosen": _minutes(models / name)}
    return {"run": str(run), "workers": raw.get("workers"), "mpa": mpa, "baselines": baselines}


def main(
    run: Path = typer.Option(..., help="an `mpa reproduce --out` folder"),
    out: Path = typer.Option(REPO / "bench" / "results_training_budget.json", help="where the numbers go"),
    seed: int = typer.Option(0, help="unused: nothing is drawn (kept for the CLI rule)"),
) -> None:
    from mpa.storage.atomic import write_text

    try:
        result = budgets(Path(run))
    except (MPAError, KeyError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    for key, row in result["mpa"].items():
        parts = ", ".join(f"{n} {v['minutes'] if v else '-'}" for n, v in row["parts"].items())
        print(f"MPA {key}: {row['minutes']} min ({parts})")
    for name, row in result["baselines"].items():
        print(f"{name}: budget {row['budget']}, chosen {row['chosen']}")
    write_text(out, json.dumps(result, indent=1))


if __name__ == "__main__":
    typer.run(main)
