"""The protocol's choices, made on the validation split: the MPA variant (and the paper
configuration's row) by :func:`select`, each baseline's epochs by :func:`select_baselines`; each
writes its choice and evidence, and a choice once written is frozen."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

from mpa.errors import InputError
from mpa.evaluation.reproduce.config import (
    FALLBACK_VALUE,
    FINAL_VALUE,
    ReproduceConfig,
    baseline_epochs_choices,
    baseline_schedule,
    dagger_value,
    epochs_folder,
    has_final_values,
)

SELECTION_METRIC = "hdscore"


def candidates(cfg: ReproduceConfig) -> tuple[str, ...]:
    """The selection's candidates, with the pessimistic ensemble where the members exist, and
    with the on-policy Q model of every round (``value=value-dagger``, ``value-dagger2``, ...)
    in the default and the paper's form (the ensemble with the last round's), and the final Q
    models (``value=value-final``) in all three forms. The
    paper-configuration candidates select with the run's weights (``paper_weights``)."""
    from mpa.method.options import paper_weights

    ensemble = (f"+ensemble={cfg.members}+pessimism=1",) if cfg.members > 1 else ()
    extra = ensemble
    for r in range(1, cfg.onpolicy_rounds + 1) if cfg.onpolicy else ():
        dagger = f"+value={dagger_value(r)}"
        extra += (dagger, f"+paper{dagger}")
        if r == cfg.onpolicy_rounds:
            extra += tuple(f"{e}{dagger}" for e in ensemble)
    if has_final_values(cfg):
        final = f"+value={FINAL_VALUE}"
        extra += (final, f"+paper{final}", *(f"{e}{final}" for e in ensemble))
    if cfg.fallback_round:  # the Q models that learned the stop's value, with the stop as a candidate
        fb = f"+value={FALLBACK_VALUE}+fallback"
        extra += (fb, f"+paper{fb}", *(f"{e}{fb}" for e in ensemble))
    return tuple(dict.fromkeys(paper_weights(o, cfg.weights) for o in (*cfg.selection_candidates, *extra)))


def validation_scenes(cfg: ReproduceConfig) -> list[tuple[str, str, str]]:
    if cfg.validation_scenes:
        return [tuple(s) for s in cfg.validation_scenes]
    from mpa.scene.catalog import BUILD_HINT, list_scenes, spread

    rows = [e for e in list_scenes() if e["split"] == "validation"]
    if not rows or not all(e["built"] for e in rows):
        raise InputError(f"the validation split is not built: {BUILD_HINT}")
    if cfg.validation_limit and len(rows) > cfg.validation_limit:
        rows = spread(rows, cfg.validation_limit)
    return [(e["id"], e["path"], "validation") for e in rows]


def _committed_validation(cfg: ReproduceConfig) -> Path | None:
    """The validation episodes of earlier sessions (``COMMITTED/validation.csv``), if any."""
    path = Path(cfg.benchmark.committed) / "validation.csv" if cfg.benchmark.committed else None
    return path if path is not None and path.is_file() else None


def select(out: Path, cfg: ReproduceConfig, models: Path, say: Callable[[str], None]) -> dict:
    """Each candidate MPA variant of every base on the validation scenes; the chosen variant has
    the best mean HDScore over the bases (ties: the earlier candidate). Writes OUT/selection.json
    (the choice, every candidate's numbers, the scenes and seeds) and returns it; an existing
    selection is kept (the choice is frozen once made)."""
    from mpa.evaluation.run import evaluate
    from mpa.evaluation.tables import summarize
    from mpa.storage.atomic import write_text

    path = out / "selection.json"
    if path.is_file():
        return json.loads(path.read_text())
    scenes = validation_scenes(cfg)
    options = candidates(cfg)
    agents = [f"mpa:{b}{v}" for v in options for b in cfg.bases]
    say(f"selection: {len(agents)} agents x {len(scenes)} validation scenes")
    rows = evaluate(
        agents,
        scenes,
        list(cfg.validation_seeds),
        out / "validation",
        cfg.workers,
        max_steps=cfg.max_steps,
        models=(str(models),),
        batch=cfg.benchmark.batch,
        committed=_committed_validation(cfg),
        say=say,
    )
    summary = summarize(rows)
    evidence = {}
    for v in options:
        per_base = {b: summary[f"mpa:{b}{v}"]["validation"][SELECTION_METRIC]["mean"] for b in cfg.bases}
        evidence[v or "(default)"] = {"mean": sum(per_base.values()) / len(per_base), "per_base": per_base}
    best = max(options, key=lambda v: evidence[v or "(default)"]["mean"])  # the first of ties
    result = {
        "chosen": best,
        "paper_chosen": paper_choice(evidence),
        "metric": SELECTION_METRIC,
        "split": "validation",
        "scenes": [s[0] for s in scenes],
        "seeds": list(cfg.validation_seeds),
        "candidates": evidence,
        "rule": "the candidate with the largest mean over the bases of the validation HDScore",
        "frozen_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    write_text(path, json.dumps(result, indent=1))
    return result


def select_baselines(out: Path, cfg: ReproduceConfig, models: Path, say: Callable[[str], None]) -> dict:
    """Each baseline's checkpoint after each of ``baseline_epochs_choices`` epochs on the
    validation scenes; the one with the best HDScore (ties: fewer epochs) becomes
    models/NAME, the checkpoint the benchmark runs. Writes OUT/baseline_selection.json (the
    epochs chosen, every candidate's mean, the scenes and seeds) and returns it; a baseline
    chosen before keeps its choice."""
    from mpa.evaluation.run import evaluate
    from mpa.evaluation.run_state import (
        BASELINE_SELECTION,
        BASELINE_VALIDATION,
        committed_baseline_episodes,
        copy_checkpoint,
    )
    from mpa.evaluation.tables import summarize
    from mpa.storage.atomic import write_text
    from mpa.storage.jsonfile import read_json

    path = out / BASELINE_SELECTION
    result = read_json(path, "baseline selection", kind=dict) if path.is_file() else {}
    chosen = dict(result.get("chosen", {}))
    evidence = dict(result.get("candidates", {}))
    scenes = validation_scenes(cfg)
    for name in cfg.baselines:
        if name in chosen or (models / name / "config.json").is_file():
            continue
        epochs = baseline_epochs_choices(cfg, name)
        say(f"baseline selection: {name} after {', '.join(map(str, epochs))} epochs x {len(scenes)} validation scenes")
        means = {}
        for e in epochs:
            earlier = None  # the episodes of this snapshot that earlier sessions committed
            if cfg.benchmark.committed:
                earlier = committed_baseline_episodes(Path(cfg.benchmark.committed), name, epochs_folder(cfg, e))
            rows = evaluate(
                [name],
                scenes,
                list(cfg.validation_seeds),
                out / BASELINE_VALIDATION / name / epochs_folder(cfg, e),
                cfg.workers,
                max_steps=cfg.max_steps,
                models=(str(models / epochs_folder(cfg, e)),),
                batch=cfg.benchmark.batch,
                committed=earlier if earlier is not None and earlier.is_file() else None,
                say=say,
            )
            means[str(e)] = summarize(rows)[name]["validation"][SELECTION_METRIC]["mean"]
        chosen[name] = max(epochs, key=lambda e: means[str(e)])  # the first (fewest epochs) of ties
        evidence[name] = means
        now = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        # a baseline added to a run later is chosen then: each choice keeps its own time and budget
        earlier = [n for n in chosen if n != name]
        result = {
            "chosen": chosen,
            "metric": SELECTION_METRIC,
            "split": "validation",
            "scenes": [s[0] for s in scenes],
            "seeds": list(cfg.validation_seeds),
            "budget_epochs": cfg.baseline_epochs,
            "budget_epochs_of": {
                **{n: result.get("budget_epochs", cfg.baseline_epochs) for n in earlier},
                **result.get("budget_epochs_of", {}),
                name: baseline_schedule(cfg, name)[0],
            },
            "candidates": evidence,
            "rule": "per baseline, the epochs with the largest validation HDScore (ties: the fewest)",
            "frozen_utc": result.get("frozen_utc", now),  # the first choice's
            "frozen_utc_of": {
                **{n: result.get("frozen_utc", now) for n in earlier},
                **result.get("frozen_utc_of", {}),
                name: now,
            },
        }
        write_text(path, json.dumps(result, indent=1))  # the choice first: a resumed run copies it
    for name in cfg.baselines:
        if name in chosen and not (models / name / "config.json").is_file():
            copy_checkpoint(models / epochs_folder(cfg, int(chosen[name])) / name, models / name)
            say(f"baseline {name}: the checkpoint after {chosen[name]} epochs (chosen on validation)")
    return result


def selection_markdown(rows: list[dict], selection: dict, bases: tuple[str, ...]) -> str:
    """The selection's evidence with intervals, from its validation episodes: per candidate, the
    HDScore mean over the bases (each scene: the bases' mean over its seeds), its 95 % bootstrap
    interval over scenes, and its paired difference to the chosen candidate and to the paper's
    configuration row (scenes resampled together). Only scenes that every base drove count."""
    import numpy as np

    from mpa.evaluation.tables import bootstrap_interval, scene_means

    split = selection.get("split", "validation")
    per_option: dict[str, dict[str, float]] = {}
    for v in selection["candidates"]:
        option = "" if v == "(default)" else v
        by_base = [
            scene_means([r for r in rows if r["agent"] == f"mpa:{b}{option}" and r["split"] == split], "hdscore")
            for b in bases
        ]
        common = set.intersection(*(set(m) for m in by_base)) if by_base else set()
        per_option[v] = {s: float(np.mean([m[s] for m in by_base])) for s in sorted(common)}

    def key(v: str) -> str:
        return v or "(default)"

    def cell(values, sign: str = "+") -> str:
        if not len(values):
            return "-"
        low, high = bootstrap_interval(values)
        return f"{np.mean(values):{sign}.1f} [{low:{sign}.1f}, {high:{sign}.1f}]"

    def paired(v: str, ref: str) -> str:
        a, b = per_option[key(v)], per_option[key(ref)]
        common = sorted(set(a) & set(b))
        return "-" if v == ref else cell([a[s] - b[s] for s in common])

    chosen, paper = selection["chosen"], selection.get("paper_chosen", "")
    lines = [
        f"Selection on the {split} split (HDScore; seeds {selection.get('seeds')}). Mean over the bases "
        f"{', '.join(bases)}, 95 % bootstrap interval over scenes; differences paired over scenes.",
        "",
        f"Chosen: `{key(chosen)}`; the paper's configuration row: `{key(paper) if paper else '-'}`.",
        "",
        "| candidate | scenes | mean [95 % CI] | minus chosen | minus paper row |",
        "|---|---|---|---|---|",
    ]
    for v, values in per_option.items():
        option = "" if v == "(default)" else v
        mean = cell(list(values.values()), sign="")
        vs_paper = paired(option, paper) if paper else "-"
        lines.append(f"| `{v}` | {len(values)} | {mean} | {paired(option, chosen)} | {vs_paper} |")
    return "\n".join(lines) + "\n"


def paper_choice(evidence: dict) -> str:
    """The paper configuration's row among the selection's candidates (the ``+paper`` ones, which
    differ by their Q model: first round, each on-policy round): the best validation mean, the
    first of ties; "" without such a candidate."""
    paper = [v for v in evidence if v.startswith("+paper")]
    return max(paper, key=lambda v: evidence[v]["mean"]) if paper else ""
