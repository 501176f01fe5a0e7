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
from mpa.evaluation.committed import import_committed, models_fingerprint, read_committed
from mpa.evaluation.run import evaluate, plan_jobs
from mpa.evaluation.tables import summarize, write_tables
from mpa.resources import assets_dir
from mpa.scene.catalog import resolve_scene

SCENES = [("straight_lead", str(resolve_scene("straight_lead")), "demo")]
AGENT = ["route-follower"]


def _run(out, seeds, committed=None, max_steps=30):
    said = []
    rows = evaluate(AGENT, SCENES, seeds, out, max_steps=max_steps, committed=committed, say=said.append)
    write_tables(out, rows, AGENT)
    return rows, said


def test_fingerprint_follows_the_checkpoint_bytes_not_the_folders(tmp_path, monkeypatch):
    a, b = tmp_path / "a", tmp_path / "b"
    for root in (a, b):
        (root / "value").mkdir(parents=True)
        (root / "value" / "model.safetensors").write_bytes(b"weights")
        (root / "value" / "config.json").write_text("{}")
    assert models_fingerprint((str(a),)) == models_fingerprint((str(b),)) != models_fingerprint()
    (b / "value" / "model.safetensors").write_bytes(b"retrained")
    assert models_fingerprint((str(a),)) != models_fingerprint((str(b),))
    # a shipped checkpoint changed: every run's fingerprint changes
    fake = tmp_path / "assets"
    shutil.copytree(assets_dir("policies").parent, fake)
    monkeypatch.setenv("MPA_ASSETS", str(fake))
    same = models_fingerprint()
    config = fake / "policies" / "ltf" / "config.json"
    config.write_text(config.read_text() + " ")
    assert models_fingerprint() != same


def test_a_later_session_runs_only_what_the_committed_csv_lacks(tmp_path):
    first, _ = _run(tmp_path / "s1", [0, 1])
    csv = tmp_path / "s1" / "episodes.csv"
    rows = read_committed(csv)
    assert {r["seed"] for r in rows} == {0, 1} and all(r["models_sha256"] == models_fingerprint() for r in rows)
    assert all(r["code"] for r in rows)  # the commit each episode ran on
    # a fresh folder (the next session): the two committed episodes are not run again, seed 2 is
    again, said = _run(tmp_path / "s2", [0, 1, 2], committed=csv)
    assert "2 episodes from" in said[0]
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
    jobs = plan_jobs(AGENT, SCENES, [0], 30, (), "0" * 16)  # a run with other checkpoints
    report = import_committed(tmp_path / "s2", jobs, csv, "0" * 16)
    assert report == {"imported": 0, "other_checkpoints": 1, "not_in_run": 0}
    jobs = plan_jobs(AGENT, SCENES, [0], 31, (), models_fingerprint())  # another step limit: another run
    assert import_committed(tmp_path / "s3", jobs, csv, models_fingerprint())["not_in_run"] == 1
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
    jobs = plan_jobs(AGENT, SCENES, [0], 30, (), models_fingerprint())
    with pytest.raises(FormatError, match="twice"):
        import_committed(tmp_path / "s2", jobs, bad, models_fingerprint())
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
    rows = (tmp_path / "later" / "main" / "episodes.csv").read_text().replace(models_fingerprint(), "e" * 16)
    (tmp_path / "later" / "main" / "episodes.csv").write_text(rows)
    commit_episodes(tmp_path / "later", results)
    assert [(r["seed"], r["models_sha256"]) for r in read_committed(csv)] == [(2, "e" * 16)]
