"""Damaged HUGSIM episodes and splat files, made in code: each is a clear error, never a
traceback, a NaN or a silent DAC of 0.

``mpa score --hugsim`` is run on a valid episode damaged one way per case (data.pkl fields
of the wrong type / shape / value, missing keys, huge arrays, truncated or garbage PLYs,
zero vertices, no plans) and must exit 2 with ``error: FILE: field ...``.
"""

import copy
import json
import pickle
import re
import warnings

import numpy as np
import pytest
from typer.testing import CliRunner

from mpa.cli import app
from mpa.errors import FormatError
from mpa.records import hugsim_format as hf
from mpa.records.hugsim_format import to_camera_convention, write_hugsim, write_ply_xyz

runner = CliRunner()


def _frames(n=10):
    """Ego drives +x at 4 m/s (0.5 s frames); one parked car far to the left."""
    frames = []
    for i in range(n):
        x = 2.0 * i
        frames.append(
            {
                "time_stamp": 0.5 * i,
                "is_key_frame": True,
                "ego_box": [x, 0.0, 0.0, 1.6, 3.0, 1.5, 0.0],
                "obj_boxes": [[40.0, 8.0, 0.0, 1.8, 4.5, 1.6, 0.0]],
                "obj_names": ["car"],
                "planned_traj": {"traj": [(x + 2.0 * k, 0.0, 0.0) for k in range(1, 7)], "timestep": 0.5},
                "collision": False,
                "rc": 0.05 * (i + 1),
            }
        )
    return frames


def _ground():
    gx, gy = np.meshgrid(np.arange(-10, 60, 0.5), np.arange(-4, 4, 0.5), indexing="ij")
    return np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], -1)


def _scene():
    return np.stack([np.linspace(0, 50, 200), np.full(200, 15.0), np.full(200, 0.5)], -1)


@pytest.fixture
def episode(tmp_path):
    folder = tmp_path / "ep"
    write_hugsim(folder, _frames(), _ground(), _scene())
    return folder


def _score(folder):
    return runner.invoke(app, ["score", "--hugsim", str(folder), "--json"])


def test_the_valid_episode_scores_with_finite_json(episode):
    res = _score(episode)
    assert res.exit_code == 0, res.output
    got = json.loads(res.stdout)
    assert set(got) >= {"rc", "nc", "dac", "ttc", "com", "hdscore"}
    assert all(np.isfinite(v) for v in got.values())
    assert got["dac"] == 100.0 and got["nc"] == 100.0


# ------------------------------------------------------------------ damage helpers
def _pkl(mutate):
    """Rewrite data.pkl after ``mutate(frames)`` (returning a replacement object, or None)."""

    def damage(folder):
        frames = copy.deepcopy(_frames())
        out = mutate(frames)
        obj = [{"type": "closeloop", "frames": frames}] if out is None else out
        (folder / "data.pkl").write_bytes(pickle.dumps(obj, protocol=4))

    return damage


def _set(i, key, value):
    def mutate(frames):
        frames[i][key] = value

    return _pkl(mutate)


def _plan(i, key, value):
    def mutate(frames):
        frames[i]["planned_traj"][key] = value

    return _pkl(mutate)


def _raw(name, data):
    def damage(folder):
        (folder / name).write_bytes(data)

    return damage


def _truncate(name, keep=0.5):
    def damage(folder):
        p = folder / name
        b = p.read_bytes()
        p.write_bytes(b[: int(len(b) * keep)])

    return damage


def _remove(name):
    def damage(folder):
        (folder / name).unlink()

    return damage


def _ascii_ply(name, header_props, rows, count=None):
    def damage(folder):
        lines = ["ply", "format ascii 1.0", f"element vertex {len(rows) if count is None else count}"]
        lines += [f"property {p}" for p in header_props] + ["end_header"] + rows
        (folder / name).write_text("\n".join(lines) + "\n")

    return damage


def _ply_points(name, xyz):
    def damage(folder):
        write_ply_xyz(folder / name, to_camera_convention(np.asarray(xyz, float).reshape(-1, 3)))

    return damage


class _Evil:
    def __reduce__(self):
        import os

        return (os.system, ("echo pwned",))


def _all_frames(key, value):
    def mutate(frames):
        for fr in frames:
            fr[key] = value

    return _pkl(mutate)


def _all_plans(traj):
    def mutate(frames):
        for fr in frames:
            fr["planned_traj"]["traj"] = traj

    return _pkl(mutate)


def _many_frames(frames):
    return [{"type": "closeloop", "frames": [frames[0]] * (hf.MAX_FRAMES + 1)}]


# (id, damage, file named in the message, message fragment)
CASES = [
    # data.pkl as a whole
    ("pkl-missing", _remove("data.pkl"), "data.pkl", "file not found"),
    ("pkl-truncated", _truncate("data.pkl"), "data.pkl", "not a HUGSIM data.pkl"),
    ("pkl-garbage", _raw("data.pkl", bytes(range(256)) * 8), "data.pkl", "not a HUGSIM data.pkl"),
    ("pkl-empty-file", _raw("data.pkl", b""), "data.pkl", "not a HUGSIM data.pkl"),
    ("pkl-code", _pkl(lambda f: _Evil()), "data.pkl", "refusing to load global"),
    ("pkl-an-int", _pkl(lambda f: 7), "data.pkl", "expected a dict"),
    ("pkl-two-records", _pkl(lambda f: [{"frames": f}, {"frames": f}]), "data.pkl", "one experiment record"),
    ("pkl-no-frames", _pkl(lambda f: [{"type": "closeloop"}]), "field 'frames'", "missing"),
    ("frames-a-dict", _pkl(lambda f: [{"frames": {"0": f[0]}}]), "field 'frames'", "non-empty list"),
    ("frames-a-string", _pkl(lambda f: [{"frames": "frames"}]), "field 'frames'", "non-empty list"),
    ("frames-empty", _pkl(lambda f: [{"frames": []}]), "field 'frames'", "non-empty list"),
    ("frames-huge", _pkl(_many_frames), "field 'frames'", "limit"),
    ("frame-a-list", _pkl(lambda f: f.__setitem__(2, [1, 2, 3])), "field 'frames[2]'", "expected a dict"),
    ("frame-none", _pkl(lambda f: f.__setitem__(4, None)), "field 'frames[4]'", "expected a dict"),
    # missing keys
    *[
        (f"missing-{k}", _pkl(lambda f, k=k: f[3].pop(k) and None), f"frames[3].{k}", "missing")
        for k in ("time_stamp", "is_key_frame", "ego_box", "obj_boxes", "obj_names", "planned_traj", "rc")
    ],
    # time_stamp / is_key_frame
    ("time-string", _set(1, "time_stamp", "0.5"), "frames[1].time_stamp", "expected a number"),
    ("time-none", _set(1, "time_stamp", None), "frames[1].time_stamp", "expected a number"),
    ("time-nan", _set(1, "time_stamp", float("nan")), "frames[1].time_stamp", "finite"),
    ("time-huge-int", _set(1, "time_stamp", 10**400), "frames[1].time_stamp", "too large"),
    ("time-backwards", _set(5, "time_stamp", 0.1), "frames[5].time_stamp", "strictly increase"),
    ("key-frame-string", _set(1, "is_key_frame", "yes"), "frames[1].is_key_frame", "true / false"),
    ("key-frame-2", _set(1, "is_key_frame", 2), "frames[1].is_key_frame", "true / false"),
    # ego_box
    ("ego-6-numbers", _set(2, "ego_box", [0, 0, 0, 1.6, 3.0, 1.5]), "frames[2].ego_box", "7 numbers"),
    ("ego-8-numbers", _set(2, "ego_box", [0] * 8), "frames[2].ego_box", "7 numbers"),
    ("ego-empty", _set(2, "ego_box", []), "frames[2].ego_box", "7 numbers"),
    ("ego-strings", _set(2, "ego_box", ["0"] * 7), "frames[2].ego_box", "strings"),
    ("ego-a-string", _set(2, "ego_box", "0 0 0 1 1 1 0"), "frames[2].ego_box", "got str"),
    ("ego-a-dict", _set(2, "ego_box", {"x": 0}), "frames[2].ego_box", "got dict"),
    ("ego-nan", _set(2, "ego_box", [np.nan, 0, 0, 1.6, 3.0, 1.5, 0]), "frames[2].ego_box", "NaN or inf"),
    ("ego-inf", _set(2, "ego_box", [0, 0, 0, 1.6, np.inf, 1.5, 0]), "frames[2].ego_box", "NaN or inf"),
    ("ego-1e30", _set(2, "ego_box", [1e30, 0, 0, 1.6, 3.0, 1.5, 0]), "frames[2].ego_box", "beyond"),
    ("ego-zero-width", _set(2, "ego_box", [4, 0, 0, 0.0, 3.0, 1.5, 0]), "frames[2].ego_box", "box sides"),
    ("ego-nested", _set(2, "ego_box", [[0, 0, 0, 1.6, 3.0, 1.5, 0]]), "frames[2].ego_box", "shape"),
    ("ego-none-inside", _set(2, "ego_box", [0, 0, 0, None, 3.0, 1.5, 0]), "frames[2].ego_box", "expected numbers"),
    ("ego-bools", _set(2, "ego_box", [True] * 7), "frames[2].ego_box", "booleans"),
    # obj_boxes / obj_names
    ("boxes-6-cols", _set(1, "obj_boxes", [[1, 2, 3, 4, 5, 6]]), "frames[1].obj_boxes", "shape"),
    ("boxes-ragged", _set(1, "obj_boxes", [[1] * 7, [1] * 6]), "frames[1].obj_boxes", "numeric"),
    ("boxes-strings", _set(1, "obj_boxes", [["a"] * 7]), "frames[1].obj_boxes", "strings"),
    ("boxes-a-number", _set(1, "obj_boxes", 3.0), "frames[1].obj_boxes", "got float"),
    ("boxes-nan", _set(1, "obj_boxes", [[np.nan] * 7]), "frames[1].obj_boxes", "NaN or inf"),
    ("boxes-negative-size", _set(1, "obj_boxes", [[40, 8, 0, -1, 4, 1, 0]]), "frames[1].obj_boxes", "box sides"),
    (
        "boxes-huge",
        _set(1, "obj_boxes", [[40.0, 8.0, 0.0, 1.8, 4.5, 1.6, 0.0]] * (hf.MAX_OBJECTS + 1)),
        "frames[1].obj_boxes",
        "limit",
    ),
    ("names-count", _set(1, "obj_names", ["car", "car"]), "frames[1].obj_names", "2 names for 1 boxes"),
    ("names-an-int", _set(1, "obj_names", 5), "frames[1].obj_names", "list of strings"),
    ("names-numbers", _set(1, "obj_names", [1]), "frames[1].obj_names", "list of strings"),
    # planned_traj
    ("plan-a-list", _set(1, "planned_traj", [[0, 0, 0]]), "frames[1].planned_traj", "'traj' and 'timestep'"),
    ("plan-no-timestep", _set(1, "planned_traj", {"traj": []}), "frames[1].planned_traj", "'traj' and 'timestep'"),
    ("plan-2-cols", _plan(1, "traj", [[1.0, 2.0]] * 6), "frames[1].planned_traj.traj", "shape"),
    ("plan-inf", _plan(1, "traj", [(np.inf, 0.0, 0.0)] * 6), "frames[1].planned_traj.traj", "NaN or inf"),
    ("plan-strings", _plan(1, "traj", [("1", "2", "3")]), "frames[1].planned_traj.traj", "strings"),
    ("plan-1e30", _plan(1, "traj", [(1e30, 0.0, 0.0)] * 6), "frames[1].planned_traj.traj", "beyond"),
    (
        "plan-huge",
        _plan(1, "traj", [(1.0, 0.0, 0.0)] * (hf.MAX_PLAN_POINTS + 1)),
        "frames[1].planned_traj.traj",
        "limit",
    ),
    ("timestep-zero", _plan(1, "timestep", 0.0), "frames[1].planned_traj.timestep", "outside"),
    ("timestep-string", _plan(1, "timestep", "0.5"), "frames[1].planned_traj.timestep", "expected a number"),
    ("timestep-nan", _plan(1, "timestep", float("nan")), "frames[1].planned_traj.timestep", "finite"),
    # rc
    ("rc-none", _set(1, "rc", None), "frames[1].rc", "expected a number"),
    ("rc-negative", _set(1, "rc", -0.5), "frames[1].rc", "outside"),
    ("rc-a-list", _set(1, "rc", [0.5]), "frames[1].rc", "expected a number"),
    # nothing to score (would print NaN)
    ("no-plans", _all_plans([]), "data.pkl: field 'planned_traj'", "no frame to score"),
    ("one-point-plans", _all_plans([(1.0, 0.0, 0.0)]), "field 'planned_traj'", "no frame to score"),
    ("no-key-frames", _all_frames("is_key_frame", False), "field 'planned_traj'", "no frame to score"),
    # ground.ply
    ("ground-missing", _remove("ground.ply"), "ground.ply", "file not found"),
    ("ground-truncated", _truncate("ground.ply"), "ground.ply", "truncated"),
    ("ground-garbage", _raw("ground.ply", bytes(range(256)) * 8), "ground.ply", "not a PLY"),
    ("ground-empty-file", _raw("ground.ply", b""), "ground.ply", "not a PLY"),
    ("ground-no-end-header", _raw("ground.ply", b"ply\nformat ascii 1.0\n" + b"x" * 70000), "ground.ply", "end_header"),
    ("ground-bad-format", _raw("ground.ply", b"ply\nformat wavy 1.0\nend_header\n"), "ground.ply", "malformed PLY"),
    ("ground-zero-vertices", _ply_points("ground.ply", np.zeros((0, 3))), "ground.ply: field 'vertex'", "zero"),
    ("ground-nan", _ply_points("ground.ply", [[0, 0, 0], [np.nan, 0, 0]]), "ground.ply: field 'vertex.", "NaN"),
    ("ground-1e30", _ply_points("ground.ply", [[0, 0, 0], [1e30, 0, 0]]), "ground.ply: field 'vertex.", "more than"),
    (
        "ground-list-property",
        _ascii_ply("ground.ply", ["list uchar float x", "float y", "float z"], ["1 0.5 1 2", "1 0.5 1 2"]),
        "ground.ply: field 'vertex.x'",
        "list property",
    ),
    (
        "ground-text-in-floats",
        _ascii_ply("ground.ply", ["float x", "float y", "float z"], ["abc 1 2", "1 2 3"]),
        "ground.ply",
        "malformed PLY",
    ),
    (
        "ground-missing-z",
        _ascii_ply("ground.ply", ["float x", "float y"], ["1 2", "1 2"]),
        "ground.ply: field 'vertex.z'",
        "missing",
    ),
    (
        "ground-no-vertex-element",
        _raw("ground.ply", b"ply\nformat ascii 1.0\nelement face 1\nproperty float a\nend_header\n1\n"),
        "ground.ply: field 'vertex'",
        "no vertex element",
    ),
    (
        "ground-claims-1e12-vertices",
        _ascii_ply("ground.ply", ["float x", "float y", "float z"], ["1 2 3"], count=10**12),
        "ground.ply: field 'vertex'",
        "outside",
    ),
    (
        "ground-claims-more-rows",
        _ascii_ply("ground.ply", ["float x", "float y", "float z"], ["1 2 3"], count=1000),
        "ground.ply: field 'vertex'",
        "truncated",
    ),
    # scene.ply
    ("scene-missing", _remove("scene.ply"), "scene.ply", "file not found"),
    ("scene-truncated", _truncate("scene.ply", 0.7), "scene.ply", "truncated"),
    ("scene-garbage", _raw("scene.ply", b"\x00\xff" * 500), "scene.ply", "not a PLY"),
    ("scene-nan", _ply_points("scene.ply", [[0, 0, np.nan]]), "scene.ply: field 'vertex.", "NaN"),
    (
        "scene-text-in-floats",
        _ascii_ply("scene.ply", ["float x", "float y", "float z"], ["1 2 three"]),
        "scene.ply",
        "malformed PLY",
    ),
    (
        "scene-uchar-list",
        _ascii_ply("scene.ply", ["float x", "list uchar float y", "float z"], ["1 2 1 2 3"]),
        "scene.ply: field 'vertex.y'",
        "list property",
    ),
    # the folder itself
    ("folder-missing", lambda folder: None, "nope", "not found"),
]


@pytest.mark.parametrize("damage,where,fragment", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_damaged_hugsim_episode_is_a_clear_error(episode, damage, where, fragment):
    target = episode
    if where == "nope":
        target = episode / "nope"
    damage(episode)
    res = _score(target)
    assert res.exit_code == 2, (res.exit_code, res.output)
    assert res.stderr.startswith("error: "), res.stderr
    assert where in res.stderr and fragment in res.stderr, res.stderr
    assert "Traceback" not in res.output and res.stdout == ""


def test_empty_scene_ply_is_accepted_as_no_static_obstacles(episode):
    """scene.ply with zero vertices is a valid open area (NC / TTC test car boxes only),
    unlike an empty ground.ply, which would turn every footprint off-road."""
    _ply_points("scene.ply", np.zeros((0, 3)))(episode)
    res = _score(episode)
    assert res.exit_code == 0, res.output
    assert all(np.isfinite(v) for v in json.loads(res.stdout).values())


def test_text_output_prints_no_nan(episode):
    res = runner.invoke(app, ["score", "--hugsim", str(episode)])
    assert res.exit_code == 0 and not re.search(r"\bnan\b", res.stdout, re.I)
    _all_plans([])(episode)
    res = runner.invoke(app, ["score", "--hugsim", str(episode)])
    assert res.exit_code == 2 and res.stdout == "" and "undefined" in res.stderr


def test_empty_ground_in_memory_is_refused_by_strict_scoring():
    """Our records go the same way: a scene without ground splats gives an episode without
    ground points, which ``score_episode(strict=True)`` (what ``mpa score`` uses) refuses."""
    from mpa.metrics.hugsim import score_episode
    from tests.conftest import make_episode

    ep = make_episode(ground=np.zeros((0, 2)))
    assert score_episode(ep).as_dict()["dac"] == 0.0  # the silent number the check prevents
    with pytest.raises(FormatError, match="ground points.*empty"):
        score_episode(ep, strict=True)


def test_score_record_without_ground_names_the_arrays_file(tmp_path):
    """``mpa score`` on our record format: a record without ground points is an error naming
    its arrays file (made with ``mpa sim run``, then its ground points removed)."""
    from safetensors.numpy import load_file, save_file

    from mpa.scene.builders import BUILDERS
    from mpa.scene.io import save_scene

    scene = save_scene(BUILDERS["straight_lead"](steps=30), tmp_path / "scene")
    ep = tmp_path / "ep"
    assert (
        runner.invoke(app, ["sim", "run", "--scene", str(scene), "--max-steps", "3", "--out", str(ep)]).exit_code == 0
    )
    arrays = load_file(str(ep / "record.safetensors"))
    arrays["ground_points"] = np.zeros((0, 3))
    save_file(arrays, str(ep / "record.safetensors"))
    res = runner.invoke(app, ["score", str(ep)])
    assert res.exit_code == 2, res.output
    assert "record.safetensors: field 'ground" in res.stderr and "Traceback" not in res.output


# ------------------------------------------------------------------ splat PLYs (read_ply)
def _splat_file(tmp_path, **overrides):
    from mpa.render.splats import GaussianCloud, write_ply

    n = 4
    cloud = GaussianCloud(
        np.arange(n * 3, dtype=float).reshape(n, 3),
        np.full((n, 3), 0.1),
        np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
        np.full(n, 0.5),
        np.full((n, 3), 0.5),
        np.zeros(n, np.uint8),
    )
    path = write_ply(tmp_path / "splats.ply", cloud)
    if overrides:
        from plyfile import PlyData, PlyElement

        v = PlyData.read(str(path))["vertex"].data.copy()
        for k, val in overrides.items():
            v[k][1] = val
        PlyData([PlyElement.describe(v, "vertex")]).write(str(path))
    return path


SPLAT_CASES = [
    ("huge-log-scale", {"scale_0": 1e4}, "vertex.scale_0", "log-scale"),
    ("log-scale-above-1km", {"scale_2": 8.0}, "vertex.scale_2", "1000 m"),
    ("tiny-log-scale", {"scale_1": -1e4}, "vertex.scale_1", "log-scale"),
    ("nan-scale", {"scale_1": np.nan}, "vertex.scale_1", "NaN"),
    ("inf-opacity", {"opacity": np.inf}, "vertex.opacity", "NaN"),
    ("nan-rotation", {"rot_2": np.nan}, "vertex.rot_2", "NaN"),
    ("zero-quaternion", {"rot_0": 0.0}, "vertex.rot_0..3", "zero quaternion"),
    ("nan-position", {"x": np.nan}, "vertex.x", "NaN"),
    ("far-position", {"y": 1e30}, "vertex.y", "beyond"),
    ("nan-colour", {"f_dc_1": np.nan}, "vertex.f_dc_1", "NaN"),
    ("unknown-label", {"semantic": 77}, "vertex.semantic", "unknown label"),
]


@pytest.mark.parametrize("overrides,field,fragment", [c[1:] for c in SPLAT_CASES], ids=[c[0] for c in SPLAT_CASES])
def test_damaged_splat_ply_names_file_and_field(tmp_path, overrides, field, fragment):
    from mpa.render.splats import read_ply

    path = _splat_file(tmp_path, **overrides)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a numpy overflow warning instead of an error is the defect
        with pytest.raises(FormatError) as err:
            read_ply(path)
    assert str(path) in str(err.value) and err.value.field == field and fragment in str(err.value)


def test_valid_splats_read_without_warnings_and_give_finite_covariances(tmp_path):
    from mpa.render.splats import covariances, read_ply

    path = _splat_file(tmp_path, opacity=-1e4, rot_0=1e30, rot_1=1e30)  # extreme but finite, meaningful
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cloud = read_ply(path)
        cov = covariances(cloud)
    assert np.all(np.isfinite(cov)) and np.all(np.isfinite(cloud.opacity)) and cloud.opacity[1] == 0.0
    np.testing.assert_allclose(np.linalg.norm(cloud.quats, axis=1), 1.0)


def test_splat_ply_with_list_property_or_garbage(tmp_path):
    from mpa.render.splats import read_ply

    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nend_header\n\x00")
    with pytest.raises(FormatError, match="truncated"):
        read_ply(bad)
    bad.write_bytes(b"\x89PNG\r\n" + bytes(100))
    with pytest.raises(FormatError, match="not a PLY"):
        read_ply(bad)
