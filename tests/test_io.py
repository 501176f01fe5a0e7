import json
import pickle
import shutil

import numpy as np
import pytest

from mpa.config import SimConfig
from mpa.episodes.runner import run_episode
from mpa.errors import FormatError
from mpa.metrics.hugsim import score_episode
from mpa.records.episode import EpisodeRecord
from mpa.records.hugsim_format import episode_from_hugsim, load_data_pkl, write_hugsim
from mpa.registry import make_agent
from mpa.scene.builders import BUILDERS
from mpa.scene.catalog import resolve_scene
from mpa.scene.io import load_scene, save_scene
from tests.conftest import DATA


@pytest.fixture
def scene_dir(tmp_path):
    return save_scene(BUILDERS["straight_lead"](steps=40), tmp_path / "s")


def test_scene_round_trip(scene_dir):
    a = BUILDERS["straight_lead"](steps=40)
    b = load_scene(scene_dir)
    assert (
        b.id == a.id
        and len(b.lanes) == len(a.lanes)
        and [x.controller for x in b.agents] == [x.controller for x in a.agents]
    )
    np.testing.assert_allclose(b.agent_log, a.agent_log)
    np.testing.assert_allclose(b.lanes[0].centerline, a.lanes[0].centerline, atol=1e-4)


def _edit_json(scene_dir, fn):
    p = scene_dir / "scene.json"
    meta = json.loads(p.read_text())
    fn(meta)
    p.write_text(json.dumps(meta))


@pytest.mark.parametrize(
    "edit, field",
    [
        (lambda m: m.pop("lanes"), "lanes"),
        (lambda m: m["agents"][0].update(controller="teleport"), "agents[0].controller"),
        (lambda m: m["agents"][0].update(kind="ufo"), "agents[0].kind"),
        (lambda m: m["agents"][0].update(size=[4.5, -1, 1.6]), "agents[0].size"),
        (lambda m: m.update(dt=-0.25), "dt"),
        (lambda m: m["lanes"][0].update(successors=["nowhere"]), "lanes[0].successors"),
        (lambda m: m["agents"][0]["params"].update(lanes=["nowhere"]), "agents[0].params.lanes"),
        (lambda m: m["lanes"][0].update(centerline=[[0, float("nan")], [1, 1]]), "lanes[0].centerline"),
    ],
)
def test_bad_scene_fields_are_named(scene_dir, edit, field):
    _edit_json(scene_dir, edit)
    with pytest.raises(FormatError) as err:
        load_scene(scene_dir)
    assert err.value.field == field and "scene.json" in str(err.value)


def test_missing_scene_file_is_named(scene_dir):
    (scene_dir / "arrays.safetensors").unlink()
    with pytest.raises(FormatError, match="arrays.safetensors"):
        load_scene(scene_dir)


def test_nan_in_scene_arrays_is_named(scene_dir):
    from safetensors.numpy import load_file, save_file

    arrays = load_file(str(scene_dir / "arrays.safetensors"))
    arrays["ego_log"][3, 1] = np.nan
    save_file(arrays, str(scene_dir / "arrays.safetensors"))
    with pytest.raises(FormatError) as err:
        load_scene(scene_dir)
    assert err.value.field == "ego_log"


@pytest.fixture(scope="module")
def episode():
    scene = load_scene(resolve_scene("intersection_left"))
    return run_episode(scene, make_agent("route-follower"), seed=0, config=SimConfig(max_steps=60))


def test_record_round_trip_and_hugsim_export_import_scores(tmp_path, episode):
    episode.save(tmp_path / "rec")
    loaded = EpisodeRecord.load(tmp_path / "rec")
    ours = score_episode(loaded.to_scoring()).as_dict()
    assert ours == pytest.approx(episode.meta["metrics"])
    write_hugsim(tmp_path / "h", loaded.hugsim_frames(), loaded.arrays.ground_points, loaded.arrays.obstacle_points)
    theirs = score_episode(episode_from_hugsim(tmp_path / "h")).as_dict()
    for k in ours:
        assert theirs[k] == pytest.approx(ours[k], abs=1e-6), k
    data = load_data_pkl(tmp_path / "h" / "data.pkl")
    assert data["type"] == "closeloop" and len(data["frames"][0]["planned_traj"]["traj"]) == 5


def test_hugsim_clouds_use_camera_convention(tmp_path):
    from mpa.records.hugsim_format import read_ply_xyz

    write_hugsim(tmp_path, [], np.array([[1.0, 2.0, 3.0]]), np.array([[4.0, 5.0, 6.0]]))
    np.testing.assert_allclose(read_ply_xyz(tmp_path / "ground.ply"), [[-2.0, -3.0, 1.0]])


def test_unsafe_pickles_are_refused(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    (tmp_path / "data.pkl").write_bytes(pickle.dumps(Evil()))
    with pytest.raises(FormatError, match="refusing"):
        load_data_pkl(tmp_path / "data.pkl")


def test_hugsim_missing_field_is_named(tmp_path):
    shutil.copytree(DATA / "hugsim_episodes" / "case0", tmp_path / "c", dirs_exist_ok=True)
    data = load_data_pkl(tmp_path / "c" / "data.pkl")
    del data["frames"][3]["ego_box"]
    (tmp_path / "c" / "data.pkl").write_bytes(pickle.dumps([data]))
    with pytest.raises(FormatError) as err:
        episode_from_hugsim(tmp_path / "c")
    assert err.value.field == "frames[3].ego_box"


def test_record_writes_are_atomic(tmp_path, episode, monkeypatch):
    episode.save(tmp_path / "rec")
    before = (tmp_path / "rec" / "record.safetensors").read_bytes()
    import mpa.records.episode as mod

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(mod, "save", boom)
    with pytest.raises(RuntimeError):
        episode.save(tmp_path / "rec")
    assert (tmp_path / "rec" / "record.safetensors").read_bytes() == before
    assert not [p for p in (tmp_path / "rec").iterdir() if p.name.endswith(".tmp")]
