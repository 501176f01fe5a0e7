"""mpa eval: episodes, resumable runs, tables that equal the mean of their episodes, bad input."""

import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from mpa.cli import app
from mpa.errors import FormatError, InputError
from mpa.evaluation.run import METRICS, episode_dir, evaluate, plan_jobs
from mpa.evaluation.tables import summarize, write_tables
from mpa.scene.catalog import resolve_scene

SCENES = [(s, str(resolve_scene(s)), "demo") for s in ("straight_lead", "intersection_left")]
AGENTS = ["route-follower", "oracle:route-follower"]


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    out = tmp_path_factory.mktemp("results")
    rows = evaluate(AGENTS, SCENES, [0, 1], out, max_steps=12)
    return out, rows


def test_tables_are_means_of_the_episodes(results):
    out, rows = results
    assert len(rows) == 2 * 2 * 2
    summary = write_tables(out, rows, AGENTS)
    for agent in AGENTS:
        mine = [r for r in rows if r["agent"] == agent]
        for m in METRICS:
            per_seed = [np.mean([r[m] for r in mine if r["seed"] == s]) for s in (0, 1)]
            e = summary[agent]["demo"][m]
            assert e["mean"] == pytest.approx(np.mean(per_seed)) and e["std"] == pytest.approx(np.std(per_seed))
    saved = json.loads((out / "summary.json").read_text())["agents"]
    assert saved[AGENTS[0]]["demo"]["hdscore"]["mean"] == pytest.approx(summary[AGENTS[0]]["demo"]["hdscore"]["mean"])
    md = (out / "tables.md").read_text()
    assert "| route-follower |" in md and "HDScore" in md
    # each episode folder has our record, HUGSIM's format and its metrics
    job = plan_jobs(AGENTS, SCENES, [0], 12)[0]
    folder = episode_dir(out, job)
    assert (folder / "record.json").is_file() and (folder / "hugsim" / "data.pkl").is_file()
    assert (folder / "frames.csv").read_text().startswith("step,time,nc,dac,ttc,com,score,rc,collision")


def test_resume_after_an_interruption_gives_the_same_tables(results, tmp_path):
    out, rows = results
    copy = tmp_path / "r"
    shutil.copytree(out, copy)
    job = plan_jobs(AGENTS, SCENES, [1], 12)[-1]
    shutil.rmtree(episode_dir(copy, job))  # an episode that never finished
    again = evaluate(AGENTS, SCENES, [0, 1], copy, max_steps=12)
    assert summarize(again) == summarize(rows)


def test_pool_and_ray_give_the_same_tables(results, tmp_path):
    _, rows = results
    pooled = evaluate(AGENTS, SCENES, [0, 1], tmp_path / "p", workers=2, max_steps=12)
    assert summarize(pooled) == summarize(rows)
    on_ray = evaluate(AGENTS, SCENES, [0, 1], tmp_path / "r", workers=2, ray_address="local", max_steps=12)
    assert summarize(on_ray) == summarize(rows)


def test_batched_and_one_by_one_give_the_same_episodes(results, tmp_path):
    """batch=1 runs every episode alone; the default batch runs each scene's 4 episodes as the
    worlds of one engine: same rows and byte-identical records."""
    out, rows = results
    alone = evaluate(AGENTS, SCENES, [0, 1], tmp_path / "one", max_steps=12, batch=1)
    strip = lambda r: {k: v for k, v in r.items() if k not in ("wall_seconds", "batch_worlds")}  # noqa: E731
    assert [strip(r) for r in alone] == [strip(r) for r in rows]
    assert {r["batch_worlds"] for r in alone} == {1} and {r["batch_worlds"] for r in rows} == {4}
    for job in plan_jobs(AGENTS, SCENES, [0, 1], 12):
        for name in ("record.json", "record.safetensors", "frames.csv"):
            a, b = episode_dir(out, job) / name, episode_dir(tmp_path / "one", job) / name
            assert a.read_bytes() == b.read_bytes(), (job, name)
    with pytest.raises(InputError, match="batch must be"):
        evaluate(AGENTS, SCENES, [0], tmp_path / "bad", batch=0)


def test_bad_input_fails_before_any_episode(tmp_path):
    with pytest.raises(InputError, match="unknown agent"):
        evaluate(["nope"], SCENES, [0], tmp_path / "a")
    assert not (tmp_path / "a").exists()
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "eval.json").write_text(json.dumps({"format": "mpa-eval/0"}))
    with pytest.raises(FormatError, match="another version"):
        evaluate(AGENTS[:1], SCENES, [0], tmp_path / "old")
    r = CliRunner().invoke(
        app, ["eval", "--agents", "route-follower", "--splits", "nosuch", "--out", str(tmp_path / "c")]
    )
    assert r.exit_code == 2 and "unknown split" in r.output
    r = CliRunner().invoke(app, ["eval", "--agents", "mpa:uniad", "--splits", "demo", "--out", str(tmp_path / "c")])
    assert r.exit_code == 2 and "uniad" in r.output


def test_eval_takes_one_seed_as_seed_and_refuses_it_beside_other_seeds(tmp_path):
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    shutil.copytree(SCENES[0][1], scenes / "straight_lead")
    common = ["eval", "--scenes", str(scenes), "--max-steps", "2", "--agents", "route-follower"]
    r = CliRunner().invoke(app, [*common, "--seed", "3", "--out", str(tmp_path / "a")])
    assert r.exit_code == 0, r.output
    assert [e["seeds"] for e in json.loads((tmp_path / "a" / "summary.json").read_text())["agents"]["route-follower"]
            .values()] == [[3]]  # fmt: skip
    r = CliRunner().invoke(app, [*common, "--seed", "3", "--seeds", "0", "1", "--out", str(tmp_path / "b")])
    assert r.exit_code == 2 and "give --seed or --seeds" in r.output and not (tmp_path / "b").exists()


def test_results_folder_lists_sortable_episodes_for_the_viewer(results, tmp_path):
    from mpa.records.episode import EpisodeRecord
    from mpa_viz.results import label, load_results, sort_rows

    out, rows = results
    listed = load_results(out)
    assert len(listed) == len(rows)
    by_score = sort_rows(listed, "hdscore")
    assert [r["hdscore"] for r in by_score] == sorted((r["hdscore"] for r in rows), reverse=True)
    by_agent = sort_rows(listed, "agent")
    assert [r["agent"] for r in by_agent] == sorted(r["agent"] for r in rows)
    rec = EpisodeRecord.load(by_score[0]["record"])  # what the viewer's replay opens
    assert rec.meta["metrics"]["hdscore"] == pytest.approx(by_score[0]["hdscore"])
    assert "seed" in label(by_score[0])
    with pytest.raises(FormatError, match="eval.json"):
        load_results(tmp_path)


def test_benchmark_folder_lists_the_episodes_of_every_results_folder(results, tmp_path):
    from mpa_viz.results import label, load_results

    out, rows = results
    shutil.copytree(out, tmp_path / "main")
    shutil.copytree(out, tmp_path / "studies" / "samples" / "eval")
    listed = load_results(tmp_path)
    assert len(listed) == 2 * len(rows)
    assert {r["part"] for r in listed} == {"main", "studies/samples/eval"}
    assert label(listed[0]).endswith(listed[0]["part"])


def test_a_scene_in_two_splits_is_one_episode_counted_in_both(tmp_path):
    scenes = [(SCENES[0][0], SCENES[0][1], "in_domain"), (SCENES[0][0], SCENES[0][1], "unseen")]
    rows = evaluate(["route-follower"], scenes, [0], tmp_path / "r", max_steps=3)
    assert [r["split"] for r in rows] == ["in_domain", "unseen"]
    assert rows[0]["hdscore"] == rows[1]["hdscore"]
    assert set(summarize(rows)["route-follower"]) == {"in_domain", "unseen"}


def test_list_options_take_several_values_after_one_flag(tmp_path):
    """`--agents A B --seeds 0 1` (as documented) and the repeated form give the same episodes."""
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    shutil.copytree(SCENES[0][1], scenes / "straight_lead")
    common = ["eval", "--scenes", str(scenes), "--max-steps", "2"]
    one = CliRunner().invoke(app, [*common, "--agents", *AGENTS, "--seeds", "0", "1", "--out", str(tmp_path / "a")])
    rep = [*common, "--agents", AGENTS[0], "--agents", AGENTS[1], "--seeds", "0", "--seeds", "1"]
    two = CliRunner().invoke(app, [*rep, "--out", str(tmp_path / "b")])
    assert one.exit_code == 0 and two.exit_code == 0, (one.output, two.output)
    assert json.loads(one.stdout)["episodes"] == 4 == json.loads(two.stdout)["episodes"]
    a = json.loads((tmp_path / "a" / "summary.json").read_text())["agents"]
    b = json.loads((tmp_path / "b" / "summary.json").read_text())["agents"]
    assert a == b and set(a) == set(AGENTS)


def test_progress_lines_when_not_a_terminal():
    """Not a terminal: one line every few seconds and one at the end (done / total, rate, ETA)."""
    import io

    from mpa.progress import ProgressReport

    out = io.StringIO()
    with ProgressReport("mpa eval", total=4, unit="episodes", every=0.0, stream=out, interactive=False) as p:
        for _ in range(4):
            p.advance()
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("mpa eval: 1/4 episodes (") and "ETA" in lines[0]
    assert lines[-1].startswith("mpa eval: 4/4 episodes (") and "done in" in lines[-1]
    quiet = io.StringIO()
    with ProgressReport("x", total=3, every=3600.0, stream=quiet, interactive=False) as p:
        p.advance(3)
    assert quiet.getvalue().count("\n") == 1  # only the final line within the interval


def test_a_report_of_phases_says_the_phase_not_a_zero_count():
    """mpa reproduce reports phases (describe) without a count: its lines name the phase and
    the time, not '0 (0/s)'."""
    import io

    from mpa.progress import ProgressReport

    out = io.StringIO()
    with ProgressReport("reproduce", every=0.0, stream=out, interactive=False) as p:
        p.describe("data of ltf: 3/50 scenes")
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("data of ltf: 3/50 scenes (") and "so far" in lines[0]
    assert "0/s" not in out.getvalue() and "done in" in lines[-1]


def test_scenes_run_splits_and_layouts_in_turn_and_rows_come_back_in_job_order(tmp_path, monkeypatch):
    from mpa.evaluation.run import scene_priority

    path = SCENES[0][1]
    scenes = [(f"A_{kind}_{i:04d}", path, split) for split, kind, i in (
        ("in_domain", "curve", 0), ("in_domain", "curve", 1), ("in_domain", "merge", 2),
        ("unseen", "curve", 3), ("safety_critical", "merge", 4), ("safety_critical", "merge", 5),
    )]  # fmt: skip
    # in turn: in_domain, unseen, safety_critical; within in_domain a curve, a merge, a curve
    want = ["A_curve_0000", "A_curve_0003", "A_merge_0004", "A_merge_0002", "A_merge_0005", "A_curve_0001"]
    assert list(scene_priority(scenes)) == want and list(scene_priority(scenes).values()) == list(range(6))
    assert scene_priority(scenes + [("A_curve_0003", path, "in_domain")]) == scene_priority(scenes)

    import mpa.parallel

    ran = []

    def fake_run_tasks(fn, batches, out, **kwargs):  # records the schedule; a row names its job
        ran.extend(b[0].scene for b in batches)
        return [[{"agent": j.agent, "scene": j.scene, "seed": j.seed} for j in b] for b in batches]

    monkeypatch.setattr(mpa.parallel, "run_tasks", fake_run_tasks)
    monkeypatch.setattr("mpa.evaluation.run.check_agents", lambda agents, models=(): dict.fromkeys(agents, ""))
    rows = evaluate(AGENTS, scenes, [0, 1], tmp_path / "r", max_steps=3, batch=2)
    assert list(dict.fromkeys(ran)) == want and len(ran) == 2 * len(scenes)  # 4 jobs a scene, 2 a batch
    assert [(r["agent"], r["scene"], r["seed"]) for r in rows] == [
        (a, s[0], seed) for a in AGENTS for s in scenes for seed in (0, 1)
    ]


def test_a_counted_phase_rates_only_what_it_does_now():
    """``count(total, done)``: a resumed phase starts at what was finished before; its rate and
    time left count only the units done since, and the next phase (describe) has no count."""
    import io

    from mpa.progress import ProgressReport

    out = io.StringIO()
    with ProgressReport("benchmark", every=0.0, stream=out, interactive=False) as p:
        p.describe("main: 2 agents x 3 scenes x 1 seeds")
        p.count(100, 90)
        p._start -= 10.0  # 10 s into the phase ...
        p.advance(5)  # ... 5 episodes run: 0.5/s, 5 left: ETA 0:10
        p.describe("study samples")
    lines = out.getvalue().splitlines()
    assert lines[1] == "main: 2 agents x 3 scenes x 1 seeds: 90/100 (0/s)"
    assert lines[2].startswith("main: 2 agents x 3 scenes x 1 seeds: 95/100 (0.5/s, ETA 0:10)")
    assert lines[3].startswith("study samples (") and "so far" in lines[3]
