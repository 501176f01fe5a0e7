"""`mpa reproduce` in its smallest form: data -> models (with provenance) -> a selection on
validation scenes -> the benchmark with those models; and a second run resumes without redoing."""

from __future__ import annotations

import hashlib
import json

import pytest

from mpa.errors import InputError
from mpa.evaluation.reproduce import quick_config, reproduce
from mpa.evaluation.tables import summarize
from mpa.scene.catalog import resolve_scene

STRAIGHT, TURN = str(resolve_scene("straight_lead")), str(resolve_scene("intersection_left"))


@pytest.mark.slow
def test_quick_reproduce_rebuilds_models_chooses_on_validation_then_benchmarks(tmp_path):
    cfg = quick_config(
        bases=("ad-mlp",),
        baselines=("bc-safe",),
        train_scene_dirs=(STRAIGHT,),
        validation_scenes=(("intersection_left", TURN, "validation"),),
        selection_candidates=("", "+paper"),
    )
    bench_scenes = [("straight_lead", STRAIGHT, "unseen")]
    result = reproduce(tmp_path, cfg, bench_scenes)
    manifest = tmp_path / "data" / "ad-mlp" / "manifest.json"
    digest = hashlib.sha256(manifest.read_bytes()).hexdigest()
    for name in ("adapter-ad-mlp", "value", "value-e1", "bc-safe"):
        prov = json.loads((tmp_path / "models" / name / "config.json").read_text())["training"]["provenance"]
        assert prov["data"][0] == {"path": str(tmp_path / "data" / "ad-mlp"), "manifest_sha256": digest}, name
        assert prov["seed"] == (1 if name == "value-e1" else 0)  # ensemble members differ by their seed
    # the choice is the best validation mean, from the validation episodes themselves
    sel = json.loads((tmp_path / "selection.json").read_text())
    assert sel == result["selection"] and sel["split"] == "validation" and sel["scenes"] == ["intersection_left"]
    rows = [json.loads(p.read_text()) for p in (tmp_path / "validation").rglob("metrics.json")]
    summary = summarize([dict(r, split="validation") for r in rows])
    options = ("", "+paper", "+ensemble=2+pessimism=1")  # the ensemble of the 2 Q models joins
    means = {v: summary[f"mpa:ad-mlp{v}"]["validation"]["hdscore"]["mean"] for v in options}
    for v in options:
        assert sel["candidates"][v or "(default)"]["mean"] == pytest.approx(means[v])
    assert sel["chosen"] == max(options, key=lambda v: means[v])
    # the benchmark ran after the choice, with the rebuilt models
    main = json.loads((tmp_path / "benchmark" / "main" / "summary.json").read_text())["agents"]
    assert f"mpa:ad-mlp{sel['chosen']}" in main and "mpa:ad-mlp+paper" in main and "bc-safe" in main
    episode = next((tmp_path / "benchmark" / "main").rglob("metrics.json"))
    assert json.loads(episode.read_text())["models"] == [str(tmp_path / "models")]
    # a second run resumes: nothing is retrained, the frozen choice stays
    before = {p: p.stat().st_mtime_ns for p in (tmp_path / "models").rglob("config.json")}
    before[tmp_path / "selection.json"] = (tmp_path / "selection.json").stat().st_mtime_ns
    again = reproduce(tmp_path, cfg, bench_scenes)
    assert again["selection"] == sel
    assert all(p.stat().st_mtime_ns == t for p, t in before.items())


def test_reproduce_refuses_validation_scenes_in_the_benchmark(tmp_path):
    cfg = quick_config(train_scene_dirs=(STRAIGHT,))
    with pytest.raises(InputError, match="validation"):
        reproduce(tmp_path, cfg, [("intersection_left", TURN, "validation")])
    with pytest.raises(InputError, match="unknown base"):
        quick_config(bases=("uniad",))
