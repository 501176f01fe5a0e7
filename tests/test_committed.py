"""Committed episodes: a later session's evaluation takes an earlier one's episodes.csv rows of
the same run (same checkpoints) as finished, runs only the rest, and its tables equal a run made
in one session."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from mpa.errors import FormatError
from mpa.evaluation.committed import agent_fingerprint, import_committed, read_committed
from mpa.evaluation.run import evaluate, plan_jobs
from mpa.evaluation.tables import summarize, write_tables
from mpa.resources import assets_dir
from mpa.scene.catalog import resolve_scene

SCENES = [("straight_lead", str(resolve_scene("straight_lead")), "demo")]
AGENT = ["route-follower"]


def _run(out, seeds, committed=None, max_steps=30):
    said, ran = [], []
    rows = evaluate(
        AGENT,
        SCENES,
        seeds,
        out,
        max_steps=max_steps,
        committed=committed,
        say=said.append,
        count=lambda total, done: said.append(f"count {done}/{total}"),
        progress=lambda row: ran.append(row["seed"]),
    )
    write_tables(out, rows, AGENT)
    return rows, said + [f"ran {ran}"]


def test_an_agents_fingerprint_is_the_checkpoints_it_loads(tmp_path, monkeypatch):
    fake = tmp_path / "assets"
    shutil.copytree(assets_dir("policies"), fake / "policies")
    shutil.copytree(assets_dir("mpa"), fake / "mpa")
    monkeypatch.setenv("MPA_ASSETS", str(fake))
    ltf, mpa_ltf = agent_fingerprint("ltf"), agent_fingerprint("mpa:ltf")
    assert len({ltf, mpa_ltf, agent_fingerprint("vad"), agent_fingerprint("route-follower")}) == 4
    # a model folder the agent does not load (a newly trained Q) leaves its fingerprint as it was
    run = tmp_path / "run"
    shutil.copytree(fake / "mpa" / "value", run / "value-final")
    assert agent_fingerprint("mpa:ltf", (str(run),)) == mpa_ltf
    final = agent_fingerprint("mpa:ltf+value=value-final", (str(run),))
    assert final != mpa_ltf  # the same bytes under another name: the folder's name is hashed too
    assert final != agent_fingerprint("mpa:ltf+value=value-dagger")
    # the same checkpoints elsewhere on disk give the same fingerprint; changed bytes another
    moved = tmp_path / "elsewhere"
    shutil.copytree(run, moved)
    assert agent_fingerprint("mpa:ltf+value=value-final", (str(moved),)) == final
    config = fake / "policies" / "ltf" / "config.json"
    config.write_text(config.read_text() + " ")  # the base policy that both agents load
    assert agent_fingerprint("ltf") != ltf and agent_fingerprint("mpa:ltf") != mpa_ltf
    assert agent_fingerprint("vad") == agent_fingerprint("vad")


def test_a_later_session_runs_only_what_the_committed_csv_lacks(tmp_path):
    first, _ = _run(tmp_path / "s1", [0, 1])
    csv = tmp_path / "s1" / "episodes.csv"
    rows = read_committed(csv)
    assert {r["seed"] for r in rows} == {0, 1} and all(r["models_sha256"] == agent_fingerprint(AGENT[0]) for r in rows)
    assert all(r["code"] for r in rows)  # the commit each episode ran on
    # a fresh folder (the next session): the two committed episodes are not run again, seed 2 is
    again, said = _run(tmp_path / "s2", [0, 1, 2], committed=csv)
    assert "2 episodes from" in said[0]
    assert said[1:] == ["count 2/3", "ran [2]"]  # progress follows only the episode run now
    episodes = tmp_path / "s2" / "episodes" / "route-follower" / "straight_lead"
    assert not (episodes / "seed0" / "record.json").exists() and (episodes / "seed2" / "record.json").is_file()
    assert json.loads((episodes / "seed0" / "metrics.json").read_text())["imported_from"] == str(csv)
    by_seed = {r["seed"]: r for r in first}
    for r in again[:2]:
        for m in ("rc", "nc", "dac", "ttc", "com", "hdscore"):
            assert r[m] == by_seed[r["seed"]][m]  # full precision through the CSV
    # the tables of the two sessions equal one session's run of all three seeds
    whole, _ = _run(tmp_path / "one", [0, 1, 2])
    a, b = (summarize(r)["route-follower"]["demo"]["hdscore"] for r in (again, whole))
    np.testing.assert_equal(a, b)  # the same table, intervals included (NaN with one scene)


def test_rows_of_other_checkpoints_or_settings_are_not_taken(tmp_path):
    _run(tmp_path / "s1", [0])
    csv = tmp_path / "s1" / "episodes.csv"
    jobs = plan_jobs(AGENT, SCENES, [0], 30, (), {AGENT[0]: "0" * 16})  # a run with other checkpoints
    report = import_committed(tmp_path / "s2", jobs, csv)
    assert report == {"imported": 0, "other_checkpoints": 1, "not_in_run": 0}
    mine = {AGENT[0]: agent_fingerprint(AGENT[0])}
    jobs = plan_jobs(AGENT, SCENES, [0], 31, (), mine)  # another step limit: another run
    assert import_committed(tmp_path / "s3", jobs, csv)["not_in_run"] == 1
    assert not (tmp_path / "s2" / "episodes").exists() and not (tmp_path / "s3" / "episodes").exists()
    # an episode folder of this run made with other checkpoints is refused on resume
    metrics = tmp_path / "s1" / "episodes" / "route-follower" / "straight_lead" / "seed0" / "metrics.json"
    row = json.loads(metrics.read_text())
    metrics.write_text(json.dumps({**row, "models_sha256": "f" * 16}))
    with pytest.raises(FormatError, match="other checkpoints"):
        _run(tmp_path / "s1", [0])


def test_bad_committed_files_name_the_file_line_and_column(tmp_path):
    _run(tmp_path / "s1", [0])
    good = (tmp_path / "s1" / "episodes.csv").read_text()
    bad = tmp_path / "bad.csv"
    bad.write_text(good.replace("models_sha256", "checkpoints"))
    with pytest.raises(FormatError, match="missing columns"):
        read_committed(bad)
    header, line = good.splitlines()[:2]
    cells = line.split(",")
    cells[header.split(",").index("hdscore")] = "250"
    bad.write_text(header + "\n" + ",".join(cells) + "\n")
    with pytest.raises(FormatError, match="line 2, hdscore"):
        read_committed(bad)
    bad.write_text(good + good.splitlines()[1] + "\n")  # the same episode twice
    jobs = plan_jobs(AGENT, SCENES, [0], 30, (), {AGENT[0]: agent_fingerprint(AGENT[0])})
    with pytest.raises(FormatError, match="twice"):
        import_committed(tmp_path / "s2", jobs, bad)
    demo = str(resolve_scene("straight_lead").parent)
    cmd = [sys.executable, "-m", "mpa.cli", "eval", "--agents", "route-follower", "--scenes", demo]
    proc = subprocess.run(
        [*cmd, "--seeds", "0", "--out", str(tmp_path / "s3"), "--committed", str(tmp_path / "nope.csv")],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and "nope.csv" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "s3").exists()  # refused before the output folder was made


def test_the_report_commits_episodes_and_rebuilds_the_tables_from_them(tmp_path):
    from bench.results_report import commit_episodes, rebuild

    _run(tmp_path / "bench" / "main", [0, 1])
    results = tmp_path / "results"
    (csv,) = commit_episodes(tmp_path / "bench", results)
    assert csv == results / "main.csv" and len(read_committed(csv)) == 2
    # a later session's folder with one more seed: the committed two stay, the third joins
    _run(tmp_path / "later" / "main", [2])
    commit_episodes(tmp_path / "later", results)
    assert sorted(r["seed"] for r in read_committed(csv)) == [0, 1, 2]
    (folder,) = rebuild(results)
    table = (folder / "tables.md").read_text()
    _run(tmp_path / "one", [0, 1, 2])
    assert table == (tmp_path / "one" / "tables.md").read_text()  # the table of one session's run
    # episodes of other checkpoints replace, not join, the committed run
    rows = (tmp_path / "later" / "main" / "episodes.csv").read_text().replace(agent_fingerprint(AGENT[0]), "e" * 16)
    (tmp_path / "later" / "main" / "episodes.csv").write_text(rows)
    commit_episodes(tmp_path / "later", results)
    assert [(r["seed"], r["models_sha256"]) for r in read_committed(csv)] == [(2, "e" * 16)]


def row(agent, seed, fingerprint):
    metrics = dict.fromkeys(("rc", "nc", "dac", "ttc", "com", "hdscore"), 50.0)
    return {"agent": agent, "scene": "s", "split": "validation", "seed": seed, "steps": 5, "termination": "",
            "max_steps": 200, "models_sha256": fingerprint, "code": "c", **metrics}  # fmt: skip


def test_a_merge_replaces_only_the_retrained_agents_rows(tmp_path):
    from mpa.evaluation.committed import merge_committed

    csv = tmp_path / "validation.csv"
    merge_committed([row("a", 0, "1" * 16), row("a", 1, "1" * 16), row("b", 0, "2" * 16)], csv)
    # a later session: b retrained (another fingerprint), c new, a not run at all
    merge_committed([row("b", 1, "3" * 16), row("c", 0, "4" * 16)], csv)
    got = sorted((r["agent"], r["seed"], r["models_sha256"][0]) for r in read_committed(csv))
    assert got == [("a", 0, "1"), ("a", 1, "1"), ("b", 1, "3"), ("c", 0, "4")]
    assert merge_committed([], csv) == 0 and len(read_committed(csv)) == 4


def _old_run_wide_fingerprint(models):
    """The fingerprint episodes recorded before the per-agent one (the definition as it was)."""
    import hashlib

    from mpa.provenance import sha256_file

    roots = [(f"assets/{kind}", assets_dir(kind)) for kind in ("policies", "mpa")]
    roots += [(f"models{i}", m) for i, m in enumerate(models)]
    h = hashlib.sha256()
    for role, root in roots:
        for f in sorted(p for p in root.glob("*/*") if p.name in ("model.safetensors", "config.json")):
            h.update(f"{role}/{f.parent.name}/{f.name} {sha256_file(f)}\n".encode())
    return h.hexdigest()[:16]


def test_the_migration_keeps_only_rows_whose_checkpoints_are_proven_unchanged(tmp_path, monkeypatch):
    from bench.migrate_fingerprints import migrate
    from mpa.evaluation.tables import episodes_csv

    fake, run = tmp_path / "assets", tmp_path / "run"
    shutil.copytree(assets_dir("policies"), fake / "policies")
    (fake / "mpa").mkdir()
    for name in ("adapter-ltf", "adapter-ltf-e1", "value"):
        shutil.copytree(assets_dir("mpa") / name, run / name)
    monkeypatch.setenv("MPA_ASSETS", str(fake))
    before = _old_run_wide_fingerprint([run])  # episodes of the first stage
    shutil.copytree(run / "value", run / "value-final")  # a model trained later
    after = _old_run_wide_fingerprint([run])
    final = "mpa:ltf+value=value-final"
    rows = [row("mpa:ltf", 0, before), row(final, 0, after), row(final, 1, before), row("ltf", 0, "0" * 16)]
    csv = tmp_path / "validation.csv"
    csv.write_text(episodes_csv(rows))
    got, report = migrate(csv, run)
    mine = {a: agent_fingerprint(a, (str(run),)) for a in ("mpa:ltf", final)}
    # value-final cannot have been loaded by an episode made before it existed: that row stays
    by_row = {(r["agent"], r["seed"]): r["models_sha256"] for r in got}
    assert by_row == {
        ("mpa:ltf", 0): mine["mpa:ltf"],
        (final, 0): mine[final],
        (final, 1): before,
        ("ltf", 0): "0" * 16,
    }
    assert (report["migrated"], report["unproven"]) == (2, 2)
    # a checkpoint changed since: no subset of today's files gives the old fingerprint
    config = run / "adapter-ltf-e1" / "config.json"
    config.write_text(config.read_text() + " ")
    assert migrate(csv, run)[1]["migrated"] == 0
    proc = subprocess.run(
        [sys.executable, "-m", "bench.migrate_fingerprints", "--csv", str(csv), "--models", str(run), "--to", str(csv)],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and "new file" in proc.stderr and csv.read_text() == episodes_csv(rows)


def test_the_paper_comparison_pairs_each_mpa_row_with_its_base_by_hand():
    """bench.results_report.paper_comparison: per split and base, the base, the three MPA rows with
    their paired differences over common scenes (hand-computed), the comfort row against the
    paper's, and the paper's VAD cells."""
    from bench.results_report import paper_comparison

    chosen, paper = "+ensemble=3+pessimism=1+value=value-final", "+paper+route=0.25+value=value-final"
    scores = {
        "vad": (20.0, 30.0, 40.0),
        f"mpa:vad{chosen}": (50.0, 50.0, 80.0),
        f"mpa:vad{paper}": (30.0, 20.0),
        f"mpa:vad{paper}+comfort": (26.0, 35.0, 50.0),
        f"mpa:vad{chosen}+augment=unsafe": (50.0, 60.0, 100.0),
    }
    rows = [
        {**row(agent, 0, "1" * 16), "scene": f"s{i}", "split": "unseen", "hdscore": h}
        for agent, hs in scores.items()
        for i, h in enumerate(hs)
    ]
    text = paper_comparison(rows, {"chosen": chosen, "paper_chosen": paper}, ("vad",), (0.25, 1.0, 20.0, 1.0))
    (line,) = [x for x in text.splitlines() if x.startswith("| Unseen")]
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[1] == "vad" and cells[2].startswith("30.0 [") and cells[2].endswith("(3 scenes)")
    assert cells[3].startswith("60.0 [")  # (50 + 50 + 80) / 3
    assert cells[4].startswith("+30.0 [")  # the differences 30, 20, 40
    assert cells[5].startswith("70.0 [") and cells[6].startswith("+40.0 [")  # its second row: 30, 30, 60
    assert cells[7].startswith("+10.0 [")  # minus the validated variant: 0, 10, 20
    assert cells[8].startswith("25.0 [") and cells[8].endswith("(2 scenes)")
    assert cells[9] == "+0.0 [-10.0, +10.0]"  # on the two scenes both drove: 30 - 20 and 20 - 30
    assert cells[10].startswith("37.0 [") and cells[11].startswith("+7.0 [")  # the comfort row: 6, 5, 10
    assert cells[12] == "+5.5 [-4.0, +15.0]"  # comfort minus paper's on the scenes both drove: 26 - 30, 35 - 20
    assert cells[13] == "29.3 -> 61.2 (+31.9)"


def test_the_third_row_comparison_pairs_it_with_the_base_and_the_validated_variant_by_hand():
    """bench.results_report.third_row_comparison: the validated variant with the second Q family
    beside the validated variant, its paired differences (hand-computed) and the collision counts;
    nothing before the third row has an episode."""
    from bench.results_report import third_row_comparison
    from mpa.registry import DEFAULT_THIRD_ROW

    chosen = "+ensemble=3+pessimism=1+value=value-final"
    scores = {"ltf": (20.0, 40.0, 60.0), f"mpa:ltf{chosen}": (30.0, 40.0, 50.0)}
    selection = {"chosen": chosen, "paper_chosen": "+paper"}

    def episodes(table):
        return [
            {**row(agent, 0, "1" * 16), "scene": f"s{i}", "split": "safety_critical", "hdscore": h}
            | ({"termination": "collision_agent"} if h < 35 else {})
            for agent, hs in table.items()
            for i, h in enumerate(hs)
        ]

    weights = (0.25, 1.0, 20.0, 1.0)
    assert third_row_comparison(episodes(scores), selection, ("ltf",), weights) == ""
    scores[f"mpa:ltf{chosen}{DEFAULT_THIRD_ROW}"] = (45.0, 40.0, 65.0)
    text = third_row_comparison(episodes(scores), selection, ("ltf",), weights)
    (line,) = [x for x in text.splitlines() if x.startswith("| Safety")]  # no paper row without its episodes
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[1:3] == ["validated", "ltf"] and cells[4].startswith("40.0 [") and cells[5].startswith("50.0 [")
    assert cells[6].startswith("+10.0 [")  # minus ltf: 25, 0, 5
    assert cells[7].startswith("+10.0 [")  # minus the validated variant: 15, 0, 15
    assert cells[8] == "1 / 3 -> 0 / 3"
    scores[f"mpa:ltf{chosen}{DEFAULT_THIRD_ROW}"] = (45.0, 40.0)  # on two of the three scenes so far
    text = third_row_comparison(episodes(scores), selection, ("ltf",), weights)
    (line,) = [x for x in text.splitlines() if x.startswith("| Safety")]
    assert line.rstrip(" |").endswith("1 / 2 -> 0 / 2")  # collisions counted on the scenes both drove


def rows_by_training_seed(scores: dict, split: str) -> list[dict]:
    """Episode rows of ``scores`` {agent: {training seed: HDScore of scene s0, s1, ...}}."""
    return [
        {**row(agent + (f"+train_seed={t}" if t else ""), 0, "1" * 16), "scene": f"s{i}", "split": split, "hdscore": h}
        for agent, per in scores.items()
        for t, hs in per.items()
        for i, h in enumerate(hs)
    ]


def test_the_ensemble_comparison_gives_each_training_seed_and_the_paired_difference_by_hand():
    """bench.results_report.ensemble_comparison: the paper's row with one Q model and with the
    ensemble, each training seed's mean over its scenes, their spread, and the ensemble minus
    the single Q model paired over scenes (training seeds pooled per scene), all hand-computed."""
    from bench.results_report import ensemble_comparison

    paper = "+paper+route=0.25+value=value-final"
    single, ensemble = f"mpa:vad{paper}", f"mpa:vad{paper}+ensemble=3+pessimism=1"
    scores = {  # agent: {training seed: (scene 0, scene 1)}
        "vad": {0: (20.0, 30.0)},
        single: {0: (10.0, 20.0), 1: (50.0, 60.0)},
        ensemble: {0: (40.0, 40.0), 1: (40.0, 50.0)},
    }
    rows = rows_by_training_seed(scores, "unseen")
    text = ensemble_comparison(rows, {"paper_chosen": paper}, ("vad",), (0.25, 1.0, 20.0, 1.0))
    (line,) = [x for x in text.splitlines() if x.startswith("| Unseen")]
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[2:5] == ["15.0 / 55.0", "40.0", "35.0 (2 scenes)"]
    assert cells[5:8] == ["40.0 / 45.0", "5.0", "42.5 (2 scenes)"]
    # per scene, pooled over training seeds: single 30, 40; ensemble 40, 45 -> +10, +5
    assert cells[8].startswith("+7.5 [")
    assert cells[9].startswith("+17.5 [")  # ensemble minus the base: 40 - 20, 45 - 30


def test_the_ablation_comparison_pairs_each_ablation_with_the_full_configuration_by_hand():
    """bench.results_report.ablation_comparison: Table 3's form, each ablation of the paper's
    configuration minus the full configuration on the scenes both drove (hand-computed), a
    missing ablation shown as '-', the full configuration's own score first."""
    from bench.results_report import ablation_comparison

    paper = "+paper+route=0.25+value=value-final"
    full = f"mpa:vad{paper}"
    scores = {
        "vad": (1.0, 2.0, 3.0),
        full: (40.0, 50.0, 60.0),
        full + "+no-q": (30.0, 50.0),
        full + "+no-route": (41.0, 52.0, 63.0),
    }
    rows = [
        {**row(agent, 0, "1" * 16), "scene": f"s{i}", "split": "safety_critical", "hdscore": h}
        for agent, hs in scores.items()
        for i, h in enumerate(hs)
    ]
    text = ablation_comparison(rows, {"paper_chosen": paper}, ("vad",), (0.25, 1.0, 20.0, 1.0))
    assert "### Safety-critical" in text and "Unseen" not in text  # only the splits the rows hold
    cells = {x.split("|")[1].strip(): x.split("|")[2].strip() for x in text.splitlines() if x.startswith("| ")}
    assert cells["full configuration (HDScore)"].startswith("50.0 [")
    assert cells["no Q (the adapter sample nearest the samples' mean)"] == "-5.0 [-10.0, +0.0]"  # 30 - 40, 50 - 50
    assert cells["no route principle"].startswith("+2.0 [")  # 1, 2, 3
    assert cells["no collision principle"] == "-"


def test_the_ablations_per_training_seed_pair_within_each_seed_by_hand():
    """bench.results_report.ablation_by_training_seed: each ablation minus the full
    configuration for each training seed alone (hand-computed), '-' for a seed without it."""
    from bench.results_report import ablation_by_training_seed

    paper = "+paper+route=0.25+value=value-final"
    full = f"mpa:vad{paper}"
    scores = {  # agent: {training seed: scores of scenes s0, s1}
        full: {0: (40.0, 50.0), 1: (60.0, 20.0)},
        full + "+no-collision": {0: (50.0, 70.0), 1: (40.0, 10.0)},
        full + "+no-q": {0: (30.0, 30.0)},
        full + "+no-speed": {0: (41.0, 52.0), 1: (61.0,)},
    }
    rows = rows_by_training_seed(scores, "unseen")
    text = ablation_by_training_seed(rows, {"paper_chosen": paper}, ("vad",), (0.25, 1.0, 20.0, 1.0))
    assert "training seed 0 / 1" in text
    cells = {x.split("|")[1].strip(): x.split("|")[2].strip() for x in text.splitlines() if x.startswith("| ")}
    assert cells["no collision principle"] == "+15.0 / -15.0"  # +10, +20; -20, -10
    assert cells["no Q (the adapter sample nearest the samples' mean)"] == "-15.0 / -"
    assert cells["no route principle"] == "- / -"
    assert cells["no speed principle"] == "+1.5 / +1.0 (1)"  # seed 1 on one scene of two


def test_option_validation_pairs_each_agent_with_its_committed_twin_by_hand(tmp_path, monkeypatch, capsys):
    """bench.option_validation: each +OPTION agent of a run against the same agent without the
    option in the committed episodes, scene by scene (hand-computed differences), the mean over
    the bases per variant, and a clear error for a twin with other checkpoints."""
    from bench.option_validation import compare, main
    from mpa.errors import InputError
    from mpa.evaluation.tables import episodes_csv

    variant = "+paper+route=0.25"
    run_rows = {
        "mpa:ltf" + variant + "+augment": (60.0, 70.0, 20.0),
        "mpa:vad" + variant + "+augment": (40.0, 40.0, 40.0),
    }
    twin_rows = {"mpa:ltf" + variant: (50.0, 50.0, 50.0), "mpa:vad" + variant: (10.0, 40.0, 10.0), "ltf": (99.0,) * 3}
    for agent, hs in run_rows.items():
        for i, h in enumerate(hs):
            path = tmp_path / "run" / "episodes" / agent.replace(":", "_").replace("+", "_") / f"s{i}" / "seed0"
            path.mkdir(parents=True)
            r = {**row(agent, 0, "1" * 16), "scene": f"s{i}", "hdscore": h}
            (path / "metrics.json").write_text(json.dumps(r))
    committed = tmp_path / "validation.csv"
    committed.write_text(
        episodes_csv(
            [
                {**row(a, 0, "1" * 16), "scene": f"s{i}", "hdscore": h}
                for a, hs in twin_rows.items()
                for i, h in enumerate(hs)
            ]
        )
    )
    out = tmp_path / "out.json"
    compare(option="augment", run=tmp_path / "run", committed=[committed], seed=0, out=out)
    got = json.loads(out.read_text())
    ltf = got["agents"]["mpa:ltf" + variant + "+augment"]["hdscore"]
    assert (ltf["with"], ltf["without"], ltf["difference"], ltf["scenes"]) == (50.0, 50.0, 0.0, 3)  # +10 +20 -30
    vad = got["agents"]["mpa:vad" + variant + "+augment"]["hdscore"]
    assert vad["difference"] == 20.0 and vad["ci"][0] <= 0.0 <= vad["ci"][1]  # +30, 0, +30
    assert got["variants"][variant + "+augment"]["mean"] == 45.0 and got["variants"][variant]["mean"] == 35.0
    # the gain averaged over the bases per scene (ltf's +10, +20, -30 and vad's +30, 0, +30): 20, 10, 0
    pooled = got["variants"][variant + "+augment"]["difference_over_bases"]
    assert (pooled["mean"], pooled["scenes"]) == (10.0, 3) and pooled["ci"][0] <= 10.0 <= pooled["ci"][1]
    assert "--option augment" in got["command"]
    committed.write_text(
        episodes_csv(
            [
                {**row(a, 0, "2" * 16), "scene": f"s{i}", "hdscore": h}
                for a, hs in twin_rows.items()
                for i, h in enumerate(hs)
            ]
        )
    )
    with pytest.raises(InputError, match="checkpoints differ"):
        compare(option="augment", run=tmp_path / "run", committed=[committed], seed=0, out=out)
    with pytest.raises(InputError, match="no finished validation episodes"):
        compare(option="comfort", run=tmp_path / "run", committed=[committed], seed=0, out=out)
    with pytest.raises(SystemExit) as exit_:  # the command: a clear error, exit 2
        main(option="comfort", instead="", run=tmp_path / "run", committed=[committed], seed=0, out=out)
    assert exit_.value.code == 2 and "error: " in capsys.readouterr().err
    # an option that loads more checkpoints (an ensemble's members): the twin pairs when its
    # fingerprint is the one the run's model folders give it now, and only then
    (tmp_path / "run" / "settings.json").write_text(json.dumps({"settings": {"models": ["/models"]}}))
    asked = []
    monkeypatch.setattr(
        "mpa.evaluation.committed.agent_fingerprint", lambda agent, models: asked.append((agent, models)) or "2" * 16
    )
    compare(option="augment", run=tmp_path / "run", committed=[committed], seed=0, out=out)
    assert ("mpa:ltf" + variant, ("/models",)) in asked
    monkeypatch.setattr("mpa.evaluation.committed.agent_fingerprint", lambda agent, models: "3" * 16)
    with pytest.raises(InputError, match="checkpoints differ"):
        compare(option="augment", run=tmp_path / "run", committed=[committed], seed=0, out=out)


def test_option_validation_pairs_another_q_model_with_the_one_it_replaces(tmp_path):
    """--instead: the twin has the replaced option where the agent has the new one (whole
    options only), paired scene by scene (hand-computed)."""
    from bench.option_validation import compare, twin_of
    from mpa.evaluation.tables import episodes_csv

    new, old = "value=value-bev-final", "value=value-final"
    agent = "mpa:ltf+paper+route=0.25+value=value-bev-final+ensemble=3+pessimism=1"
    assert twin_of(agent, new, old) == "mpa:ltf+paper+route=0.25+value=value-final+ensemble=3+pessimism=1"
    assert twin_of("mpa:ltf+value=value-bev-final2", new, old) is None  # not the whole option
    assert twin_of("mpa:ltf+paper+augment", "augment") == "mpa:ltf+paper" and twin_of("mpa:ltf", "augment") is None
    twin = twin_of(agent, new, old)
    for i, h in enumerate((70.0, 20.0)):
        path = tmp_path / "run" / "episodes" / "a" / f"s{i}" / "seed0"
        path.mkdir(parents=True)
        (path / "metrics.json").write_text(json.dumps({**row(agent, 0, "1" * 16), "scene": f"s{i}", "hdscore": h}))
    rows = [{**row(twin, 0, "1" * 16), "scene": f"s{i}", "hdscore": h} for i, h in enumerate((50.0, 30.0))]
    committed = [tmp_path / "validation.csv", tmp_path / "second-round.csv"]  # the twin's rows in two files
    committed[0].write_text(episodes_csv(rows[:1]))
    committed[1].write_text(episodes_csv(rows[1:]))
    out = tmp_path / "out.json"
    compare(option=new, run=tmp_path / "run", committed=committed, seed=0, out=out, instead=old)
    got = json.loads(out.read_text())
    h = got["agents"][agent]["hdscore"]
    assert (h["with"], h["without"], h["difference"]) == (45.0, 40.0, 5.0)  # +20, -10
    assert got["variants"]["+paper+route=0.25+value=value-final+ensemble=3+pessimism=1"]["mean"] == 40.0
    assert "--instead value=value-final" in got["command"] and "--committed " + str(committed[1]) in got["command"]


def test_the_readme_headline_pairs_each_row_with_its_base_by_hand(tmp_path):
    """bench.results_headline.headline_table: each row minus its base, paired over the scenes
    both drove (training seeds pooled per scene; hand-computed), a partial row's n/N, bold only
    for an MPA row at +15 or more with its interval above 0 on a split of the target."""
    from bench.results_headline import headline_figure, headline_table
    from mpa.registry import PAPER_THIRD_ROW

    chosen, paper = "+ensemble=3+pessimism=1+value=value-final", "+paper+route=0.25+value=value-final"
    selection = {"chosen": chosen, "paper_chosen": paper}
    scores = {
        "ltf": {0: (20.0, 40.0, 60.0)},
        f"mpa:ltf{chosen}": {0: (40.0, 60.0, 80.0), 1: (50.0, 50.0, 90.0)},  # per scene +25, +15, +25
        f"mpa:ltf{paper}{PAPER_THIRD_ROW}": {0: (30.0, 50.0)},  # two of three scenes: +10, +10
        "bc-safe-anchored": {0: (40.0, 60.0, 80.0)},  # +20 each, but not an MPA row
    }
    rows = rows_by_training_seed(scores, "unseen") + rows_by_training_seed({"ltf": {0: (20.0, 40.0)}}, "in_domain")
    rows += rows_by_training_seed({f"mpa:ltf{chosen}": {0: (40.0, 60.0)}}, "in_domain")  # +20 each
    text = headline_table(rows, selection, (0.25, 1.0, 20.0, 1.0))
    header, _, *lines = text.splitlines()
    assert [c.strip() for c in header.strip("|").split("|")][2:5] == [
        "base HDScore", "paper's configuration", "validated variant"]  # fmt: skip
    cells = [[c.strip() for c in line.strip("|").split("|")] for line in lines]
    (unseen,) = [c for c in cells if c[1].startswith("Unseen")]
    (in_domain,) = [c for c in cells if c[1].startswith("In-domain")]
    assert unseen[:2] == ["ltf", "Unseen nominal (Table 2, left)"] and unseen[2].startswith("40.0 [")
    assert unseen[3] == "-"  # the paper's configuration has no episode
    assert unseen[4].startswith("**+21.7 [") and unseen[4].endswith("]**")  # (25 + 15 + 25) / 3
    assert unseen[5].startswith("+10.0 [") and unseen[5].endswith("] (2/3)")
    assert unseen[7].startswith("+20.0 [") and "**" not in unseen[7]  # a baseline is never bold
    assert in_domain[4].startswith("+20.0 [") and "**" not in in_domain[4]  # the target's splits only
    assert not any(line.startswith("| vad") for line in lines)  # no vad episode, no vad line
    figure = headline_figure(rows, selection, (0.25, 1.0, 20.0, 1.0), tmp_path / "headline.png")
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and not list(tmp_path.glob("*.tmp*"))


def test_the_readme_results_table_is_the_committed_results_one():
    """README.md's table between its markers is what the committed main.csv gives now:
    `python -m bench.results_report --rebuild` after every commit of episodes."""
    from bench.results_headline import REPO, committed_headline, current_block

    assert current_block((REPO / "README.md").read_text()) == committed_headline(), (
        "README.md's results table is stale: run `python -m bench.results_report --rebuild`"
    )


def test_the_readme_block_is_replaced_between_its_markers_only():
    from bench.results_headline import END, START, current_block, replace_block

    text = f"intro\n{START}\nold\n{END}\noutro\n"
    new = replace_block(text, "| new |\n")
    assert new.startswith("intro\n") and new.endswith(f"{END}\noutro\n") and "old" not in new
    assert current_block(new) == "| new |\n"
    with pytest.raises(ValueError, match="README.md: the results-headline markers"):
        replace_block("no markers", "| new |\n")


def test_the_results_pages_contents_link_each_section_by_its_github_anchor():
    from bench.results_report import heading_anchor, with_contents

    assert heading_anchor("Side by side with the paper (HDScore, mean [95 % interval])") == (
        "side-by-side-with-the-paper-hdscore-mean-95--interval"
    )
    text = with_contents("# Page\n\nintro\n\n## A, b (c)\n\nx\n\n### sub\n\n## D_e\n")
    assert text.split("## A, b (c)")[0] == "# Page\n\nintro\n\nOn this page:\n\n- [A, b (c)](#a-b-c)\n- [D_e](#d_e)\n\n"
    assert "[sub]" not in text and with_contents("# no sections\n") == "# no sections\n"
