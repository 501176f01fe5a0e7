"""Scaling studies: each point's checkpoints are prepared and used by its agent, and the study's
numbers are those of the evaluation's summary (themselves the means of the episodes)."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from mpa.cli import app
from mpa.errors import InputError
from mpa.evaluation.studies import StudyConfig, agent_for, run_study
from mpa.method.checkpoint import load_model
from mpa.scene.catalog import resolve_scene

SCENES = [("straight_lead", str(resolve_scene("straight_lead")), "demo")]


def _check(result, root):
    summary = json.loads((root / "eval" / "summary.json").read_text())["agents"]
    for i, v in enumerate(result["values"]):
        e = summary[agent_for(result["study"], result["base"], v)]["demo"]
        assert result["splits"]["demo"]["hdscore"]["mean"][i] == pytest.approx(e["hdscore"]["mean"])
        rows = [
            json.loads(p.read_text())
            for p in (root / "eval" / "episodes").glob("*/*/seed*/metrics.json")
            if json.loads(p.read_text())["agent"] == agent_for(result["study"], result["base"], v)
        ]
        assert len(rows) == 1 and rows[0]["hdscore"] == pytest.approx(e["hdscore"]["mean"])
    assert (root / "study.png").read_bytes()[:4] == b"\x89PNG"
    assert json.loads((root / "study.json").read_text())["values"] == result["values"]


def test_modes_study_trains_one_adapter_per_mode_count(tmp_path):
    from mpa.counterfactual.generate import GenerateConfig, generate
    from mpa.registry import make_agent

    data = tmp_path / "cf"
    gcfg = GenerateConfig(base="ad-mlp", horizon=2, beams=1, frame_stride=30)
    generate([resolve_scene("straight_lead")], data, gcfg, make_agent=make_agent)
    cfg = StudyConfig(base="ad-mlp", values=(1, 2), data=(str(data),), adapter_epochs=1)
    result = run_study("modes", tmp_path / "s", cfg, SCENES, [0], max_steps=4)
    for n in (1, 2):
        adapter = load_model(tmp_path / "s" / "models" / f"adapter-ad-mlp-N{n}", "adapter", device="cpu")
        assert adapter.cfg.diffusion.modes == n
    _check(result, tmp_path / "s")
    again = run_study("modes", tmp_path / "s", cfg, SCENES, [0], max_steps=4)  # resumes: nothing retrained
    assert again["splits"] == result["splits"]


def test_modes_study_trains_each_point_per_training_seed_with_the_runs_weights(tmp_path):
    """As inside `mpa reproduce`: every point trained once per training seed (seed + N, the -eN
    member) with the run's a* weights, run with the run's variant (+train_seed=N), the seeds
    pooled into one point; a resumed study with other weights is refused."""
    from mpa.counterfactual.generate import GenerateConfig, generate
    from mpa.registry import make_agent

    data = tmp_path / "cf"
    gcfg = GenerateConfig(base="ad-mlp", horizon=2, beams=1, frame_stride=30)
    generate([resolve_scene("straight_lead")], data, gcfg, make_agent=make_agent)
    weights = (0.25, 1.0, 20.0, 1.0)
    cfg = StudyConfig(
        base="ad-mlp",
        values=(2,),
        data=(str(data),),
        adapter_epochs=1,
        seed=3,
        weights=weights,
        training_seeds=(0, 1),
        variant="+margin=3",
    )
    result = run_study("modes", tmp_path / "s", cfg, SCENES, [0], max_steps=4)
    models = tmp_path / "s" / "models"
    trained = [
        json.loads((models / n / "config.json").read_text())["training"]
        for n in ("adapter-ad-mlp-N2", "adapter-ad-mlp-N2-e1")
    ]
    assert [t["config"]["seed"] for t in trained] == [3, 4]
    assert all(t["a_star_weights"] == list(weights) for t in trained)
    assert result["agents"] == [
        "mpa:ad-mlp+margin=3+adapter=adapter-ad-mlp-N2",
        "mpa:ad-mlp+margin=3+adapter=adapter-ad-mlp-N2+train_seed=1",
    ]
    summary = json.loads((tmp_path / "s" / "eval" / "summary.json").read_text())["agents"]
    pooled = summary["mpa:ad-mlp+margin=3+adapter=adapter-ad-mlp-N2"]["demo"]
    assert pooled["training_seeds"] == [0, 1] and pooled["episodes"] == 2
    assert result["splits"]["demo"]["hdscore"]["mean"] == [pytest.approx(pooled["hdscore"]["mean"])]
    with pytest.raises(InputError, match="field 'weights'"):
        run_study("modes", tmp_path / "s", StudyConfig(**{**cfg.__dict__, "weights": (1, 1, 20, 1)}), SCENES, [0])
    with pytest.raises(InputError, match="variant"):
        StudyConfig(variant="paper")


# a small steps study: T = 1, 2 on one scene, one-epoch trainings
SMALL_STEPS = StudyConfig(
    base="ad-mlp",
    values=(1, 2),
    adapter_epochs=1,
    value_epochs=1,
    beams=1,
    steps_depth=1,
    steps_frame_stride=30,
    scene_dirs=(str(resolve_scene("straight_lead")),),
)


def test_steps_study_generates_data_per_horizon(tmp_path):
    from dataclasses import replace

    cfg = replace(SMALL_STEPS, tail=4, tail_counts="obstacles_ahead")
    result = run_study("steps", tmp_path / "s", cfg, SCENES, [0], max_steps=4)
    for t in (1, 2):
        manifest = json.loads((tmp_path / "s" / "data" / f"T{t}" / "manifest.json").read_text())
        assert manifest["config"]["horizon"] == t
        assert (manifest["config"]["tail"], manifest["config"]["tail_counts"]) == (4, "obstacles_ahead")
        from mpa.counterfactual.shards import load_shards

        data = load_shards(tmp_path / "s" / "data" / f"T{t}")
        assert data["rewards"].shape[1] == t and data["depth"].max() == 0  # T varies, the tree's depth not
        assert (tmp_path / "s" / "models" / f"value-T{t}" / "config.json").is_file()
    _check(result, tmp_path / "s")


def test_samples_study_and_bad_points(tmp_path):
    result = run_study("samples", tmp_path / "s", StudyConfig(base="ad-mlp", values=(1, 3)), SCENES, [0], max_steps=4)
    _check(result, tmp_path / "s")
    k = [json.loads(p.read_text()) for p in (tmp_path / "s" / "eval" / "episodes").glob("*k3/*/seed0/metrics.json")]
    assert k and np.isfinite(k[0]["hdscore"])
    # a run's checkpoints (here a Q model only it holds) reach the agents of the study
    import shutil

    from mpa.resources import assets_dir

    shutil.copytree(assets_dir("mpa") / "value", tmp_path / "run" / "value-run")
    cfg = StudyConfig(base="ad-mlp", values=(1,), variant="+value=value-run", models=(str(tmp_path / "run"),))
    ran = run_study("samples", tmp_path / "m", cfg, SCENES, [0], max_steps=2)
    assert ran["agents"] == ["mpa:ad-mlp+value=value-run+k=1"] and ran["variant"] == "+value=value-run"
    with pytest.raises(InputError, match="value-run"):
        run_study("samples", tmp_path / "n", StudyConfig(**{**cfg.__dict__, "models": ()}), SCENES, [0], max_steps=2)
    with pytest.raises(InputError, match="positive integers"):
        run_study("samples", tmp_path / "x", StudyConfig(values=("0",)), SCENES, [0])
    with pytest.raises(InputError, match="unknown study"):
        run_study("depth", tmp_path / "x", StudyConfig(), SCENES, [0])
    r = CliRunner().invoke(app, ["study", "guidance", "--values", "beam", "--out", str(tmp_path / "g")])
    assert r.exit_code == 2 and "unknown points" in r.output
    r = CliRunner().invoke(app, ["study", "depth", "--out", str(tmp_path / "g")])
    assert r.exit_code == 2 and "unknown study" in r.output


def test_missing_study_checkpoint_fails_before_any_episode(tmp_path):
    r = CliRunner().invoke(
        app,
        ["eval", "--agents", "mpa:ltf+adapter=adapter-ltf-N3", "--scenes", str(resolve_scene("straight_lead").parent)]
        + ["--out", str(tmp_path / "r"), "--models", str(tmp_path)],
    )
    assert r.exit_code == 2 and "adapter-ltf-N3" in r.output and not (tmp_path / "r" / "episodes").exists()


def test_generation_horizon_is_bounded_by_the_plan():
    from mpa.counterfactual.generate import GenerateConfig

    assert GenerateConfig(horizon=12, depth=2).beam().horizon == 2 and GenerateConfig(horizon=3).beam().horizon == 3
    with pytest.raises(InputError, match="1..12"):
        GenerateConfig(horizon=13)


def test_a_study_goes_on_from_its_committed_checkpoints_and_episodes(tmp_path):
    """As a reproduce run's benchmark across sessions (``bench.commit_run``): a study's
    checkpoints, data fingerprints and episodes are committed; the next session trains only
    the missing checkpoint, generates only its point's data (the same as before), and runs no
    episode again."""
    from dataclasses import asdict, replace

    from mpa.evaluation.reproduce import frozen_difference, quick_config
    from mpa.evaluation.run_state import save_run

    cfg = SMALL_STEPS
    committed = tmp_path / "docs_results"

    def session(name, c):
        out = tmp_path / name
        out.mkdir()
        (out / "reproduce.json").write_text(json.dumps(asdict(quick_config()), default=list))
        said = []
        result = run_study("steps", out / "benchmark" / "studies" / "steps", c, SCENES, [0], 4, say=said.append)
        return out, result, said

    first, result, _ = session("s1", cfg)
    written = save_run(first, committed, frozen_difference, say=lambda _m: None)["studies"]["steps"]
    assert written == {
        "models": ["adapter-ad-mlp-T1", "adapter-ad-mlp-T2", "value-T1", "value-T2"],
        "data": ["T1", "T2"],
        "episodes": 2,
    }
    # the study's table and figure are rebuilt from the committed episodes alone
    from bench.results_report import rebuild_studies

    assert rebuild_studies(committed) == [committed / "studies" / "steps"]
    rebuilt = json.loads((committed / "studies" / "steps" / "study.json").read_text())
    assert rebuilt == json.loads((first / "benchmark" / "studies" / "steps" / "study.json").read_text())
    assert (committed / "studies" / "steps" / "study.png").read_bytes()[:4] == b"\x89PNG"
    # and the results page shows it, its figure linked relative to the page
    from bench.results_report import results_page
    from mpa.evaluation.studies import markdown

    (tmp_path / "intro.md").write_text("# Results\n")
    page = results_page(committed, tmp_path / "intro.md", tmp_path / "page.md").read_text()
    assert "## Counterfactual rollout steps T (Figure 7)" in page and markdown(rebuilt).rstrip() in page
    assert "![Counterfactual rollout steps T (Figure 7)](docs_results/studies/steps/study.png)" in page
    # a contents list before the first section links each section by GitHub's anchor
    assert page.index("On this page:") < page.index("\n## ")
    assert "- [Counterfactual rollout steps T (Figure 7)](#counterfactual-rollout-steps-t-figure-7)" in page
    import shutil

    shutil.rmtree(committed / "run" / "studies" / "steps" / "models" / "value-T2")  # the session stopped first
    second, again, said = session("s2", replace(cfg, committed=str(committed)))
    root = second / "benchmark" / "studies" / "steps"
    assert "T=1: counterfactual data" not in said and "T=2: counterfactual data" in said
    assert not (root / "data" / "T1").exists()
    assert json.loads((root / "regenerated.json").read_text())["T2"]["same"] is True
    old = first / "benchmark" / "studies" / "steps" / "models" / "value-T2" / "model.safetensors"
    assert (root / "models" / "value-T2" / "model.safetensors").read_bytes() == old.read_bytes()
    # the T=2 agent's fingerprint is another (a checkpoint trained again, if to the same weights,
    # is not the one the committed episode ran with): that episode runs again, to the same
    # numbers; the T=1 agent loads only committed checkpoints, and its episode is taken
    assert any("1 episodes from" in m and "1 made with other checkpoints" in m for m in said)
    assert len(list((root / "eval").rglob("record.json"))) == 1
    assert again["splits"] == result["splits"]
    # committed again: a session with every checkpoint committed needs no data and runs nothing
    written = save_run(second, committed, frozen_difference, say=lambda _m: None)["studies"]["steps"]
    assert written["models"] == ["value-T2"]
    third, last, said = session("s3", replace(cfg, committed=str(committed)))
    root = third / "benchmark" / "studies" / "steps"
    assert not (root / "data").exists() and not list((root / "eval").rglob("record.json"))
    assert any("2 episodes from" in m for m in said) and last["splits"] == result["splits"]
    # a session with other settings is refused: the committed checkpoints were made with these
    with pytest.raises(InputError, match="field 'tail'"):
        session("s4", replace(cfg, committed=str(committed), tail=3))


def test_a_study_point_trains_the_checkpoints_its_agents_load():
    """The steps point trains its own Q model and adapter per training seed; with an ensemble
    variant the point's agents load ENSEMBLE Q members (the same for every training seed), so
    the point trains all of them; the modes point trains adapters only, and the samples study
    nothing."""
    from mpa.evaluation.studies import point_checkpoints

    assert point_checkpoints("steps", "ltf", 5, "", (0, 1)) == [
        ("value-T5", 0),
        ("adapter-ltf-T5", 0),
        ("value-T5-e1", 1),
        ("adapter-ltf-T5-e1", 1),
    ]
    variant = "+ensemble=3+pessimism=1+value=value-final"
    assert point_checkpoints("steps", "ltf", 5, variant, (0, 1)) == [
        ("value-T5", 0),
        ("adapter-ltf-T5", 0),
        ("value-T5-e1", 1),
        ("adapter-ltf-T5-e1", 1),
        ("value-T5-e2", 2),
    ]
    assert point_checkpoints("modes", "vad", 4, variant, (0, 1)) == [("adapter-vad-N4", 0), ("adapter-vad-N4-e1", 1)]
    assert point_checkpoints("samples", "vad", 20, variant, (0,)) == []


def test_the_guidance_study_ranks_with_one_q_model_under_an_ensemble_variant():
    """Gradient guidance steers by one Q model: with an ensemble variant every guidance point
    drops the ensemble (all three alike, so they differ by the guidance only) and each agent
    name is a valid MPA configuration; other studies keep the ensemble."""
    from mpa.method.options import MPAConfig

    variant = "+ensemble=3+pessimism=1+value=value-final"
    names = [agent_for("guidance", "ltf", v, variant) for v in ("none", "Q-argmax", "gradient+argmax")]
    assert names == [
        "mpa:ltf+value=value-final+no-q",
        "mpa:ltf+value=value-final",
        "mpa:ltf+value=value-final+guide=0.3",
    ]
    assert [MPAConfig.parse(n).ensemble for n in names] == [1, 1, 1]
    assert MPAConfig.parse(names[2]).guidance == 0.3
    assert agent_for("samples", "ltf", 5, variant) == f"mpa:ltf{variant}+k=5"


def test_a_study_reports_intervals_over_scenes_and_differences_paired_over_scenes(tmp_path):
    """study.json and its table from hand-made episodes (2 points, 4 scenes, 2 training seeds,
    one episode seed): each point's mean over scenes with the bootstrap interval of the scenes'
    means, each training seed's mean, and the second point minus the first, scene by scene."""
    from mpa.evaluation.run import METRICS
    from mpa.evaluation.studies import finish_study, markdown
    from mpa.evaluation.tables import bootstrap_interval

    rng = np.random.default_rng(0)
    score = {(v, s, n): float(rng.uniform(20, 90)) for v in (1, 20) for s in range(4) for n in (0, 1)}
    rows = [
        {
            "agent": agent_for("samples", "ltf", v, "", n),
            "scene": f"scene{s}",
            "split": "unseen",
            "seed": 0,
            **{m: 50.0 for m in METRICS},
            "hdscore": score[v, s, n],
        }
        for (v, s, n) in score
    ]
    spec = {
        "study": "samples",
        "title": "Inference samples K",
        "base": "ltf",
        "x_label": "samples K",
        "values": [1, 20],
        "agents": [agent_for("samples", "ltf", v, "", n) for v in (1, 20) for n in (0, 1)],
        "variant": "",
        "training_seeds": [0, 1],
        "seeds": [0],
        "scenes": [f"scene{s}" for s in range(4)],
    }
    result = finish_study(tmp_path / "samples", spec, rows)
    d = result["splits"]["unseen"]["hdscore"]
    for i, v in enumerate((1, 20)):
        by_scene = [(score[v, s, 0] + score[v, s, 1]) / 2 for s in range(4)]
        assert d["mean"][i] == pytest.approx(np.mean(by_scene))
        assert (d["low"][i], d["high"][i]) == pytest.approx(bootstrap_interval(by_scene))
        assert d["low"][i] < d["mean"][i] < d["high"][i]
        assert d["per_training_seed"][i] == pytest.approx([np.mean([score[v, s, n] for s in range(4)]) for n in (0, 1)])
    diffs = [(score[20, s, 0] + score[20, s, 1] - score[1, s, 0] - score[1, s, 1]) / 2 for s in range(4)]
    assert d["vs_first"][1]["mean"] == pytest.approx(np.mean(diffs))
    assert (d["vs_first"][1]["low"], d["vs_first"][1]["high"]) == pytest.approx(bootstrap_interval(diffs))
    assert d["vs_first"][0]["mean"] == 0.0
    text = markdown(result)
    assert f"{d['mean'][1]:.1f} [{d['low'][1]:.1f}, {d['high'][1]:.1f}]" in text
    assert f"{d['vs_first'][1]['mean']:+.1f} [" in text and "per training seed" in text
    assert json.loads((tmp_path / "samples" / "study.json").read_text())["splits"] == result["splits"]
    assert (tmp_path / "samples" / "study.png").read_bytes()[:4] == b"\x89PNG"
