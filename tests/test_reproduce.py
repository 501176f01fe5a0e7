"""`mpa reproduce` in its smallest form: data -> models (with provenance) -> a selection on
validation scenes -> the benchmark with those models; and a second run resumes without redoing."""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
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
    # the models step alone, two trainings at a time: no selection yet
    partial = reproduce(tmp_path, replace(cfg, workers=2), bench_scenes, until="models")
    assert set(partial) == {"data", "models"} and not (tmp_path / "selection.json").exists()
    # the baseline trained for its budget (2 epochs), with a snapshot after 1; none chosen yet
    budget, snapshot = (tmp_path / "models" / f"epochs-{e}" / "bc-safe" for e in (2, 1))
    assert json.loads((budget / "config.json").read_text())["training"]["epochs_run"] == 2
    assert json.loads((snapshot / "config.json").read_text())["training"]["epochs_run"] == 1
    assert not (tmp_path / "models" / "bc-safe").exists()
    assert not (tmp_path / "data" / "onpolicy-ad-mlp").exists()  # the on-policy round comes after
    result = reproduce(tmp_path, cfg, bench_scenes)
    manifest = tmp_path / "data" / "ad-mlp" / "manifest.json"
    digest = hashlib.sha256(manifest.read_bytes()).hexdigest()
    for name in (
        "adapter-ad-mlp",
        "adapter-ad-mlp-e1",
        "value",
        "value-e1",
        "bc-safe",
        "value-dagger",
        "value-dagger-e1",
        "value-final",
        "value-final-e1",
    ):
        prov = json.loads((tmp_path / "models" / name / "config.json").read_text())["training"]["provenance"]
        assert prov["data"][0] == {"path": str(tmp_path / "data" / "ad-mlp"), "manifest_sha256": digest}, name
        assert prov["seed"] == (1 if name.endswith("-e1") else 0)  # training seeds differ by their seed only
    # the on-policy round: mpa:ad-mlp+paper drove with the models of the first round; value-dagger
    # trained on both datasets
    onpolicy = tmp_path / "data" / "onpolicy-ad-mlp"
    settings = json.loads((onpolicy / "settings.json").read_text())["settings"]
    assert settings["states"] == "agent" and settings["base"] == "mpa:ad-mlp+paper"
    prov = json.loads((tmp_path / "models" / "value-dagger" / "config.json").read_text())["training"]["provenance"]
    assert [d["path"] for d in prov["data"]] == [str(tmp_path / "data" / "ad-mlp"), str(onpolicy)]
    assert prov["data"][1]["manifest_sha256"] == hashlib.sha256((onpolicy / "manifest.json").read_bytes()).hexdigest()
    # the final Q models: each seed's last-round Q trained on, on that round's data, on whole
    # states with the within-state loss
    for name, start in (("value-final", "value-dagger"), ("value-final-e1", "value-dagger-e1")):
        final_training = json.loads((tmp_path / "models" / name / "config.json").read_text())["training"]
        assert final_training["provenance"]["data"] == prov["data"]
        assert final_training["within_state_weight"] == cfg.final_value_within_state_weight > 0
        assert final_training["init"] == str(tmp_path / "models" / start)
        assert final_training["epochs_run"] == cfg.final_value_epochs
    # the choice is the best validation mean, from the validation episodes themselves
    sel = json.loads((tmp_path / "selection.json").read_text())
    assert sel == result["selection"] and sel["split"] == "validation" and sel["scenes"] == ["intersection_left"]
    rows = [json.loads(p.read_text()) for p in (tmp_path / "validation").rglob("metrics.json")]
    summary = summarize([dict(r, split="validation") for r in rows])
    ens, dagger = "+ensemble=2+pessimism=1", "+value=value-dagger"  # the ensemble of the 2 Q models joins,
    final = "+value=value-final"  # the on-policy Q models, and the final ones (whole states)
    options = ("", "+paper", ens, dagger, "+paper" + dagger, ens + dagger, final, "+paper" + final, ens + final)
    means = {v: summary[f"mpa:ad-mlp{v}"]["validation"]["hdscore"]["mean"] for v in options}
    for v in options:
        assert sel["candidates"][v or "(default)"]["mean"] == pytest.approx(means[v])
    assert sel["chosen"] == max(options, key=lambda v: means[v])
    # and the paper configuration's row: the best of its candidates (its Q model of each round)
    assert sel["paper_chosen"] == max(("+paper", "+paper" + dagger, "+paper" + final), key=lambda v: means[v])
    # the baseline's epochs were chosen on validation too: the better of its two checkpoints,
    # from their own validation episodes, is the one the benchmark ran
    chosen = json.loads((tmp_path / "baseline_selection.json").read_text())
    assert chosen == result["baseline_selection"] and chosen["budget_epochs"] == 2
    means = {}
    for e in (1, 2):
        folder = tmp_path / "validation-baselines" / "bc-safe" / f"epochs-{e}"
        ep = [dict(json.loads(p.read_text()), split="validation") for p in folder.rglob("metrics.json")]
        assert [r["scene"] for r in ep] == ["intersection_left"]
        means[e] = summarize(ep)["bc-safe"]["validation"]["hdscore"]["mean"]
        assert chosen["candidates"]["bc-safe"][str(e)] == pytest.approx(means[e])
    best = 2 if means[2] > means[1] else 1
    assert chosen["chosen"] == {"bc-safe": best}
    picked = tmp_path / "models" / f"epochs-{best}" / "bc-safe" / "model.safetensors"
    assert (tmp_path / "models" / "bc-safe" / "model.safetensors").read_bytes() == picked.read_bytes()
    # the benchmark ran after the choice, with the rebuilt models
    main = json.loads((tmp_path / "benchmark" / "main" / "summary.json").read_text())["agents"]
    paper = f"mpa:ad-mlp{sel['paper_chosen']}"
    assert f"mpa:ad-mlp{sel['chosen']}" in main and paper in main and "bc-safe" in main
    assert "diffusion" not in main  # a baseline the run did not train: no shipped model joins its tables
    # the MPA rows pool their two training seeds (adapter-ad-mlp-e1 with value-e1 is the second)
    assert main[paper]["unseen"]["training_seeds"] == [0, 1]
    assert main["bc-safe"]["unseen"]["training_seeds"] == [0]
    report = (tmp_path / "benchmark" / "report.md").read_text()  # the studies train as the run does
    assert '"study_training_seeds": [0, 1]' in report and '"tail": 0' in report
    episode = next((tmp_path / "benchmark" / "main").rglob("metrics.json"))
    assert json.loads(episode.read_text())["models"] == [str(tmp_path / "models")]
    # a second run resumes: nothing is retrained, the frozen choice stays
    before = {p: p.stat().st_mtime_ns for p in (tmp_path / "models").rglob("config.json")}
    for name in ("selection.json", "baseline_selection.json"):
        before[tmp_path / name] = (tmp_path / name).stat().st_mtime_ns
    again = reproduce(tmp_path, cfg, bench_scenes)
    assert again["selection"] == sel and again["baseline_selection"] == chosen
    assert all(p.stat().st_mtime_ns == t for p, t in before.items())


@pytest.mark.slow
def test_shipped_models_round_trip_and_seed_a_run_without_data(tmp_path, monkeypatch, capsys):
    """bench.ship_models: a run's checkpoints go to assets/ (adapters and Q under mpa/, baselines
    under policies/), and a new run seeded from assets/ trains nothing and needs no data."""
    from bench.ship_models import main as ship

    cfg = quick_config(  # without snapshots the budget's checkpoint is the baseline: nothing to choose
        bases=("ad-mlp",),
        baselines=("ad-mlp-cf",),
        baseline_snapshots=(),
        train_scene_dirs=(STRAIGHT,),
        members=1,
        onpolicy=False,
    )
    run = tmp_path / "run"
    reproduce(run, cfg, [], until="models")
    monkeypatch.setenv("MPA_ASSETS", str(tmp_path / "assets"))
    earlier = tmp_path / "assets" / "mpa" / "value-old"  # an earlier run's model
    shutil.copytree(run / "models" / "value", earlier)
    base = tmp_path / "assets" / "policies" / "ad-mlp"  # a base policy: no run trains it
    shutil.copytree(run / "models" / "ad-mlp-cf", base)
    assert ship(["--from", str(run)]) == 0
    assert earlier.is_dir() and "value-old" in capsys.readouterr().err  # kept, and said
    assert ship(["--from", str(run), "--prune"]) == 0
    assert not earlier.exists() and base.is_dir()  # pruned; the base policy stays
    assert json.loads(capsys.readouterr().out)["removed"] == ["value-old"]
    for kind, name in (("mpa", "adapter-ad-mlp"), ("mpa", "value"), ("policies", "ad-mlp-cf")):
        shipped = (tmp_path / "assets" / kind / name / "model.safetensors").read_bytes()
        assert shipped == (run / "models" / name / "model.safetensors").read_bytes()
    seeded = tmp_path / "seeded"
    assert ship(["--to", str(seeded)]) == 0
    monkeypatch.delenv("MPA_ASSETS")  # the base policies: the real shipped ones
    reproduce(seeded, cfg, [], until="models")
    assert not (seeded / "data").exists()  # every model was there: no data generated
    assert ship(["--from", str(tmp_path / "nowhere")]) == 2  # not a run folder: refused
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine")
    assert ship(["--to", str(tmp_path / "foreign")]) == 2  # a folder reproduce did not write
    assert (tmp_path / "foreign" / "notes.txt").read_text() == "mine"


def test_reproduce_refuses_validation_scenes_in_the_benchmark(tmp_path):
    cfg = quick_config(train_scene_dirs=(STRAIGHT,))
    with pytest.raises(InputError, match="validation"):
        reproduce(tmp_path, cfg, [("intersection_left", TURN, "validation")])
    with pytest.raises(InputError, match="unknown base"):
        quick_config(bases=("uniad",))
    with pytest.raises(InputError, match="unknown step"):
        reproduce(tmp_path / "other", quick_config(train_scene_dirs=(STRAIGHT,)), [], until="tables")


def test_one_weighting_chooses_a_star_and_the_paper_configurations_selection(tmp_path):
    """``weights``: every adapter and policy baseline trains on the a* of those weights, and
    every +paper agent of the run (on-policy round, selection candidates) selects with them;
    a run goes on only with the weights it was made with."""
    from mpa.evaluation.reproduce import candidates, train_jobs
    from mpa.evaluation.reproduce.config import check_resume
    from mpa.method.options import MPAConfig

    w = (0.25, 1.0, 30.0, 1.0)
    cfg = quick_config(bases=("ltf",), baselines=("bc-safe",), train_scene_dirs=(STRAIGHT,), weights=w)
    jobs = train_jobs(cfg, {"ltf": tmp_path / "data"})
    assert {j.weights for j in jobs if j.kind in ("adapter", "baseline")} == {w}
    paper = [c for c in candidates(cfg) if "+paper" in c]
    assert paper and all(c.startswith("+paper+route=0.25+collision=1.5") for c in paper)
    for c in paper:
        parsed = MPAConfig.parse(f"mpa:ltf{c}")
        assert tuple(np.asarray(parsed.weights) * (1, 1, 20, 1)) == w
    assert "" in candidates(cfg)  # the code's default keeps its own weighting
    # resuming: the same weights go on, others are refused naming the file and field
    path = tmp_path / "reproduce.json"
    from dataclasses import asdict

    written = json.loads(json.dumps(asdict(cfg)))  # as reproduce writes it
    path.write_text(json.dumps(written))
    check_resume(path, cfg)
    with pytest.raises(InputError, match=r"reproduce.json: field 'weights'"):
        check_resume(path, replace(cfg, weights=(1.0, 1.0, 20.0, 1.0)))
    with pytest.raises(InputError, match=r"field 'tail'"):
        check_resume(path, replace(cfg, tail=28))
    with pytest.raises(InputError, match=r"field 'tail_counts'"):
        check_resume(path, replace(cfg, tail_counts="obstacles_ahead"))
    del written["weights"]  # a run from before the knob: made with the default weights
    path.write_text(json.dumps(written))
    check_resume(path, replace(cfg, weights=(1.0, 1.0, 20.0, 1.0)))
    with pytest.raises(InputError, match=r"field 'weights'"):
        check_resume(path, cfg)
    with pytest.raises(InputError, match="not all 0"):
        quick_config(weights=(0, 0, 0, 0))
    with pytest.raises(InputError, match="reproduce weights"):
        quick_config(weights=(1, 1, 20))


def test_reproduce_refuses_bad_weights_before_writing(tmp_path):
    from typer.testing import CliRunner

    from mpa.cli import app

    for bad in ("1,1,20", "1,1,20,-1", "a,b,c,d"):
        r = CliRunner().invoke(app, ["reproduce", "--out", str(tmp_path / "run"), "--weights", bad])
        assert r.exit_code == 2 and "--weights" in r.output, r.output
        assert not (tmp_path / "run").exists()


def test_reproduce_cli_picks_baselines_and_training_seeds(tmp_path, monkeypatch):
    """--baselines and --members reach the run's configuration (a small run of one base, one
    training seed, no baselines); an unknown baseline is refused before anything is written."""
    from typer.testing import CliRunner

    import mpa.evaluation.reproduce as rep
    from mpa.cli import app

    seen = {}

    def fake_reproduce(out, cfg, scenes, **kwargs):
        seen["cfg"] = cfg
        return {}

    monkeypatch.setattr(rep, "reproduce", fake_reproduce)
    monkeypatch.setattr("mpa.cli.evaluation._eval_scenes", lambda splits, ids, limit: [])
    base = ["reproduce", "--out", str(tmp_path / "run"), "--bases", "ltf"]
    r = CliRunner().invoke(app, [*base, "--baselines", "none", "--members", "1"])
    assert r.exit_code == 0, r.output
    cfg = seen.pop("cfg")
    assert (cfg.bases, cfg.baselines, cfg.members) == (("ltf",), (), 1)
    assert rep.value_names(cfg) == ["value"] and rep.adapter_names(cfg, "ltf") == ["adapter-ltf"]
    assert [j.name for j in rep.train_jobs(cfg, {"ltf": tmp_path})] == ["value", "adapter-ltf"]
    r = CliRunner().invoke(app, [*base, "--baselines", "bc-safe", "--baselines", "diffusion"])
    assert r.exit_code == 0, r.output
    cfg = seen.pop("cfg")
    assert cfg.baselines == ("bc-safe", "diffusion") and seen == {}
    # the baselines' budget and the snapshots the validation chooses among (default 70; 20, 40)
    assert (cfg.baseline_epochs, cfg.baseline_snapshots) == (70, (20, 40))
    assert rep.baseline_epochs_choices(cfg) == (20, 40, 70)
    job = [j for j in rep.train_jobs(cfg, {"ltf": tmp_path}) if j.name == "bc-safe"][0]
    assert job.path == "epochs-70/bc-safe" and job.snapshots == ((20, "epochs-20/bc-safe"), (40, "epochs-40/bc-safe"))
    r = CliRunner().invoke(app, [*base, "--baseline-epochs", "30", "--baseline-snapshots", "25,10,25"])
    assert r.exit_code == 0, r.output
    assert seen.pop("cfg").baseline_snapshots == (10, 25)
    for bad, says in (("30", "fewer than baseline_epochs"), ("1,x", "comma-separated epochs"), ("0", ">= 1")):
        r = CliRunner().invoke(app, [*base, "--baseline-epochs", "30", "--baseline-snapshots", bad])
        assert r.exit_code == 2 and says in r.output and "Traceback" not in r.output, (bad, r.output)
    # --quick keeps the --members, braking check and weights it is given
    quick = [*base, "--quick", "--members", "1", "--tail", "28", "--tail-counts", "obstacles_ahead"]
    r = CliRunner().invoke(app, [*quick, "--weights", "0.25,1,20,1", "--no-onpolicy"])
    assert r.exit_code == 0, r.output
    cfg = seen.pop("cfg")
    assert (cfg.members, cfg.tail, cfg.tail_counts, cfg.weights, cfg.onpolicy, cfg.adapter_epochs) == (
        1,
        28,
        "obstacles_ahead",
        (0.25, 1.0, 20.0, 1.0),
        False,
        1,
    )
    # --committed (earlier sessions' results) reaches the run, with --quick too
    for extra in ([], ["--quick"]):
        r = CliRunner().invoke(app, [*base, *extra, "--committed", str(tmp_path / "results")])
        assert r.exit_code == 0, r.output
        assert seen.pop("cfg").benchmark.committed == str(tmp_path / "results")
    # --onpolicy-agent repeated: one driver per round
    drivers = ["--onpolicy-rounds", "3", "--onpolicy-agent", "", "--onpolicy-agent", "+paper"]
    r = CliRunner().invoke(app, [*base, *drivers])
    assert r.exit_code == 0, r.output
    cfg = seen.pop("cfg")
    assert [cfg.round_driver(n) for n in (1, 2, 3)] == ["", "+paper", "+paper"]
    r = CliRunner().invoke(app, [*base, "--onpolicy-agent", "", "--onpolicy-agent", "+paper"])
    assert r.exit_code == 2 and "2 drivers for 1 on-policy rounds" in r.output, r.output
    r = CliRunner().invoke(app, [*base, "--tail", "28", "--tail-counts", "ahead"])
    assert r.exit_code == 2 and "obstacles_ahead" in r.output, r.output
    r = CliRunner().invoke(app, ["reproduce", "--out", str(tmp_path / "other"), "--baselines", "bc-unsafe"])
    assert r.exit_code == 2 and "bc-unsafe" in r.output, r.output
    assert not (tmp_path / "other").exists()


@pytest.mark.slow
def test_dagger_rounds_drive_with_the_previous_rounds_q_and_aggregate_their_states(tmp_path):
    """--onpolicy-rounds 2: round 2 is driven by the MPA agent with round 1's value-dagger, and
    value-dagger2 learns on the expert data and both rounds' states; both rounds' Q models are
    selection candidates; a run goes on only with the driver it was made with."""
    from mpa.evaluation.reproduce import candidates
    from mpa.evaluation.reproduce.config import check_resume

    cfg = quick_config(bases=("ad-mlp",), baselines=(), train_scene_dirs=(STRAIGHT,), members=1, onpolicy_rounds=2)
    reproduce(tmp_path, cfg, [], until="onpolicy")
    data = tmp_path / "data"
    drivers = [
        json.loads((data / f / "settings.json").read_text())["settings"]["base"]
        for f in ("onpolicy-ad-mlp", "onpolicy2-ad-mlp")
    ]
    assert drivers == ["mpa:ad-mlp+paper", "mpa:ad-mlp+paper+value=value-dagger"]
    prov = lambda n: json.loads((tmp_path / "models" / n / "config.json").read_text())["training"]["provenance"]  # noqa: E731
    assert [d["path"] for d in prov("value-dagger")["data"]] == [str(data / "ad-mlp"), str(data / "onpolicy-ad-mlp")]
    assert [d["path"] for d in prov("value-dagger2")["data"]] == [
        str(data / "ad-mlp"),
        str(data / "onpolicy-ad-mlp"),
        str(data / "onpolicy2-ad-mlp"),
    ]
    assert {"+value=value-dagger", "+paper+value=value-dagger2"} <= set(candidates(cfg))
    with pytest.raises(InputError, match="field 'onpolicy_agent'"):
        check_resume(tmp_path / "reproduce.json", replace(cfg, onpolicy_agent=""))
    with pytest.raises(InputError, match="onpolicy_rounds"):
        quick_config(onpolicy_rounds=0)
    with pytest.raises(InputError, match="previous round"):
        quick_config(onpolicy_rounds=2, onpolicy_agent="+paper+value=value")


def test_per_round_drivers_and_a_run_goes_on_with_more_rounds(tmp_path):
    """One driver per round (the last drives the rounds after it); a run made with fewer rounds
    goes on with new drivers for the new rounds only, and a run file of before per-round drivers
    (one string) reads as that one driver."""
    from mpa.evaluation.reproduce import onpolicy_driver
    from mpa.evaluation.reproduce.config import check_resume

    cfg = quick_config(onpolicy_rounds=3, onpolicy_agent=("", "+paper"), weights=(0.25, 1, 20, 1))
    assert [onpolicy_driver(cfg, "ltf", r) for r in (1, 2, 3)] == [
        "mpa:ltf",
        "mpa:ltf+paper+route=0.25+value=value-dagger",
        "mpa:ltf+paper+route=0.25+value=value-dagger2",
    ]
    assert quick_config(onpolicy_agent="").onpolicy_agent == ("",)
    with pytest.raises(InputError, match="3 drivers for 2 on-policy rounds"):
        quick_config(onpolicy_rounds=2, onpolicy_agent=("", "", "+paper"))
    with pytest.raises(InputError, match="MPA options"):
        quick_config(onpolicy_rounds=2, onpolicy_agent=("", "paper"))
    # round 1 alone may name its Q model; a driver of a later round may not
    quick_config(onpolicy_rounds=2, onpolicy_agent=("+value=value", "+paper"))
    with pytest.raises(InputError, match="previous round"):
        quick_config(onpolicy_rounds=2, onpolicy_agent=("", "+paper+value=value"))

    path = tmp_path / "reproduce.json"
    two = quick_config(onpolicy_rounds=2, onpolicy_agent="")
    old = json.loads(json.dumps(asdict(two), default=list))
    old["onpolicy_agent"] = ""  # as a run file of before per-round drivers holds it
    path.write_text(json.dumps(old))
    check_resume(path, replace(two, onpolicy_rounds=3, onpolicy_agent=("", "", "+paper")))
    check_resume(path, replace(two, onpolicy_rounds=1))
    with pytest.raises(InputError, match="field 'onpolicy_agent'"):
        check_resume(path, replace(two, onpolicy_rounds=3, onpolicy_agent=("", "+paper")))


def test_the_training_budget_table_adds_an_adapter_and_every_rounds_q_model(tmp_path):
    """bench.bench_training_budget on a hand-made run: MPA's minutes per training seed are its
    adapter's plus each Q model's (hand-summed), the baselines' their budget checkpoint's."""
    from bench.bench_training_budget import budgets

    run = tmp_path / "run"
    cfg = {"bases": ["ltf"], "members": 2, "onpolicy_rounds": 2, "baselines": ["bc-safe"], "baseline_epochs": 60}
    cfg["final_value_within_state_weight"] = 0  # no final Q models (the next run has them)
    (run / "models").mkdir(parents=True)
    (run / "reproduce.json").write_text(json.dumps(cfg))
    minutes = {"adapter-ltf": 3, "value": 30, "value-dagger": 26, "value-dagger2": 25, "adapter-ltf-e1": 4}
    minutes |= {"value-e1": 31, "value-dagger-e1": 27, "epochs-60/bc-safe": 80, "epochs-20/bc-safe": 27}
    for name, m in minutes.items():
        (run / "models" / name).mkdir(parents=True)
        (run / "models" / name / "config.json").write_text(json.dumps({"training": {"minutes": m, "epochs_run": 1}}))
    got = budgets(run)
    assert got["mpa"]["ltf, training seed 0"]["minutes"] == 3 + 30 + 26 + 25
    assert got["mpa"]["ltf, training seed 1"]["minutes"] is None  # value-dagger2-e1 is not trained yet
    assert got["baselines"]["bc-safe"] == {"budget": {"minutes": 80, "epochs": 1}, "chosen": None}
    # a run with the final Q models (a run file without the setting has them: its default)
    del cfg["final_value_within_state_weight"]
    (run / "reproduce.json").write_text(json.dumps(cfg))
    assert budgets(run)["mpa"]["ltf, training seed 0"]["minutes"] is None  # value-final is not trained yet
    (run / "models" / "value-final").mkdir()
    (run / "models" / "value-final" / "config.json").write_text(
        json.dumps({"training": {"minutes": 9, "epochs_run": 1}})
    )
    assert budgets(run)["mpa"]["ltf, training seed 0"]["minutes"] == 3 + 30 + 26 + 25 + 9


def test_a_checkpoint_a_time_budget_stopped_early_is_trained_again(tmp_path, monkeypatch):
    """A run's trainings are budgeted in epochs only (no wall-clock cap, which stops a training
    early on a busy machine); a checkpoint of an older run that such a cap stopped before its
    epochs is trained again, a finished one or a chosen baseline is not."""
    from mpa.evaluation.reproduce import TrainJob, run_train_job
    from mpa.evaluation.reproduce.training import train_pending

    models = tmp_path / "models"
    jobs = [
        TrainJob("baseline", "bc-safe", ("d",), 70, 32, 0, folder="epochs-70/bc-safe"),
        TrainJob("baseline", "diffusion", ("d",), 70, 32, 0, folder="epochs-70/diffusion"),
        TrainJob("value", "value", ("d",), 8, 256, 0),
    ]
    for path, run in (("epochs-70/bc-safe", 5), ("epochs-70/diffusion", 7), ("diffusion", 7), ("value", 8)):
        (models / path).mkdir(parents=True)
        (models / path / "config.json").write_text(json.dumps({"training": {"epochs_run": run}}))
    started, said = [], []
    monkeypatch.setattr("mpa.parallel.run_tasks", lambda fn, todo, *a, **k: started.extend(todo))
    train_pending(jobs, models, quick_config(), said.append)
    assert [j.name for j in started] == ["bc-safe"]  # diffusion was chosen already, value is finished
    assert any("stopped before its 70 epochs" in m and "bc-safe" in m for m in said)
    # and the trainings it runs have no time budget
    seen = {}
    monkeypatch.setattr("mpa.method.train.train_value", lambda data, out, tcfg, **kw: seen.update(cfg=tcfg))
    run_train_job(TrainJob("value", "value-x", (str(tmp_path),), 1, 8, 0), str(models))
    assert seen["cfg"].max_minutes is None and seen["cfg"].epochs == 1


def test_the_selection_report_gives_means_over_bases_and_paired_differences():
    """Hand-made episodes: per scene the bases' mean, then the mean over scenes; the paired
    difference per scene; a scene that not every base drove is left out."""
    import re

    from mpa.evaluation.reproduce import selection_markdown

    def ep(agent, scene, hd):
        return {"agent": agent, "scene": scene, "split": "validation", "seed": 0, "hdscore": hd}

    scores = {"": ([10, 20, 30], [30, 40, 50]), "+paper": ([0, 0, 0], [10, 20, 30])}
    rows = [
        ep(f"mpa:{b}{v}", f"s{i}", hd)
        for v, per_base in scores.items()
        for b, values in zip(("a", "b"), per_base)
        for i, hd in enumerate(values)
    ]
    rows += [ep("mpa:a", "s9", 100.0), ep("mpa:a+paper", "s9", 100.0)]  # base b never drove s9
    selection = {"chosen": "", "paper_chosen": "+paper", "candidates": {"(default)": {}, "+paper": {}}, "seeds": [0]}
    text = selection_markdown(rows, selection, ("a", "b"))
    default = next(line for line in text.splitlines() if line.startswith("| `(default)`"))
    paper = next(line for line in text.splitlines() if line.startswith("| `+paper`"))
    assert default.startswith("| `(default)` | 3 | 30.0 [") and paper.startswith("| `+paper` | 3 | 10.0 [")
    # default - paper per scene: 15, 20, 25 -> +20.0, its interval inside [15, 25]
    low, high = map(float, re.search(r"\+20\.0 \[([-+.\d]+), ([-+.\d]+)\]", default).groups())
    assert 15 <= low <= 20 <= high <= 25
    assert "-20.0 [" in paper and paper.endswith("| - |")


def test_a_baseline_with_its_own_schedule_trains_and_is_chosen_on_its_epochs(tmp_path):
    """The -anchored rows train for their own 10 epochs with snapshots 1 and 3
    (BASELINE_SCHEDULES), the others for the run's budget; the validation chooses each among its
    own epochs; a run whose budget is shorter (--quick: 2) caps them at it."""
    from mpa.evaluation.reproduce import baseline_epochs_choices, baseline_schedule, epochs_folder, train_jobs

    cfg = quick_config(
        bases=("ltf",),
        baselines=("bc-safe", "bc-safe-anchored", "ad-mlp-cf-anchored"),
        train_scene_dirs=(STRAIGHT,),
        baseline_epochs=70,
        baseline_snapshots=(20, 40),
    )
    jobs = {j.name: j for j in train_jobs(cfg, {"ltf": tmp_path / "data"}) if j.kind == "baseline"}
    for name in ("bc-safe-anchored", "ad-mlp-cf-anchored"):
        anchored = jobs[name]
        assert anchored.epochs == 10
        assert anchored.snapshots == ((1, f"epochs-1/{name}"), (3, f"epochs-3/{name}"))
        assert anchored.folder == f"epochs-10/{name}"
        assert baseline_epochs_choices(cfg, name) == (1, 3, 10)
    plain = jobs["bc-safe"]
    assert plain.epochs == 70 and plain.folder == "epochs-70/bc-safe"
    assert [e for e, _ in plain.snapshots] == [20, 40] and baseline_epochs_choices(cfg, "bc-safe") == (20, 40, 70)
    assert epochs_folder(cfg, name="bc-safe-anchored") == "epochs-10" and epochs_folder(cfg, 3) == "epochs-3"
    assert epochs_folder(cfg, name="bc-safe") == epochs_folder(cfg) == "epochs-70"
    quick = quick_config()  # a budget of 2 epochs, a snapshot after 1
    assert baseline_schedule(quick, "bc-safe-anchored") == (2, (1,)) == baseline_schedule(quick, "bc-safe")


def test_a_baseline_added_to_a_run_later_is_chosen_and_the_frozen_choices_stay(tmp_path, monkeypatch):
    """select_baselines on a run whose baselines were chosen before: the new one is chosen among
    its own epochs (1, 3, 10), from its validation means; the old choices, their evidence,
    budget and time are kept; the chosen snapshot becomes models/NAME."""
    import mpa.evaluation.run as run
    from mpa.evaluation.reproduce import select_baselines
    from mpa.evaluation.tables import METRICS

    score = {"epochs-1": 50.0, "epochs-3": 60.0, "epochs-10": 40.0}  # HDScore of each snapshot

    def fake_evaluate(agents, scenes, seeds, out, *args, models=(), **kwargs):
        value = score[Path(models[0]).name]
        return [
            {"agent": agents[0], "scene": s[0], "split": "validation", "seed": 0, **dict.fromkeys(METRICS, value)}
            for s in scenes
        ]

    monkeypatch.setattr(run, "evaluate", fake_evaluate)
    cfg = quick_config(
        baselines=("bc-safe", "bc-safe-anchored"),
        baseline_epochs=70,
        baseline_snapshots=(20, 40),
        validation_scenes=(("a", "p", "validation"), ("b", "p", "validation")),
    )
    models = tmp_path / "models"
    for e in (1, 3, 10):
        folder = models / f"epochs-{e}" / "bc-safe-anchored"
        folder.mkdir(parents=True)
        (folder / "config.json").write_text(json.dumps({"epochs": e}))
        (folder / "model.safetensors").write_bytes(b"weights after %d" % e)
    (models / "bc-safe").mkdir()  # chosen before, by an earlier session
    (models / "bc-safe" / "config.json").write_text("{}")
    frozen = {
        "chosen": {"bc-safe": 20},
        "candidates": {"bc-safe": {"20": 21.2, "40": 9.1, "70": 8.0}},
        "budget_epochs": 70,
        "frozen_utc": "2026-12-20T10:00:00Z",
    }
    (tmp_path / "baseline_selection.json").write_text(json.dumps(frozen))
    result = select_baselines(tmp_path, cfg, models, say=lambda m: None)
    assert result["chosen"] == {"bc-safe": 20, "bc-safe-anchored": 3}
    assert result["candidates"]["bc-safe"] == frozen["candidates"]["bc-safe"]
    assert result["candidates"]["bc-safe-anchored"] == {"1": 50.0, "3": 60.0, "10": 40.0}
    assert result["budget_epochs_of"] == {"bc-safe": 70, "bc-safe-anchored": 10}
    assert result["frozen_utc"] == result["frozen_utc_of"]["bc-safe"] == "2026-12-20T10:00:00Z"
    assert result["frozen_utc_of"]["bc-safe-anchored"] > "2026-12-20T10:00:00Z"
    assert (models / "bc-safe-anchored" / "model.safetensors").read_bytes() == b"weights after 3"
    assert json.loads((tmp_path / "baseline_selection.json").read_text()) == result


def test_perception_q_models_learn_the_final_q_models_data_through_the_perception(tmp_path):
    """--perception: the expert data of the training scenes trains models/perception; value-bev
    learns from scratch and value-bev-final from it, on the final Q models' data, with the
    perception's weights frozen in as their scene encoder, and value-twin / value-twin-final the
    same way with LTF's encoder; a second call trains nothing."""
    from safetensors.numpy import load_file

    from mpa.method.checkpoint import load_model

    cfg = quick_config(bases=("ad-mlp",), baselines=(), train_scene_dirs=(STRAIGHT,), members=1, perception=True)
    said: list[str] = []
    reproduce(tmp_path, cfg, [], say=said.append, until="onpolicy")
    epochs = [m for m in said if m.startswith("the BEV perception: epoch")]  # progress while it trains
    assert len(epochs) == cfg.perception_epochs == 1 and epochs[0].startswith("the BEV perception: epoch 1/1, loss ")
    models = tmp_path / "models"
    meta = lambda n: json.loads((models / n / "config.json").read_text())  # noqa: E731
    assert meta("perception")["kind"] == "perception"
    assert meta("perception")["training"]["data"] == [str(tmp_path / "data" / "expert" / "train.zarr")]
    data_of = lambda n: [d["path"] for d in meta(n)["training"]["provenance"]["data"]]  # noqa: E731
    assert data_of("value-bev") == data_of("value-bev-final") == data_of("value-final")
    assert meta("value-bev-final")["training"]["init"] == str(models / "value-bev")
    assert meta("value-bev-final")["training"]["within_state_weight"] == cfg.final_value_within_state_weight
    perception = load_file(models / "perception" / "model.safetensors")
    for name in ("value-bev", "value-bev-final"):
        assert meta(name)["config"]["encoder"] == "perception"
        q = load_model(models / name, "value", device="cpu")
        for k, v in perception.items():  # frozen: the perception's weights
            np.testing.assert_array_equal(q.encoder.state_dict()[k].numpy(), v)
    # the twins: the same stages and data with LTF's encoder
    assert data_of("value-twin") == data_of("value-twin-final") == data_of("value-bev")
    assert meta("value-twin-final")["training"]["init"] == str(models / "value-twin")
    assert meta("value-twin")["config"]["encoder"] == meta("value-final")["config"]["encoder"] == "ltf"
    # an MPA agent drives with either: the perception's and LTF's Q values of the same candidates differ
    from mpa.config import SimConfig
    from mpa.episodes.runner import run_episode
    from mpa.registry import make_agent
    from mpa.scene.io import load_scene

    q = {}
    for name in ("value-bev-final", "value-twin-final"):
        agent = f"mpa:ad-mlp+value={name}"
        driver = make_agent(agent, models=(str(models),))
        rec = run_episode(load_scene(STRAIGHT), driver, 0, SimConfig(max_steps=3), agent)
        q[name] = rec.arrays.candidate_q
        assert rec.num_steps == 3 and q[name].shape[1] > 1 and np.isfinite(q[name]).all()
    assert not np.allclose(q["value-bev-final"][0], q["value-twin-final"][0])
    stamps = {n: (models / n / "model.safetensors").stat().st_mtime_ns for n in ("perception", "value-bev-final")}
    reproduce(tmp_path, cfg, [], until="onpolicy")
    assert stamps == {n: (models / n / "model.safetensors").stat().st_mtime_ns for n in stamps}
    with pytest.raises(InputError, match="perception"):
        quick_config(perception=True, onpolicy=False)


def test_the_fallback_round_drives_with_the_stop_and_fine_tunes_the_final_q_models_on_it(tmp_path):
    """--fallback-round: after value-final, each base's paper configuration with value-final and
    the braking check's stop among its candidates drives the training scenes, and value-final-fb
    starts from value-final and learns on value-final's data and that round; its +fallback variants are selection
    candidates; a second call trains nothing; without final Q models it is refused."""
    from mpa.evaluation.reproduce import candidates, run_models

    cfg = quick_config(
        bases=("ad-mlp",),
        baselines=(),
        train_scene_dirs=(STRAIGHT,),
        members=1,
        fallback_round=True,
        weights=(0.25, 1, 20, 1),
    )
    reproduce(tmp_path, cfg, [], until="onpolicy")
    folder = tmp_path / "data" / "onpolicy-fallback-ad-mlp"
    settings = json.loads((folder / "settings.json").read_text())["settings"]
    assert settings["base"] == "mpa:ad-mlp+paper+route=0.25+value=value-final+fallback"
    assert settings["states"] == "agent" and settings.get("tail", 0) == cfg.tail
    models = tmp_path / "models"
    training = json.loads((models / "value-final-fb" / "config.json").read_text())["training"]
    assert training["init"] == str(models / "value-final")
    final = json.loads((models / "value-final" / "config.json").read_text())["training"]["provenance"]["data"]
    # the final Q models' data, then the fallback round: on the round alone they learn to stop everywhere
    assert [d["path"] for d in training["provenance"]["data"]] == [d["path"] for d in final] + [str(folder)]
    assert training["epochs_run"] == cfg.fallback_value_epochs
    assert training["within_state_weight"] == cfg.final_value_within_state_weight
    assert "value-final-fb" in run_models(cfg)
    assert {"+value=value-final-fb+fallback", "+paper+route=0.25+value=value-final-fb+fallback"} <= set(candidates(cfg))
    stamp = (models / "value-final-fb" / "model.safetensors").stat().st_mtime_ns
    reproduce(tmp_path, cfg, [], until="onpolicy")
    assert (models / "value-final-fb" / "model.safetensors").stat().st_mtime_ns == stamp
    with pytest.raises(InputError, match="fallback_round"):
        quick_config(fallback_round=True, onpolicy=False)
