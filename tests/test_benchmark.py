"""The benchmark in its smallest form (CI's smoke version of `mpa benchmark --quick`): every
table and study is produced, and the report's numbers are those of the results folders."""

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mpa.cli import app
from mpa.errors import InputError
from mpa.evaluation.benchmark import BenchmarkConfig, passes, run_benchmark, table_passes
from mpa.evaluation.presets import ablation_agents, main_agents
from mpa.method.options import MPAConfig
from mpa.scene.catalog import resolve_scene

STRAIGHT, TURN = str(resolve_scene("straight_lead")), str(resolve_scene("intersection_left"))
SCENES = [
    ("straight_lead", STRAIGHT, "in_domain"),
    ("straight_lead", STRAIGHT, "unseen"),
    ("intersection_left", TURN, "safety_critical"),
]


@pytest.mark.slow
def test_quick_benchmark_writes_every_table_and_study(tmp_path):
    cfg = BenchmarkConfig(
        seeds=(0,), quick=True, max_steps=3, study_base="ad-mlp", train_scene_dirs=(STRAIGHT,), workers=2
    )
    report = run_benchmark(tmp_path, SCENES, cfg)
    main = json.loads((tmp_path / "main" / "summary.json").read_text())["agents"]
    assert set(main) == set(main_agents()) and set(main["mpa:ltf"]) == {"in_domain", "unseen", "safety_critical"}
    abl = json.loads((tmp_path / "ablations" / "summary.json").read_text())["agents"]
    assert set(abl) == set(ablation_agents()) and "in_domain" not in abl["mpa:vad+paper+no-adapter"]
    for name in ("samples", "guidance", "modes", "steps"):
        study = json.loads((tmp_path / "studies" / name / "study.json").read_text())
        assert len(study["values"]) == 2 and (tmp_path / "studies" / name / "study.png").is_file()
        assert study["title"] in report
    # the report quotes the tables' means
    e = main["mpa:ltf"]["unseen"]["hdscore"]
    rows = [line for line in report.splitlines() if line.startswith("| mpa:ltf | ")]
    assert any(line.endswith(f"| {e['mean']:.1f} |") for line in rows)  # one seed, one scene: the mean alone
    episodes = (tmp_path / "main" / "episodes.csv").read_text().splitlines()
    assert len(episodes) == 1 + len(main_agents()) * len(SCENES)  # every episode, one line each
    assert "mpa:ltf+paper" in main and "mpa:ltf - ltf" in report  # the paired difference to the base
    assert (tmp_path / "report.md").read_text() == report


def test_benchmark_bad_parts_and_missing_splits(tmp_path):
    with pytest.raises(InputError, match="unknown benchmark parts"):
        BenchmarkConfig(parts=("tables",))
    with pytest.raises(InputError, match="no scenes of the splits"):
        run_benchmark(tmp_path, SCENES[:1], BenchmarkConfig(parts=("ablations",)))
    r = CliRunner().invoke(app, ["benchmark", "--parts", "figure9", "--out", str(tmp_path / "b")])
    assert r.exit_code == 2 and "unknown benchmark parts" in r.output
    r = CliRunner().invoke(app, ["benchmark", "--baselines", "bc-unsafe", "--out", str(tmp_path / "c")])
    assert r.exit_code == 2 and "unknown benchmark baselines ['bc-unsafe']" in r.output
    assert not (tmp_path / "c").exists()


def test_the_main_table_has_the_baselines_it_is_given():
    """A run's benchmark rows are the baselines it trained, in the preset's order; by default
    every registered one."""
    from mpa.evaluation.benchmark import part_agents
    from mpa.evaluation.reproduce import benchmark_config, quick_config
    from mpa.registry import BASELINES

    everything = part_agents("main", BenchmarkConfig())
    assert [a for a in everything if a in BASELINES] == list(BASELINES)
    two = part_agents("main", BenchmarkConfig(baselines=("diffusion", "bc-safe")))
    assert [a for a in two if a in BASELINES] == ["bc-safe", "diffusion"]
    assert [a for a in two if a not in BASELINES] == [a for a in everything if a not in BASELINES]
    assert not any(a in BASELINES for a in part_agents("main", BenchmarkConfig(baselines=())))
    run = benchmark_config(quick_config(baselines=("bc-safe-anchored",)), {"chosen": "", "candidates": {}}, Path("m"))
    assert run.baselines == ("bc-safe-anchored",)


def test_scene_limits_spread_over_layouts():
    from mpa.evaluation.benchmark import _split_scenes

    scenes = [(f"B_{kind}_{i}", "p", "unseen") for i, kind in enumerate(["straight", "straight", "curve", "merge"])]
    scenes += [("A_straight_sc_cut_in_9", "p", "safety_critical")]
    picked = _split_scenes(scenes, ("unseen",), 3)
    assert [s[0] for s in picked] == ["B_straight_0", "B_curve_2", "B_merge_3"]
    assert len(_split_scenes(scenes, ("unseen", "safety_critical"), 0)) == 5


def test_the_mpa_rows_run_once_per_training_seed():
    from mpa.evaluation.benchmark import with_training_seeds

    agents = ["ltf", "mpa:ltf+paper", "oracle:mpa:ltf+route=1", "bc-safe"]
    assert with_training_seeds(agents, (0, 1, 2)) == [
        "ltf",
        "mpa:ltf+paper",
        "mpa:ltf+paper+train_seed=1",
        "mpa:ltf+paper+train_seed=2",
        "oracle:mpa:ltf+route=1",
        "bc-safe",
    ]
    assert with_training_seeds(agents, (0,)) == agents
    assert with_training_seeds(agents, (0, 1), bases=("vad",)) == agents  # only the bases trained per seed
    for bad in ((), (-1,), (100,)):
        with pytest.raises(InputError, match="training seeds"):
            BenchmarkConfig(training_seeds=bad)


def test_the_paper_rows_select_with_the_runs_weights():
    """Every +paper row (main and ablations) carries the weights its a* was chosen with; the
    validated selection replaces the default row without its weights repeated, and the oracle
    of MPA's selection ranks with the same weights; the default row keeps its own weighting."""
    from mpa.evaluation.benchmark import part_agents
    from mpa.evaluation.presets import selection_oracle

    cfg = BenchmarkConfig(weights=(0.25, 1.0, 20.0, 1.0), selection="+paper+route=0.25+value=value-dagger")
    main = part_agents("main", cfg)
    assert "mpa:ltf+paper+route=0.25" in main and "mpa:ltf+paper" not in main
    assert "mpa:ltf+paper+route=0.25+value=value-dagger" in main  # the chosen variant, weights once
    assert "oracle:mpa:ltf+route=0.25" in main and "oracle:mpa:ltf+route=1" not in main and "ltf" in main
    assert selection_oracle("vad") == "oracle:mpa:vad+route=1"  # the paper's weights
    assert selection_oracle("vad", (2.0, 1.0, 10.0, 1.0)) == "oracle:mpa:vad+route=2+collision=0.5"
    ablations = part_agents("ablations", cfg)
    assert "mpa:vad+paper+route=0.25+no-collision" in ablations
    assert all("+paper+route=0.25" in a for a in ablations if "+paper" in a)
    assert part_agents("main", BenchmarkConfig()) == [*main_agents()]  # the defaults: the preset itself
    with pytest.raises(InputError, match="benchmark weights"):
        BenchmarkConfig(weights=(1.0, float("nan"), 20.0, 1.0))


def test_a_run_with_the_braking_check_gets_the_oracle_of_its_q_targets():
    """The main table's selection oracle ranks with T-step returns; a run whose Q models learn
    returns with the braking check also gets, beside each, the oracle with those returns."""
    from mpa.evaluation.benchmark import part_agents
    from mpa.evaluation.presets import braking_oracle

    w = (0.25, 1.0, 20.0, 1.0)
    main = part_agents("main", BenchmarkConfig(weights=w, tail=28, tail_counts="obstacles_ahead"))
    for base in ("ad-mlp", "ltf", "vad"):
        i = main.index(f"oracle:mpa:{base}+route=0.25")
        assert main[i + 1] == f"oracle-ahead:mpa:{base}+route=0.25"  # the twin right beside it
    assert "oracle:ltf" in main and "oracle-ahead:ltf" not in main  # the augmentation oracle: no twin
    tail = part_agents("main", BenchmarkConfig(weights=w, tail=28))
    assert "oracle-tail:mpa:ltf+route=0.25" in tail and not any(a.startswith("oracle-ahead") for a in tail)
    for no_check in (BenchmarkConfig(weights=w), BenchmarkConfig(weights=w, tail=12)):  # no family for 12
        assert not any(a.startswith(("oracle-ahead", "oracle-tail")) for a in part_agents("main", no_check))
    assert not any(a.startswith("oracle-") for a in part_agents("ablations", BenchmarkConfig(tail=28)))
    assert braking_oracle("oracle:ltf", 28, "obstacles_ahead") is None  # the augmentation oracle stays as it is
    with pytest.raises(InputError, match="obstacles_ahead"):
        braking_oracle("oracle:mpa:ltf", 28, "anything")


def test_the_paper_rows_use_their_validated_q_model():
    """With the paper configuration's validated form (its Q model chosen on validation), its main
    and ablation rows use it, per training seed in the main table; the default row takes the
    validated selection, also when that is a +paper variant itself; the main and ablation rows
    per training seed."""
    from mpa.evaluation.benchmark import part_agents
    from mpa.evaluation.reproduce import paper_choice

    paper = "+paper+route=0.25+value=value-dagger2"
    cfg = BenchmarkConfig(weights=(0.25, 1, 20, 1), selection="+value=value-dagger2", paper_variant=paper)
    main = part_agents("main", cfg)
    assert "mpa:ltf+paper+route=0.25+value=value-dagger2" in main and "mpa:ltf+paper+route=0.25" not in main
    assert "mpa:ltf+paper+route=0.25+value=value-dagger2+comfort" in main  # the comfort row: the same Q, filtered
    seeded = part_agents("main", BenchmarkConfig(**{**cfg.__dict__, "training_seeds": (0, 1)}))
    assert "mpa:ltf+paper+route=0.25+value=value-dagger2+train_seed=1" in seeded
    # the ablations too run once per training seed (one seed's Q model misleads: docs/results.md)
    seeded = part_agents("ablations", BenchmarkConfig(**{**cfg.__dict__, "training_seeds": (0, 1)}))
    assert "mpa:vad+paper+route=0.25+value=value-dagger2+no-q+train_seed=1" in seeded
    assert "vad" in seeded and "vad+train_seed=1" not in seeded  # a base policy has no training seed
    ablations = part_agents("ablations", cfg)
    assert "mpa:vad+paper+route=0.25+value=value-dagger2+no-q" in ablations
    assert all(paper in a for a in ablations if "+paper" in a)
    same = part_agents("main", BenchmarkConfig(weights=(0.25, 1, 20, 1), selection=paper, paper_variant=paper))
    assert same.count("mpa:ltf+paper+route=0.25+value=value-dagger2") == 1
    evidence = {"(default)": {"mean": 70.0}, "+paper+route=0.25": {"mean": 7.0}, paper: {"mean": 44.7}}
    assert paper_choice(evidence) == paper and paper_choice({"(default)": {"mean": 1.0}}) == ""
    with pytest.raises(InputError, match="paper_variant"):
        BenchmarkConfig(paper_variant="+value=value-dagger2")


def test_the_studies_measure_the_runs_method(tmp_path, monkeypatch):
    """Inside a run, every study gets the validated variant, the run's checkpoints, its a* weights
    and braking check and the training seeds of its points; the modes study the run's data."""
    import mpa.evaluation.studies as studies

    seen = {}

    def fake_study(name, root, cfg, scenes, seeds, max_steps, progress, say, count=None):
        seen[name] = cfg
        return {"title": name, "study": name, "splits": {}, "seeds": seeds, "x_label": name, "values": []}

    monkeypatch.setattr(studies, "run_study", fake_study)
    cfg = BenchmarkConfig(
        parts=("modes", "samples"),
        selection="+value=value-dagger2",
        models=("run/models",),
        weights=(0.25, 1, 20, 1),
        tail=28,
        tail_counts="obstacles_ahead",
        study_training_seeds=(0, 1),
        study_data=("run/data/ltf",),
    )
    run_benchmark(tmp_path / "b", [("s", "p", "unseen")], cfg)
    for name, data in (("modes", ("run/data/ltf",)), ("samples", ())):
        c = seen[name]
        assert (c.variant, c.models, c.weights, c.tail, c.tail_counts, c.training_seeds, c.data) == (
            "+value=value-dagger2",
            ("run/models",),
            (0.25, 1.0, 20.0, 1.0),
            28,
            "obstacles_ahead",
            (0, 1),
            data,
        )


def test_every_table_and_study_covers_its_scenes_before_the_main_tables_get_more_seeds():
    cfg = BenchmarkConfig(seeds=(0, 1, 2), ablation_seeds=(0,))
    studies = [("samples", [0]), ("guidance", [0]), ("modes", [0]), ("steps", [0])]
    assert passes(cfg) == [("main", [0]), ("ablations", [0]), *studies, ("main", [0, 1, 2])]
    assert table_passes(cfg) == [("main", [0]), ("ablations", [0]), ("main", [0, 1, 2])]
    assert passes(BenchmarkConfig(seeds=(0,))) == [("main", [0]), ("ablations", [0]), *studies]
    assert table_passes(BenchmarkConfig(parts=("ablations",), seeds=(0, 1))) == [("ablations", [0])]
    one_study = BenchmarkConfig(parts=("main", "steps"), seeds=(0, 1))
    assert passes(one_study) == [("main", [0]), ("steps", [0]), ("main", [0, 1])]
    assert passes(BenchmarkConfig(parts=("main",), seeds=(0, 1))) == [("main", [0, 1])]


def test_the_progress_of_a_committed_benchmark_counts_its_passes(tmp_path):
    from dataclasses import asdict

    from bench.benchmark_progress import markdown, progress
    from mpa.evaluation.reproduce import ReproduceConfig
    from mpa.evaluation.run import METRICS
    from mpa.evaluation.tables import episodes_csv
    from mpa.scene.catalog import list_scenes

    run = tmp_path / "run"
    run.mkdir()
    (run / "reproduce.json").write_text(json.dumps(asdict(ReproduceConfig()), default=list))
    (run / "selection.json").write_text(json.dumps({"chosen": "+margin=3", "paper_chosen": "+paper", "candidates": {}}))
    unseen = [e["id"] for e in list_scenes() if e["split"] == "unseen"]
    episode = {"split": "unseen", "steps": 9, "termination": "", "max_steps": 200, "models_sha256": "x", "code": "c"}
    episode |= dict.fromkeys(METRICS, 1.0)
    rows = [{**episode, "agent": "ltf", "scene": unseen[0], "seed": s} for s in (0, 1)]
    rows += [{**episode, "agent": "mpa:ltf+margin=3", "scene": unseen[1], "seed": 0}]
    rows += [{**episode, "agent": "mpa:ltf", "scene": unseen[1], "seed": 0}]  # not the chosen row: not planned
    (tmp_path / "main.csv").write_text(episodes_csv(rows))
    report = progress(tmp_path)
    cells = {(p["part"], len(p["seeds"]), p["split"]): p for p in report["passes"]}
    first, every = cells[("main", 1, "unseen")], cells[("main", 3, "unseen")]
    assert first["committed"] == 2 and every["committed"] == 3  # seed 1 of ltf counts in the second pass only
    assert every["planned"] == 3 * first["planned"] == 3 * first["agents"] * len(unseen)
    assert cells[("ablations", 1, "unseen")]["committed"] == 0
    assert [p["part"] for p in report["passes"]][:1] == ["main"] and "| main | 0, 1, 2 | unseen |" in markdown(report)


def test_the_progress_of_a_folder_without_a_run_is_a_clear_error(tmp_path):
    import typer

    from bench.benchmark_progress import main

    cli = typer.Typer()
    cli.command()(main)
    result = CliRunner().invoke(cli, ["--results", str(tmp_path)])
    assert result.exit_code == 2 and "reproduce.json" in result.output and "Traceback" not in result.output


def test_the_default_rows_second_row_takes_the_validated_selection():
    """The main table's second row of the default variant is the validated selection with its
    own option after it; the paper rows and the other agents are left as they are."""
    from mpa.evaluation.benchmark import part_agents, with_selection
    from mpa.registry import DEFAULT_SECOND_ROW

    sel = "+ensemble=3+pessimism=1+value=value-final"
    assert with_selection("mpa:ltf", sel) == f"mpa:ltf{sel}"
    assert with_selection("mpa:ltf+augment=unsafe", sel) == f"mpa:ltf{sel}+augment=unsafe"
    for other in ("mpa:ltf+paper+comfort", "ltf", "oracle:mpa:ltf+route=0.25"):
        assert with_selection(other, sel) == other
    main = part_agents("main", BenchmarkConfig(selection=sel, training_seeds=(0, 1)))
    assert f"mpa:vad{sel}{DEFAULT_SECOND_ROW}" in main and f"mpa:vad{sel}{DEFAULT_SECOND_ROW}+train_seed=1" in main
    assert f"mpa:vad{DEFAULT_SECOND_ROW}" not in main
    # the third row (a second Q family) likewise: the validated selection, its option after it
    from mpa.registry import DEFAULT_THIRD_ROW

    assert f"mpa:ltf{sel}{DEFAULT_THIRD_ROW}" in main and f"mpa:ltf{sel}{DEFAULT_THIRD_ROW}+train_seed=1" in main
    assert MPAConfig.parse(f"mpa:ltf{sel}{DEFAULT_THIRD_ROW}").value_folders[3:] == [
        "value-bev-final",
        "value-bev-final-e1",
        "value-bev-final-e2",
    ]
