"""Counterfactual generation throughput (issue 6): transitions per second with cameras rendered
at policy resolution, 1 vs 2 workers.

    python -m bench.bench_counterfactual --seed 0
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import typer


def main(seed: int = typer.Option(0, help="seed"), out: Path = Path("bench/results_counterfactual.json")) -> None:
    from mpa.counterfactual.generate import GenerateConfig, generate
    from mpa.registry import make_agent
    from mpa.scene.catalog import list_scenes

    scenes = [
        Path(e["path"]) for e in list_scenes() if e["split"] == "train" and (Path(e["path"]) / "scene.json").is_file()
    ][:4]
    if not scenes:
        scenes = [Path(e["path"]) for e in list_scenes() if e["split"] == "demo"]
    cfg = GenerateConfig(horizon=5, beams=4, frame_stride=16, seed=seed, image_hw=(48, 84))
    results = {"scenes": [s.name for s in scenes]}
    for workers in (1, 2):
        with tempfile.TemporaryDirectory(prefix="bench_cf_") as tmp:  # a fresh folder: nothing of the user's is removed
            t0 = time.perf_counter()
            m = generate(scenes, Path(tmp) / "data", cfg, workers=workers, make_agent=make_agent)
            dt = time.perf_counter() - t0
        results[f"workers_{workers}"] = {
            "transitions": m["transitions"],
            "seconds": dt,
            "transitions_per_s": m["transitions"] / dt,
        }
    results["speedup_2_vs_1"] = results["workers_2"]["transitions_per_s"] / results["workers_1"]["transitions_per_s"]
    out.write_text(json.dumps(results, indent=1))
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    typer.run(main)
