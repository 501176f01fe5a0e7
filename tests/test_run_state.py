"""A reproduce run across working sessions: its small results (checkpoints, data fingerprints,
validation episodes) are committed, and a fresh machine goes on from them, training nothing
twice and regenerating only the data a missing model needs."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from dataclasses import asdict, replace

import pytest

from mpa.counterfactual.generate import GenerateConfig, generate
from mpa.counterfactual.shards import content_fingerprint, shard_digest
from mpa.errors import FormatError, InputError
from mpa.evaluation.committed import finished_rows, read_committed
from mpa.evaluation.reproduce import frozen_difference, quick_config, reproduce
from mpa.evaluation.run import METRICS, evaluate
from mpa.evaluation.run_state import RUN, check_regenerated, save_run
from mpa.evaluation.tables import write_tables
from mpa.registry import make_agent
from mpa.scene.catalog import resolve_scene

STRAIGHT = resolve_scene("straight_lead")
CFG = GenerateConfig(horizon=2, beams=1, frame_stride=60, cameras=False)


def test_the_content_fingerprint_follows_the_data_not_where_it_lies(tmp_path):
    moved = tmp_path / "elsewhere" / "straight_lead"
    shutil.copytree(STRAIGHT, moved)
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    generate([STRAIGHT], a, CFG, make_agent=make_agent)
    generate([moved], b, CFG, make_agent=make_agent)  # the same scene from another folder
    generate([STRAIGHT], c, replace(CFG, seed=1), make_agent=make_agent)
    # the manifests differ (they name the scene's folder), the data does not
    assert (a / "manifest.json").read_bytes() != (b / "manifest.json").read_bytes()
    fa, fb, fc = (content_fingerprint(x) for x in (a, b, c))
    assert fa == fb and fa["transitions"] > 0 and fa["shards"] == 1
    assert fc["content_sha256"] != fa["content_sha256"]  # another seed, other data
    # each scene's digest is in the manifest too, so the manifest's hash (a model's provenance)
    # changes with the arrays, not only with the counts
    digest = shard_digest(a / "shards" / "straight_lead")
    assert fa["shards_sha256"] == {"straight_lead": digest} and fc["shards_sha256"]["straight_lead"] != digest
    assert json.loads((a / "manifest.json").read_text())["shards"]["straight_lead"]["content_sha256"] == digest
    # a shard whose checksums are gone cannot be fingerprinted (it could not be read either)
    meta = a / "shards" / "straight_lead" / "zarr.json"
    doc = json.loads(meta.read_text())
    del doc["attributes"]["arrays"]
    meta.write_text(json.dumps(doc))
    with pytest.raises(FormatError, match="arrays"):
        content_fingerprint(a)


def test_a_regenerated_dataset_is_compared_with_the_committed_one(tmp_path):
    out, committed = tmp_path / "out", tmp_path / "committed"
    data = out / "data" / "ad-mlp"
    generate([STRAIGHT], data, CFG, make_agent=make_agent)
    said = []
    assert check_regenerated(out, committed, data, said.append) is None  # nothing committed
    (committed / RUN / "data").mkdir(parents=True)
    ref = committed / RUN / "data" / "ad-mlp.json"
    ref.write_text(json.dumps(content_fingerprint(data)))
    assert check_regenerated(out, committed, data, said.append) is True and not said
    ref.write_text(json.dumps({"content_sha256": "0" * 64}))
    assert check_regenerated(out, committed, data, said.append) is False
    assert "differs from the data the committed models trained on" in said[0]
    record = json.loads((out / "regenerated.json").read_text())
    assert record["ad-mlp"]["same"] is False and record["ad-mlp"]["committed"] == "0" * 64
    assert "differing_scenes" not in record["ad-mlp"]  # an old fingerprint: no scene's digest to compare
    # a fingerprint with each scene's digest: the record and the warning name the scenes that differ
    fp = content_fingerprint(data)
    ref.write_text(json.dumps({**fp, "content_sha256": "1" * 64, "shards_sha256": {"straight_lead": "2" * 64}}))
    assert check_regenerated(out, committed, data, said.append) is False
    assert json.loads((out / "regenerated.json").read_text())["ad-mlp"]["differing_scenes"] == ["straight_lead"]
    assert "in 1 scene(s) (straight_lead)" in said[-1]


def test_the_finished_episodes_of_a_stopped_evaluation_are_its_rows(tmp_path):
    scenes = [("straight_lead", str(STRAIGHT), "validation")]
    rows = evaluate(["route-follower"], scenes, [0, 1], tmp_path / "eval", max_steps=20)
    write_tables(tmp_path / "eval", rows, ["route-follower"])
    key = lambda r: r["seed"]  # noqa: E731
    assert sorted(finished_rows(tmp_path / "eval"), key=key) == read_committed(tmp_path / "eval" / "episodes.csv")
    metrics = next((tmp_path / "eval").rglob("seed1/metrics.json"))
    metrics.write_text(json.dumps({**json.loads(metrics.read_text()), "hdscore": "high"}))
    with pytest.raises(FormatError, match="hdscore") as err:
        finished_rows(tmp_path / "eval")
    assert str(metrics) in str(err.value)


def test_a_benchmark_stopped_half_way_commits_its_finished_episodes(tmp_path):
    scenes = [("straight_lead", str(STRAIGHT), "in_domain")]
    committed = tmp_path / "docs_results"

    def session(name, seeds, stop_after=None):
        out = tmp_path / name
        out.mkdir()
        (out / "reproduce.json").write_text(json.dumps(asdict(quick_config()), default=list))
        main = out / "benchmark" / "main"
        csv = committed / "main.csv"
        rows = evaluate(["route-follower"], scenes, seeds, main, max_steps=20, committed=csv if csv.is_file() else None)
        if stop_after is not None:  # the machine went with the session: only these episodes finished
            for path in main.rglob("metrics.json"):
                if json.loads(path.read_text())["seed"] not in stop_after:
                    path.unlink()
        return out, rows

    first, _ = session("s1", [0, 1], stop_after={0})
    assert not (first / "benchmark" / "main" / "episodes.csv").exists()  # the part never finished
    assert save_run(first, committed, frozen_difference)["episodes"] == {"main": 1}
    assert [r["seed"] for r in read_committed(committed / "main.csv")] == [0]
    assert not (committed / "ablations.csv").exists()
    # the next session imports seed 0 and runs seed 1 and 2 only
    second, rows = session("s2", [0, 1, 2])
    assert sum(1 for _ in (second / "benchmark" / "main").rglob("record.json")) == 2
    assert save_run(second, committed, frozen_difference)["episodes"]["main"] == 3
    whole, one_session = session("s3", [0, 1, 2])  # everything imported now
    assert not list((whole / "benchmark" / "main").rglob("record.json"))
    key = lambda r: r["seed"]  # noqa: E731
    cols = ("seed", "steps", "termination", *METRICS)
    assert [[r[c] for c in cols] for r in sorted(one_session, key=key)] == [
        [r[c] for c in cols] for r in sorted(rows, key=key)
    ]


def _files(folder):
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*.safetensors"))}


@pytest.mark.slow
def test_a_run_goes_on_on_a_fresh_machine_from_its_committed_models(tmp_path):
    cfg = quick_config(
        bases=("ad-mlp",),
        baselines=(),
        train_scene_dirs=(str(STRAIGHT),),
        members=1,
        onpolicy_rounds=2,
        onpolicy_agent=("",),
        selection_candidates=("", "+paper"),
        validation_scenes=(("intersection_left", str(resolve_scene("intersection_left")), "validation"),),
    )
    first, committed = tmp_path / "session1", tmp_path / "docs_results"
    reproduce(first, cfg, [], until="onpolicy")
    written = save_run(first, committed, frozen_difference)
    assert written["models"] == ["adapter-ad-mlp", "value", "value-dagger", "value-dagger2", "value-final"]
    assert written["data"] == ["ad-mlp", "onpolicy-ad-mlp", "onpolicy2-ad-mlp"]
    assert save_run(first, committed, frozen_difference)["models"] == []  # again: nothing new
    # the session stopped before round 2's Q model was committed
    shutil.rmtree(committed / RUN / "models" / "value-dagger2")
    second = tmp_path / "session2"
    said = []
    on = replace(cfg, benchmark=replace(cfg.benchmark, committed=str(committed)))
    reproduce(second, on, [], until="onpolicy", say=said.append)
    assert any("adapter-ad-mlp, value, value-dagger, value-final (trained in an earlier session)" in s for s in said)
    assert not any(s.startswith("training") and "value-dagger," in s for s in said)  # not trained again
    # the data round 2's Q model trains on was made again (the expert data and both rounds),
    # the same as the first session's: same code, seed and models give the same data
    record = json.loads((second / "regenerated.json").read_text())
    assert set(record) == {"ad-mlp", "onpolicy-ad-mlp", "onpolicy2-ad-mlp"}
    assert all(r["same"] for r in record.values()), record
    # and so the same Q model: training is reproducible from its seed
    assert _files(second / "models") == _files(first / "models")
    # a run with every model committed needs no data at all
    third = tmp_path / "session3"
    save_run(second, committed, frozen_difference)
    reproduce(third, on, [], until="onpolicy")
    assert not (third / "data").exists() and _files(third / "models") == _files(first / "models")
    # the selection's episodes are committed too: a session that stops before the choice is
    # written leaves its finished episodes, and the next one runs none of them again
    chosen = reproduce(third, on, [], until="selection")["selection"]
    assert save_run(third, committed, frozen_difference)["validation"] == 8  # 8 candidates, 1 scene
    (committed / RUN / "selection.json").unlink()
    fourth = tmp_path / "session4"
    again = reproduce(fourth, on, [], until="selection")["selection"]
    assert not list((fourth / "validation").rglob("record.json"))  # every episode imported
    assert {k: v for k, v in again.items() if k != "frozen_utc"} == {
        k: v for k, v in chosen.items() if k != "frozen_utc"
    }
    # refusals: a committed run of other settings, a checkpoint of the same name with other weights
    other = tmp_path / "other"
    reproduce(other, replace(cfg, tail=3, onpolicy=False), [], until="models")
    with pytest.raises(InputError, match="'tail'"):
        save_run(other, committed, frozen_difference)
    with pytest.raises(InputError, match="'tail'"):
        reproduce(other, replace(on, tail=3, onpolicy=False), [], until="models")
    weights = second / "models" / "value" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:-1] + b"\0")
    with pytest.raises(InputError, match="other weights"):
        save_run(second, committed, frozen_difference)


@pytest.mark.slow
def test_the_baselines_checkpoints_and_their_chosen_epochs_go_on_across_sessions(tmp_path):
    """The baselines' budget checkpoints and snapshots are committed (run/models/epochs-E): a
    fresh machine chooses among them without their data; the choice, once committed, is kept."""
    cfg = quick_config(
        bases=("ad-mlp",),
        baselines=("ad-mlp-cf",),
        train_scene_dirs=(str(STRAIGHT),),
        members=1,
        onpolicy=False,
        selection_candidates=("",),
        validation_scenes=(("intersection_left", str(resolve_scene("intersection_left")), "validation"),),
    )
    first, committed = tmp_path / "session1", tmp_path / "docs_results"
    on = replace(cfg, benchmark=replace(cfg.benchmark, committed=str(committed)))
    reproduce(first, cfg, [], until="models")
    written = save_run(first, committed, frozen_difference)
    assert written["snapshots"] == {"epochs-1": ["ad-mlp-cf"], "epochs-2": ["ad-mlp-cf"]}
    second = tmp_path / "session2"
    chosen = reproduce(second, on, [], until="selection")["baseline_selection"]
    assert not (second / "data").exists()  # every checkpoint came back: no data needed
    assert _files(second / "models" / "epochs-1") == _files(first / "models" / "epochs-1")
    e = chosen["chosen"]["ad-mlp-cf"]
    assert _files(second / "models" / "ad-mlp-cf") == _files(second / "models" / f"epochs-{e}" / "ad-mlp-cf")
    assert set(chosen["candidates"]["ad-mlp-cf"]) == {"1", "2"}
    save_run(second, committed, frozen_difference)
    assert json.loads((committed / RUN / "baseline_selection.json").read_text()) == chosen
    third = tmp_path / "session3"
    assert reproduce(third, on, [], until="selection")["baseline_selection"] == chosen
    assert not (third / "validation-baselines").exists()  # the committed choice: nothing evaluated again


def test_the_commit_command_refuses_a_folder_that_is_no_run(tmp_path):
    (tmp_path / "notes").mkdir()
    proc = subprocess.run(
        [sys.executable, "-m", "bench.commit_run", "--run", str(tmp_path / "notes"), "--to", str(tmp_path / "c")],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and "no reproduce.json" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "c").exists()


def test_a_training_longer_than_a_session_goes_on_from_its_committed_state(tmp_path):
    """A checkpoint still training at commit time leaves its training state in the committed
    run; a fresh machine's run takes it back (where it has no state of its own) and goes on
    from that epoch; once the checkpoint is committed, its state goes from the committed run."""
    from mpa.evaluation.run_state import restore_run

    out, committed, said = tmp_path / "out", tmp_path / "docs_results", []
    (out / "models" / "epochs-70").mkdir(parents=True)
    (out / "reproduce.json").write_text("{}")
    state = out / "models" / "epochs-70" / ".bc-safe.training.safetensors"
    kept = committed / RUN / "models" / "epochs-70" / state.name
    state.write_bytes(b"after epoch 5")

    def commit():
        return save_run(out, committed, lambda a, b: "", say=said.append)["training_states"]

    assert commit() == ["epochs-70/bc-safe"] and kept.read_bytes() == b"after epoch 5"
    assert commit() == []  # nothing further on
    state.write_bytes(b"after epoch 9")
    assert commit() == ["epochs-70/bc-safe"] and kept.read_bytes() == b"after epoch 9"
    fresh = tmp_path / "fresh"
    restore_run(fresh, committed, [], said.append)
    assert (fresh / "models" / "epochs-70" / state.name).read_bytes() == b"after epoch 9"
    (fresh / "models" / "epochs-70" / state.name).write_bytes(b"after epoch 10")  # its own, further on
    restore_run(fresh, committed, [], said.append)
    assert (fresh / "models" / "epochs-70" / state.name).read_bytes() == b"after epoch 10"
    # the training ends: the checkpoint is committed and its state leaves the committed run
    done = out / "models" / "epochs-70" / "bc-safe"
    done.mkdir()
    (done / "config.json").write_text(json.dumps({"training": {"provenance": {"seed": 0}}}))
    (done / "model.safetensors").write_bytes(b"weights")
    state.unlink()
    commit()
    assert not kept.exists() and (committed / RUN / "models" / "epochs-70" / "bc-safe" / "model.safetensors").is_file()
    later = tmp_path / "later"
    restore_run(later, committed, [], said.append)
    assert (later / "models" / "epochs-70" / "bc-safe" / "model.safetensors").read_bytes() == b"weights"
    assert not (later / "models" / "epochs-70" / state.name).exists()


def test_a_baseline_snapshots_validation_episodes_go_on_across_sessions(tmp_path):
    # a session stopped during the baselines' choice of epochs: the finished episodes of each
    # snapshot are committed on their own (one agent name, each snapshot its checkpoints), and
    # the next session's evaluation of that snapshot imports them instead of running them again
    from mpa.evaluation.run_state import BASELINE_VALIDATION, committed_baseline_episodes

    scenes = [("straight_lead", str(STRAIGHT), "validation")]
    out, committed = tmp_path / "s1", tmp_path / "docs_results"
    out.mkdir()
    (out / "reproduce.json").write_text(json.dumps(asdict(quick_config()), default=list))
    for epochs, seeds in (("epochs-20", [0, 1]), ("epochs-40", [0])):
        evaluate(["route-follower"], scenes, seeds, out / BASELINE_VALIDATION / "bc-safe" / epochs, max_steps=20)
    (out / "regenerated.json").write_text('{"ltf": {"same": false}}')  # committed too: what this machine made
    assert save_run(out, committed, frozen_difference)["baseline_validation"] == {
        "bc-safe/epochs-20": 2,
        "bc-safe/epochs-40": 1,
    }
    assert json.loads((committed / RUN / "regenerated.json").read_text()) == {"ltf": {"same": False}}
    csv = committed_baseline_episodes(committed, "bc-safe", "epochs-20")
    assert csv == committed / BASELINE_VALIDATION / "bc-safe" / "epochs-20.csv"
    assert sorted(r["seed"] for r in read_committed(csv)) == [0, 1]
    again = tmp_path / "s2" / "eval"
    rows = evaluate(["route-follower"], scenes, [0, 1], again, max_steps=20, committed=csv)
    assert not list(again.rglob("record.json")) and [r["seed"] for r in rows] == [0, 1]
    with pytest.raises(InputError, match="not a safe name"):
        committed_baseline_episodes(committed, "../x", "epochs-20")
