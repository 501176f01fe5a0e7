"""The typed arrays of an episode record (``mpa.records.arrays.RecordArrays``): saved and loaded
unchanged, validated by name, and stored as exactly the safetensors file of its ``as_dict()``."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from safetensors.numpy import load_file, save

from mpa.config import SimConfig
from mpa.episodes.runner import SelectionConfig, run_episode
from mpa.errors import FormatError
from mpa.records.arrays import ARRAY_KEYS, RecordArrays
from mpa.records.episode import RECORD_ARRAYS, EpisodeRecord
from mpa.registry import make_agent
from mpa.scene.catalog import resolve_scene
from mpa.scene.io import load_scene


@pytest.fixture(scope="module")
def record() -> EpisodeRecord:
    """A short episode with scored candidates (K > 0, NaN-free) on a scene with agents."""
    scene = load_scene(resolve_scene("straight_lead"))
    sel = SelectionConfig(candidates=True, horizon=2)
    return run_episode(scene, make_agent("route-follower"), 1, SimConfig(max_steps=8), "rf", selection=sel)


def assert_same_arrays(a: RecordArrays, b: RecordArrays) -> None:
    other = b.as_dict()
    assert list(other) == list(ARRAY_KEYS)
    for key, value in a.as_dict().items():
        assert value.dtype == other[key].dtype and value.shape == other[key].shape, key
        assert np.array_equal(value, other[key], equal_nan=True), key


def test_fields_shapes_and_sizes(record):
    a = record.arrays
    assert isinstance(a, RecordArrays)
    assert tuple(f.name for f in dataclasses.fields(a)) == ARRAY_KEYS == tuple(a.as_dict())
    assert a.num_steps == record.num_steps == 8 and a.ego_state.shape == (8, 5)
    assert a.num_agents == len(record.agent_names) == a.agent_boxes.shape[1] >= 1
    assert a.num_candidates == 21 and a.candidates.shape[:2] == (8, 21)
    assert a.frame_metrics.any()  # the recorder's scores replaced the zeros it started from
    with pytest.raises(TypeError):
        a["plan"]  # named fields only: no dict-style access
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.plan = a.plan


def test_replace_makes_a_new_container(record):
    a = record.arrays
    b = a.replace(rc=np.zeros_like(a.rc))
    assert b is not a and not b.rc.any() and a.rc.any()
    assert b.plan is a.plan  # the other arrays are shared, not copied


def test_record_round_trips_save_and_load(tmp_path, record):
    record.save(tmp_path / "rec")
    loaded = EpisodeRecord.load(tmp_path / "rec")
    assert_same_arrays(record.arrays, loaded.arrays)
    assert loaded.agent_names == record.agent_names and loaded.meta == record.meta
    assert loaded.source == str(tmp_path / "rec" / RECORD_ARRAYS)
    # a loaded record saves back to the same bytes
    loaded.save(tmp_path / "again")
    assert (tmp_path / "again" / RECORD_ARRAYS).read_bytes() == (tmp_path / "rec" / RECORD_ARRAYS).read_bytes()


def test_saved_file_is_the_safetensors_of_as_dict(tmp_path, record):
    record.save(tmp_path / "rec")
    assert (tmp_path / "rec" / RECORD_ARRAYS).read_bytes() == save(record.arrays.as_dict())
    assert sorted(load_file(str(tmp_path / "rec" / RECORD_ARRAYS))) == sorted(ARRAY_KEYS)


def _drop(key):
    return lambda d: d.pop(key)


def _set(key, fn):
    return lambda d: d.__setitem__(key, fn(d[key]))


def _nan_at_first(v):
    v = v.astype(float)  # a copy
    v.flat[0] = np.nan
    return v


BAD = {
    "missing frame_metrics": (_drop("frame_metrics"), "frame_metrics", "missing"),
    "missing chosen": (_drop("chosen"), "chosen", "missing"),
    "ego_box of 3 columns": (_set("ego_box", lambda v: v[:, :3]), "ego_box", "expected ('T', 7)"),
    "plan of another rank": (_set("plan", lambda v: v[..., 0]), "plan", "expected 3 dimensions"),
    "rc one step short": (_set("rc", lambda v: v[:-1]), "rc", "T = 7, but timestamps has T = 8"),
    "NaN timestamp": (_set("timestamps", _nan_at_first), "timestamps", "NaN or infinite"),
    "NaN in ego_state": (_set("ego_state", _nan_at_first), "ego_state", "NaN or infinite"),
    "NaN in frame_metrics": (_set("frame_metrics", _nan_at_first), "frame_metrics", "NaN or infinite"),
    "text array": (_set("control", lambda v: v.astype(str)), "control", "not numeric"),
    "chosen out of range": (_set("chosen", lambda v: v + 50), "chosen", "indices outside -1..20"),
    "collision not 0/1": (_set("collision", lambda v: v + 2), "collision", "0 or 1"),
}


@pytest.mark.parametrize("damage,field,problem", BAD.values(), ids=list(BAD))
def test_from_dict_names_the_file_and_field(record, damage, field, problem):
    arrays = dict(record.arrays.as_dict())
    damage(arrays)
    with pytest.raises(FormatError) as err:
        RecordArrays.from_dict(arrays, "some/record.safetensors")
    assert err.value.field == field and problem in err.value.problem, str(err.value)
    assert str(err.value).startswith(f"some/record.safetensors: field '{field}'")


def test_from_dict_keeps_meaningful_nan_and_the_arrays_themselves(record):
    arrays = dict(record.arrays.as_dict())
    arrays["candidate_q_true"] = _nan_at_first(arrays["candidate_q_true"])  # NaN: not computed
    boxes = arrays["agent_boxes"].copy()
    valid = arrays["agent_valid"].copy()
    valid[0, 0], boxes[0, 0] = 0, np.nan  # an absent agent's box is not read
    arrays.update(agent_boxes=boxes, agent_valid=valid, extra=np.zeros(3))  # other names: ignored
    out = RecordArrays.from_dict(arrays, "x")
    assert out.candidate_q_true is arrays["candidate_q_true"] and out.agent_boxes is boxes
    assert list(out.as_dict()) == list(ARRAY_KEYS)
    valid[0, 0] = 1  # the same NaN box, now of a present agent
    with pytest.raises(FormatError) as err:
        RecordArrays.from_dict(arrays, "x")
    assert err.value.field == "agent_boxes"
