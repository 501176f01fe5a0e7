"""The benchmark scene suite: presets, splits and the manifest.

Splits:

* ``train`` (town A);
* ``train_adversarial`` (town A, the five adversary kinds in turn: the safety-critical
  situations a Q model must learn, which nominal traffic rarely shows);
* ``in_domain`` (every third train scene, evaluated in the town it trained in);
* ``unseen`` (town B);
* ``safety_critical`` (both towns, the five adversary kinds in turn);
* ``validation`` (town A: nominal scenes of every layout and adversarial scenes of every kind,
  for choosing weights, margins, checkpoints and epochs; no model trains on them and no
  evaluation split holds them).

Each split draws its scene seeds from its own range, so the splits are disjoint and growing one
leaves the others unchanged. Building is deterministic from the seed; each scene folder appears
atomically.
"""

from __future__ import annotations

import json
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from mpa.errors import InputError
from mpa.scene.io import is_scene_folder, write_scene
from mpa.storage.atomic import write_text
from mpa.storage.names import check_name, inside
from mpa.suite.generator import LAYOUTS, SAFETY_KINDS, build_scene

PRESETS = {
    "default": {
        "train": 60,
        "train_adversarial": 20,
        "in_domain": 20,
        "unseen": 30,
        "safety_critical": 30,
        "validation": 12,
        "validation_adversarial": 10,
    },
    "paper": {
        "train": 290,
        "train_adversarial": 50,
        "in_domain": 70,
        "unseen": 70,
        "safety_critical": 10,
        "validation": 20,
        "validation_adversarial": 10,
    },
}
# first scene seed of each split (plus seed * 1_000_000); custom scenes start at 500_000.
# Adversarial validation starts at 410_000: from 400_000 the town-A oncoming turn (400_002) has no
# feasible draw in the generator's 12 tries
SEED_OFFSETS = {
    "train": 0,
    "unseen": 100_000,
    "safety_critical": 200_000,
    "validation": 300_000,
    "validation_adversarial": 410_000,
    "train_adversarial": 600_000,
}


@dataclass(frozen=True)
class SceneJob:
    seed: int
    town: str
    layout: str | None
    safety: str | None
    split: str


def suite_jobs(preset: str, seed: int) -> list[SceneJob]:
    if preset not in PRESETS:
        raise InputError(f"unknown preset {preset!r}; known: {', '.join(PRESETS)}")
    n = PRESETS[preset]
    first = {split: seed * 1_000_000 + offset for split, offset in SEED_OFFSETS.items()}
    jobs = [SceneJob(first["train"] + i, "A", LAYOUTS[i % len(LAYOUTS)], None, "train") for i in range(n["train"])]
    jobs += [
        SceneJob(first["train_adversarial"] + i, "A", None, SAFETY_KINDS[i % len(SAFETY_KINDS)], "train_adversarial")
        for i in range(n["train_adversarial"])
    ]
    jobs += [SceneJob(first["unseen"] + i, "B", LAYOUTS[i % len(LAYOUTS)], None, "unseen") for i in range(n["unseen"])]
    jobs += [
        SceneJob(
            first["safety_critical"] + i,
            "AB"[(i // len(SAFETY_KINDS)) % 2],
            None,
            SAFETY_KINDS[i % len(SAFETY_KINDS)],
            "safety_critical",
        )
        for i in range(n["safety_critical"])
    ]
    jobs += [
        SceneJob(first["validation"] + i, "A", LAYOUTS[i % len(LAYOUTS)], None, "validation")
        for i in range(n["validation"])
    ]
    jobs += [
        SceneJob(first["validation_adversarial"] + i, "A", None, SAFETY_KINDS[i % len(SAFETY_KINDS)], "validation")
        for i in range(n["validation_adversarial"])
    ]
    return jobs


def custom_jobs(seed: int, town: str, count: int, safety_critical: bool) -> list[SceneJob]:
    if count < 1:
        raise InputError("--count must be >= 1")
    base = seed * 1_000_000 + 500_000
    if safety_critical:
        return [
            SceneJob(base + i, town, None, SAFETY_KINDS[i % len(SAFETY_KINDS)], "safety_critical") for i in range(count)
        ]
    return [
        SceneJob(base + i, town, LAYOUTS[i % len(LAYOUTS)], None, "train" if town == "A" else "unseen")
        for i in range(count)
    ]


def _build_one(job: SceneJob, out: str) -> dict:
    scene = build_scene(job.seed, job.town, job.layout, job.safety, split=job.split)
    final = inside(out, Path(out) / check_name(scene.id, "scene id"))
    if not is_scene_folder(final):
        write_scene(scene, final)  # appears whole or not at all; a foreign folder is refused
    return {"id": scene.id, "split": job.split, "town": job.town, "layout": scene.meta["layout"], "safety": job.safety}


def build_jobs(jobs: list[SceneJob], out: Path, workers: int = 1, progress=None) -> list[dict]:
    out.mkdir(parents=True, exist_ok=True)
    results: list[dict] = []
    if workers <= 1:
        for job in jobs:
            results.append(_build_one(job, str(out)))
            if progress:
                progress()
    else:
        import multiprocessing

        # spawn, not fork: the parent may already run numba's OpenMP threads, and forking a
        # process that uses GNU OpenMP aborts the child
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            for r in pool.map(_build_one, jobs, [str(out)] * len(jobs)):
                results.append(r)
                if progress:
                    progress()
    return results


def manifest_entries(results: list[dict], in_domain: int, prefix: str = "") -> list[dict]:
    entries = [{"id": r["id"], "split": r["split"], "path": f"{prefix}{r['id']}"} for r in results]
    train = [r for r in results if r["split"] == "train"]
    # every third train scene, the offset cycling so that all layouts are represented
    picks = [train[i * 3 + i % 3] for i in range(in_domain) if i * 3 + i % 3 < len(train)]
    entries += [{"id": r["id"], "split": "in_domain", "path": f"{prefix}{r['id']}"} for r in picks]
    return entries


def write_manifest(path: Path, entries: list[dict], **info) -> None:
    write_text(path, json.dumps({"format": "mpa-scene-manifest/1", **info, "scenes": entries}, indent=1))
