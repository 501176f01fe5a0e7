"""Damaged data stores and bad options of the zarr writers and readers (issue 14, items 1, 2, 4,
5, 8, 9): counterfactual shards (`mpa counterfactual generate` / `stats`, ``load_shards``) and
the expert dataset (`mpa dataset build`, ``load_dataset``).

Each damaged input is made in code from a small real dataset (module fixtures, generated once)
and must end in exit code 2 with a message naming the file and field, never a traceback."""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mpa.cli import app
from mpa.counterfactual.generate import GenerateConfig, generate
from mpa.counterfactual.shards import SHARDS, load_shards
from mpa.errors import FormatError, InputError
from mpa.policies.dataset import build_dataset, load_dataset
from mpa.registry import make_agent
from mpa.scene.catalog import resolve_scene
from mpa.storage import checksums

SID = "custom_lead"  # a scene id that is not bundled, in a folder of another name
GEN = ["--horizon", "2", "--beams", "1", "--frame-stride", "40"]


def _cli(*args) -> tuple[int, str]:
    r = CliRunner().invoke(app, [str(a) for a in args])
    assert "Traceback" not in r.output, r.output
    return r.exit_code, r.output


def _scene_copy(dst: Path, sid: str = SID, name: str = "folder_a") -> Path:
    folder = dst / name
    shutil.copytree(resolve_scene("straight_lead"), folder)
    meta = json.loads((folder / "scene.json").read_text())
    meta["id"] = sid
    (folder / "scene.json").write_text(json.dumps(meta))
    return folder


@pytest.fixture(scope="module")
def cf(tmp_path_factory):
    """A real counterfactual dataset made by the CLI from a scene whose folder name differs
    from its (not bundled) id."""
    root = tmp_path_factory.mktemp("cfdata")
    _scene_copy(root / "scenes")
    code, out = _cli("counterfactual", "generate", "--scenes", root / "scenes", "--out", root / "data", *GEN)
    assert code == 0, out
    return root


@pytest.fixture
def data(cf, tmp_path) -> Path:
    """A fresh copy of the dataset to damage."""
    dst = tmp_path / "data"
    shutil.copytree(cf / "data", dst)
    return dst


# --- helpers that damage a dataset ----------------------------------------------------------


def _edit_json(path: Path, fn) -> None:
    obj = json.loads(path.read_text())
    fn(obj)
    path.write_text(json.dumps(obj))


def _shard(d: Path) -> Path:
    return d / SHARDS / SID


def _attrs(d: Path, fn) -> None:
    _edit_json(_shard(d) / "zarr.json", lambda m: fn(m["attributes"]))


def _chunks(folder: Path) -> list[Path]:
    return sorted(p for p in (folder / "c").rglob("*") if p.is_file())


def _manifest(d: Path, fn) -> None:
    _edit_json(d / "manifest.json", fn)


def _write_manifest(d: Path, data: bytes) -> None:
    (d / "manifest.json").write_bytes(data)


def _set(key, value):
    def fn(obj):
        obj[key] = value

    return fn


def _entry(key, value):
    def fn(m):
        m["shards"][SID][key] = value

    return fn


def _rename_shard_key(new):
    def fn(m):
        m["shards"] = {new: m["shards"][SID]}

    return fn


def _overwrite_values(d: Path, name: str) -> None:
    import zarr

    arr = zarr.open_group(str(_shard(d)), mode="r+")[name]
    arr[0] = np.asarray(arr[0]) + 1


def _corrupt_chunk(d: Path, name: str) -> None:
    chunk = _chunks(_shard(d) / name)[0]
    raw = bytearray(chunk.read_bytes())
    raw[len(raw) // 2 :] = b"\x00" * (len(raw) - len(raw) // 2)
    chunk.write_bytes(bytes(raw))


def _array_meta(d: Path, name: str, fn) -> None:
    _edit_json(_shard(d) / name / "zarr.json", fn)


def _truncate(meta):
    meta["shape"][0] -= 1


def _record(name, key, value):
    def fn(a):
        a["arrays"][name][key] = value

    return fn


SHARD_CASES = {
    # manifest.json
    "manifest missing": (lambda d: (d / "manifest.json").unlink(), "manifest.json: missing"),
    "manifest not JSON": (lambda d: _write_manifest(d, b"{not json"), "manifest.json: not a JSON manifest"),
    "manifest binary": (lambda d: _write_manifest(d, b"\x89PNG\x00\xff\xfe"), "manifest.json: not a JSON manifest"),
    "manifest empty": (lambda d: _write_manifest(d, b""), "manifest.json: not a JSON manifest"),
    "manifest a list": (lambda d: _write_manifest(d, b"[1, 2]"), "expected a JSON object, got list"),
    "format other": (lambda d: _manifest(d, _set("format", "x/9")), "field 'format'"),
    "shards an int": (lambda d: _manifest(d, _set("shards", 3)), "field 'shards': expected an object"),
    "shards a list": (lambda d: _manifest(d, _set("shards", [SID])), "field 'shards': expected an object"),
    "shard entry a string": (lambda d: _manifest(d, _set("shards", {SID: "x"})), f"field 'shards.{SID}'"),
    "shard count a string": (lambda d: _manifest(d, _entry("transitions", "7")), f"'shards.{SID}.transitions'"),
    "shard count negative": (lambda d: _manifest(d, _entry("rejected_lateral", -1)), "rejected_lateral"),
    "shard scene_dir a number": (lambda d: _manifest(d, _entry("scene_dir", 5)), f"'shards.{SID}.scene_dir'"),
    "shard key traversal": (lambda d: _manifest(d, _rename_shard_key("../../x")), "is not a safe name"),
    "shard key unknown": (lambda d: _manifest(d, _rename_shard_key("other")), "shards/other: shard missing"),
    "transitions a string": (lambda d: _manifest(d, _set("transitions", "many")), "field 'transitions'"),
    "transitions wrong sum": (lambda d: _manifest(d, _set("transitions", 1)), "differs from the sum"),
    "config missing": (lambda d: _manifest(d, lambda m: m.pop("config")), "field 'config'"),
    # the shard folder and its group
    "shard deleted": (lambda d: shutil.rmtree(_shard(d)), "shard missing"),
    "shard zarr.json damaged": (
        lambda d: (_shard(d) / "zarr.json").write_bytes(b"\x00garbage"),
        "not a readable zarr group",
    ),
    "no checksums (old data)": (lambda d: _attrs(d, lambda a: (a.pop("arrays"), a.pop("format"))), "regenerate"),
    "arrays attr not an object": (lambda d: _attrs(d, _set("arrays", [])), "field 'arrays'"),
    "shard format other": (lambda d: _attrs(d, _set("format", "zzz")), "field 'format'"),
    "shard of another scene": (lambda d: _attrs(d, _set("scene", "other")), "field 'scene'"),
    "shard counts damaged": (lambda d: _attrs(d, lambda a: a["counts"].update(states="3")), "counts.states"),
    "shard counts disagree": (
        lambda d: _attrs(d, lambda a: a["counts"].update(transitions=a["counts"]["transitions"] + 1)),
        "counts.transitions",
    ),
    "record missing": (lambda d: _attrs(d, lambda a: a["arrays"].pop("states/bev")), "arrays.states/bev"),
    "record damaged": (lambda d: _attrs(d, lambda a: a["arrays"].update({"states/ego": "x"})), "damaged checksum"),
    "record checksum edited": (
        lambda d: _attrs(d, _record("transitions/returns", "sha256", "0" * 64)),
        "field 'transitions/returns': checksum differs",
    ),
    "record shape edited": (
        lambda d: _attrs(d, _record("transitions/plan", "shape", [1, 6, 2])),
        "field 'transitions/plan': shape",
    ),
    "record dtype edited": (lambda d: _attrs(d, _record("states/ego", "dtype", "<f8")), "field 'states/ego': dtype"),
    "record huge shape": (
        lambda d: _attrs(d, _record("states/images", "shape", [10**9, 6, 480, 640, 3])),
        "byte limit",
    ),
    # the arrays
    "chunk deleted (returns)": (
        lambda d: _chunks(_shard(d) / "transitions" / "returns")[0].unlink(),
        "field 'transitions/returns': 1 of 1 chunk files are missing",
    ),
    "chunk deleted (images)": (
        lambda d: _chunks(_shard(d) / "states" / "images")[0].unlink(),
        "field 'states/images'",
    ),
    "chunk deleted, count unrecorded": (
        lambda d: (
            _attrs(d, lambda a: a["arrays"]["transitions/plan"].pop("chunks")),
            _chunks(_shard(d) / "transitions" / "plan")[0].unlink(),
        ),
        "field 'transitions/plan': checksum differs",
    ),
    "chunk corrupted": (lambda d: _corrupt_chunk(d, "transitions/rewards"), "field 'transitions/rewards'"),
    "values changed": (lambda d: _overwrite_values(d, "transitions/returns"), "checksum differs"),
    "array truncated": (
        lambda d: _array_meta(d, "transitions/returns", _truncate),
        "field 'transitions/returns': shape",
    ),
    "array reshaped": (
        lambda d: _array_meta(d, "transitions/mode", lambda m: m["shape"].reverse()),
        "field 'transitions/mode'",
    ),
    "array metadata deleted": (
        lambda d: (_shard(d) / "transitions" / "done" / "zarr.json").unlink(),
        "field 'transitions/done'",
    ),
}


def test_stats_never_writes_into_a_foreign_folder(cf, tmp_path):
    figs = tmp_path / "figs"
    figs.mkdir()
    (figs / "stats.txt").write_text("mine")
    code, out = _cli("counterfactual", "stats", cf / "data", "--out", figs)
    assert code == 2 and "refusing to write into it" in out, out
    assert sorted(p.name for p in figs.iterdir()) == ["stats.txt"]
    code, out = _cli("counterfactual", "stats", cf / "data", "--out", tmp_path / "new")
    assert code == 0, out
    code, out = _cli("counterfactual", "stats", cf / "data", "--out", tmp_path / "new")  # its own folder: again
    assert code == 0 and (tmp_path / "new" / "stats.png").is_file(), out


@pytest.mark.parametrize("case", list(SHARD_CASES))
def test_damaged_counterfactual_data(case, data, tmp_path):
    damage, fragment = SHARD_CASES[case]
    damage(data)
    code, out = _cli("counterfactual", "stats", data, "--out", tmp_path / "figs")
    assert code == 2 and out.startswith("error: ") and fragment in out, out
    with pytest.raises(FormatError) as err:  # the trainers' reader (load_counterfactual, TransitionDataset)
        load_shards(data)
    assert fragment in str(err.value)


def test_checksum_failures_name_the_shard_path_and_array(data):
    _chunks(_shard(data) / "transitions" / "returns")[0].unlink()
    with pytest.raises(FormatError) as err:
        load_shards(data)
    assert err.value.path == str(_shard(data)) and err.value.field == "transitions/returns"
    assert "zeros" in err.value.problem


def test_stats_paths_and_options(data, tmp_path):
    (tmp_path / "afile").write_text("x")
    for args, fragment in (
        ([tmp_path / "nothing"], "no such folder"),
        ([tmp_path / "afile"], "is a file"),
        ([data, "--out", tmp_path / "afile"], "--out"),
        ([data, "--fans", "-1"], "--fans"),
    ):
        code, out = _cli("counterfactual", "stats", *args)
        assert code == 2 and fragment in out, (args, out)


def test_trainers_refuse_damaged_data(data, tmp_path):
    """`mpa train value` reads through load_shards: a missing chunk is exit 2, not training on zeros."""
    _chunks(_shard(data) / "states" / "features")[0].unlink()
    code, out = _cli("train", "value", "--data", data, "--out", tmp_path / "q", "--epochs", "1", "--device", "cpu")
    assert code == 2 and "states/features" in out and "chunk" in out, out
    assert not (tmp_path / "q" / "model.safetensors").exists()


# --- provenance and names (item 9) -------------------------------------------------------------


def test_one_name_and_fans_of_scenes_that_are_not_bundled(cf, tmp_path):
    d = cf / "data"
    m = json.loads((d / "manifest.json").read_text())
    assert list(m["shards"]) == [SID] and (d / SHARDS / SID / "zarr.json").is_file()  # the id, not the folder
    assert m["shards"][SID]["scene_dir"] == str((cf / "scenes" / "folder_a").resolve())
    code, out = _cli("counterfactual", "stats", d, "--out", tmp_path / "figs")
    assert code == 0 and json.loads(out)["transitions"] == m["transitions"] > 0, out
    assert (tmp_path / "figs" / f"fan_{SID}.png").read_bytes()[:4] == b"\x89PNG"


def test_a_missing_scene_skips_its_fan_with_a_warning(data, tmp_path):
    _manifest(data, _entry("scene_dir", str(tmp_path / "gone")))
    _attrs(data, _set("scene_dir", str(tmp_path / "gone")))
    r = CliRunner().invoke(app, ["counterfactual", "stats", str(data), "--out", str(tmp_path / "figs")])
    assert r.exit_code == 0 and "warning: no fan for scene 'custom_lead'" in r.output and "gone" in r.output
    assert (tmp_path / "figs" / "stats.png").is_file() and not (tmp_path / "figs" / f"fan_{SID}.png").exists()


def test_fans_fall_back_to_the_bundled_scene_of_the_id(data, tmp_path):
    """A shard whose recorded scene folder is gone, of a bundled scene id: drawn from the bundle."""
    (data / SHARDS / SID).rename(data / SHARDS / "straight_lead")
    _edit_json(data / SHARDS / "straight_lead" / "zarr.json", lambda m: m["attributes"].update(scene="straight_lead"))

    def rekey(m):
        entry = m["shards"].pop(SID)
        m["shards"]["straight_lead"] = {**entry, "scene": "straight_lead", "scene_dir": str(tmp_path / "gone")}

    _manifest(data, rekey)
    code, out = _cli("counterfactual", "stats", data, "--out", tmp_path / "figs")
    assert code == 0 and "warning" not in out, out
    assert (tmp_path / "figs" / "fan_straight_lead.png").is_file()


def test_two_folders_with_one_id_are_refused(tmp_path):
    _scene_copy(tmp_path / "scenes", name="a")
    _scene_copy(tmp_path / "scenes", name="b")
    code, out = _cli("counterfactual", "generate", "--scenes", tmp_path / "scenes", "--out", tmp_path / "o", *GEN)
    assert code == 2 and "two scene folders" in out and "/a" in out and "/b" in out, out
    assert not (tmp_path / "o").exists()  # refused before the folder was made


def test_a_traversal_scene_id_never_addresses_a_path_outside_out(tmp_path):
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "keep.txt").write_text("mine")
    _scene_copy(tmp_path / "scenes", sid="../../victim")
    out_dir = tmp_path / "o" / "data"
    code, out = _cli("counterfactual", "generate", "--scenes", tmp_path / "scenes", "--out", out_dir, *GEN)
    assert code == 2 and "not a safe name" in out and "scene.json" in out, out
    assert (victim / "keep.txt").read_text() == "mine" and not out_dir.exists()
    with pytest.raises(InputError, match="safe name"):
        from mpa.counterfactual.shards import shard_path

        shard_path(tmp_path, "../x")


# --- generate: options, output folders, resume (items 1, 5, 8) ---------------------------------


def test_generate_bad_options(cf, tmp_path):
    scenes = cf / "scenes"
    (tmp_path / "afile").write_text("x")
    (tmp_path / "empty").mkdir()
    bad_json = tmp_path / "badscenes" / "s"
    bad_json.mkdir(parents=True)
    (bad_json / "scene.json").write_bytes(b"\xff\xfe not json")
    cases = [
        (["--frame-stride", "0"], "frame stride"),
        (["--frame-stride", "-3"], "frame stride"),
        (["--horizon", "0"], "horizon"),
        (["--horizon", "13"], "horizon"),
        (["--beams", "0"], "beams"),
        (["--beams", "100000"], "beams"),
        (["--depth", "-1"], "depth"),
        (["--depth", "1000"], "depth"),
        (["--seed", "-1"], "seed"),
        (["--scenes", tmp_path / "missing"], "no such folder"),
        (["--scenes", tmp_path / "afile"], "is a file"),
        (["--scenes", tmp_path / "empty"], "no built scenes"),
        (["--scenes", tmp_path / "badscenes"], "scene.json"),
        (["--out", tmp_path / "afile"], "is a file"),
        (["--out", tmp_path / "afile" / "sub"], "afile"),
        (["--split", "no-such-split"], "no built scenes in split"),
        (["--split", "demo", "--scenes", scenes], "exactly one of --split or --scenes"),
    ]
    for extra, fragment in cases:
        opts = {"--scenes": scenes, "--out": tmp_path / "o"}
        if "--split" in extra and "--scenes" not in extra:
            del opts["--scenes"]
        opts.update(zip(extra[::2], extra[1::2]))
        code, out = _cli("counterfactual", "generate", *[x for kv in opts.items() for x in kv])
        assert code == 2 and fragment in out, (extra, out)
        assert not (tmp_path / "o" / SHARDS).exists(), extra
    assert (tmp_path / "afile").read_text() == "x"


def test_generate_read_only_out(cf):
    """An existing folder nobody may write into, root included (/proc): refused before any work."""
    code, out = _cli("counterfactual", "generate", "--scenes", cf / "scenes", "--out", "/proc", *GEN)
    assert code == 2 and "not writable" in out, out


def test_generate_refuses_a_folder_of_foreign_files(cf, tmp_path):
    out_dir = tmp_path / "mine"
    out_dir.mkdir()
    (out_dir / "thesis.tex").write_text("years of work")
    code, out = _cli("counterfactual", "generate", "--scenes", cf / "scenes", "--out", out_dir, *GEN)
    assert code == 2 and "did not write" in out and "thesis.tex" in out, out
    assert (out_dir / "thesis.tex").read_text() == "years of work" and sorted(os.listdir(out_dir)) == ["thesis.tex"]


def test_generate_never_replaces_a_foreign_folder_at_a_shard_path(cf, data):
    # a legacy dataset folder (no marker, no settings): a user's folder where the shard goes
    for name in (".mpa-output.json", "settings.json"):
        (data / name).unlink()
    shutil.rmtree(_shard(data))
    _shard(data).mkdir()
    (_shard(data) / "notes.txt").write_text("mine")
    code, out = _cli("counterfactual", "generate", "--scenes", cf / "scenes", "--out", data, *GEN)
    assert code == 2 and "refusing to replace" in out, out
    assert (_shard(data) / "notes.txt").read_text() == "mine"


def test_generate_damaged_run_files(cf, data):
    scenes = cf / "scenes"
    for damage, fragment in (
        (lambda: (data / "settings.json").write_bytes(b"\x00\xff"), "settings.json: the run settings file is not JSON"),
        (lambda: (data / "settings.json").write_text("[]"), "settings.json: field 'settings'"),
        (lambda: (data / ".mpa-output.json").write_text("7"), ".mpa-output.json: field 'kind'"),
        (lambda: (shutil.rmtree(data / SHARDS), (data / SHARDS).write_text("x")), "expected the folder of shards"),
    ):
        saved = {p: p.read_bytes() for p in (data / "settings.json", data / ".mpa-output.json")}
        damage()
        code, out = _cli("counterfactual", "generate", "--scenes", scenes, "--out", data, *GEN)
        assert code == 2 and fragment in out, out
        for p, raw in saved.items():
            p.write_bytes(raw)


def test_resume_with_other_settings_is_refused(cf, data):
    before = {p: p.read_bytes() for p in data.rglob("*") if p.is_file()}
    for extra, named in (
        (["--horizon", "3"], "horizon: 2 in the folder, 3 now"),
        (["--beams", "2"], "beams: 1 in the folder, 2 now"),
        (["--depth", "1"], "depth: 0 in the folder, 1 now"),
        (["--frame-stride", "30"], "frame_stride: 40 in the folder, 30 now"),
        (["--seed", "1"], "seed: 0 in the folder, 1 now"),
        (["--base", "ad-mlp"], 'base: "route-follower" in the folder, "ad-mlp" now'),
    ):
        args = [*GEN]
        if extra[0] in args:
            i = args.index(extra[0])
            args[i + 1] = extra[1]
        else:
            args += extra
        code, out = _cli("counterfactual", "generate", "--scenes", cf / "scenes", "--out", data, *args)
        assert code == 2 and "other settings" in out and named in out, (extra, out)
    assert {p: p.read_bytes() for p in data.rglob("*") if p.is_file()} == before  # nothing touched
    code, out = _cli("counterfactual", "generate", "--scenes", cf / "scenes", "--out", data, *GEN)
    assert code == 0, out  # the same settings resume (the shard is skipped)
    assert (_shard(data) / "zarr.json").read_bytes() == before[_shard(data) / "zarr.json"]


def test_a_shard_of_other_settings_is_refused_when_skipping(cf, data):
    (data / "settings.json").unlink()  # e.g. a folder from before settings were stored
    code, out = _cli("counterfactual", "generate", "--scenes", cf / "scenes", "--out", data, "--horizon", "3")
    assert code == 2 and "shard was generated with other settings" in out and "horizon: 2" in out, out


def test_a_damaged_or_old_shard_is_rebuilt_on_resume(cf, data):
    ref = load_shards(cf / "data")
    _chunks(_shard(data) / "transitions" / "returns")[0].unlink()
    code, out = _cli("counterfactual", "generate", "--scenes", cf / "scenes", "--out", data, *GEN)
    assert code == 0 and "rebuilding a damaged shard" in out, out
    again = load_shards(data)
    for k in ref:
        np.testing.assert_array_equal(ref[k], again[k], err_msg=k)
    _attrs(data, lambda a: (a.pop("arrays"), a.pop("format")))  # as written before checksums
    code, out = _cli("counterfactual", "generate", "--scenes", cf / "scenes", "--out", data, *GEN)
    assert code == 0, out
    assert load_shards(data)["returns"].shape == ref["returns"].shape


def test_generate_config_validation():
    for kw in (
        {"frame_stride": 0},
        {"beams": 0},
        {"depth": -2},
        {"seed": -1},
        {"gamma": float("nan")},
        {"image_hw": (0, 84)},
        {"image_hw": (10**6, 84)},
        {"weights": (1, 1, 1)},
        {"weights": (1, 1, 1, float("inf"))},
        {"lateral_limit": 0.0},
        {"base": ""},
        {"horizon": 2.5},
    ):
        with pytest.raises(InputError):
            GenerateConfig(**kw)


def test_library_resume_names_the_differing_setting(cf, data):
    cfg = GenerateConfig(horizon=2, beams=1, frame_stride=40)
    with pytest.raises(InputError, match=r"gamma: 0.9 in the folder, 0.5 now"):
        generate([cf / "scenes" / "folder_a"], data, replace(cfg, gamma=0.5), make_agent=make_agent)


# --- checksums helper ----------------------------------------------------------------------------


def test_checksums_records_and_verification(tmp_path):
    import zarr

    a = np.arange(24, dtype=np.float32).reshape(6, 4)
    rec = checksums.describe(a)
    assert rec["shape"] == [6, 4] and rec["dtype"] == "<f4" and len(rec["sha256"]) == 64
    assert checksums.describe(np.asfortranarray(a))["sha256"] == rec["sha256"]  # C-order bytes
    stream = checksums.StreamDigest()
    stream.update(a[:2])
    stream.update(a[2:])
    assert stream.record() == rec
    checksums.verify(a, rec, "x", "a")
    for bad, msg in ((a[:5], "shape"), (a.astype(np.float64), "dtype"), (a + 1, "checksum")):
        with pytest.raises(FormatError, match=msg):
            checksums.verify(bad, rec, "x", "a")
    with pytest.raises(FormatError, match="damaged checksum record"):
        checksums.check_record({"shape": [1]}, "x", "a")
    with pytest.raises(FormatError, match="dtype"):
        checksums.check_record({**rec, "dtype": "object"}, "x", "a")
    g = zarr.open_group(str(tmp_path / "g"), mode="w")
    zeros = np.zeros((10, 3), np.int16)  # all fill value: still one file per chunk
    rz = checksums.write_zarr_array(g, "z", zeros, 4)
    rb = checksums.write_zarr_array(g, "b", np.array([True, False, True]), 2)
    assert rz["chunks"] == 3 and len(list((tmp_path / "g" / "z" / "c").rglob("0"))) >= 3
    np.testing.assert_array_equal(checksums.read_zarr_array(g, "z", rz, tmp_path / "g"), zeros)
    assert checksums.read_zarr_array(g, "b", rb, "g").tolist() == [True, False, True]
    (tmp_path / "g" / "z" / "c" / "1" / "0").unlink()
    with pytest.raises(FormatError, match="1 of 3 chunk files are missing"):
        checksums.read_zarr_array(zarr.open_group(str(tmp_path / "g"), mode="r"), "z", rz, tmp_path / "g")
    empty = checksums.write_zarr_array(g, "e", np.zeros((0, 4), np.float32), 8)
    assert checksums.read_zarr_array(g, "e", empty, "g").shape == (0, 4)


# --- the expert dataset -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def expert(tmp_path_factory):
    root = tmp_path_factory.mktemp("expert")
    build_dataset([resolve_scene("straight_lead")], root / "train.zarr", (24, 42), stride=10)
    return root / "train.zarr"


@pytest.fixture
def ds(expert, tmp_path) -> Path:
    dst = tmp_path / "train.zarr"
    shutil.copytree(expert, dst)
    return dst


def _ds_attrs(d: Path, fn) -> None:
    _edit_json(d / "zarr.json", lambda m: fn(m["attributes"]))


def _ds_change(d: Path, name: str) -> None:
    import zarr

    arr = zarr.open_group(str(d), mode="r+")[name]
    arr[0] = np.asarray(arr[0]) + 1


def _ds_consistent_scene_index(d: Path) -> None:
    """Scene indices out of range, with a matching checksum record (a consistent edit)."""
    import zarr

    g = zarr.open_group(str(d), mode="r+")
    bad = np.asarray(g["scene"][:]) + 5
    g["scene"][:] = bad
    _ds_attrs(d, lambda a: a["arrays"].update(scene={**a["arrays"]["scene"], **checksums.describe(bad)}))


DATASET_CASES = {
    "missing": (lambda d: shutil.rmtree(d), "dataset not found"),
    "not zarr": (lambda d: (shutil.rmtree(d), d.mkdir()), "no zarr.json"),
    "zarr.json damaged": (lambda d: (d / "zarr.json").write_bytes(b"\x00\x01"), "not a zarr dataset"),
    "format other": (lambda d: _ds_attrs(d, _set("format", "x")), "field 'format'"),
    "no checksums (old data)": (lambda d: _ds_attrs(d, lambda a: a.pop("arrays")), "mpa dataset build"),
    "record missing": (lambda d: _ds_attrs(d, lambda a: a["arrays"].pop("ego")), "arrays.ego"),
    "record checksum edited": (
        lambda d: _ds_attrs(d, lambda a: a["arrays"]["target"].update(sha256="f" * 64)),
        "field 'target': checksum differs",
    ),
    "image_hw a string": (lambda d: _ds_attrs(d, _set("image_hw", "48x84")), "field 'image_hw'"),
    "samples a string": (lambda d: _ds_attrs(d, _set("samples", "9")), "field 'samples'"),
    "samples wrong": (lambda d: _ds_attrs(d, _set("samples", 3)), "expected shape"),
    "scenes not a list": (lambda d: _ds_attrs(d, _set("scenes", 4)), "field 'scenes'"),
    "chunk deleted": (
        lambda d: _chunks(d / "images")[0].unlink(),
        "field 'images': 1 of 1 chunk files are missing",
    ),
    "chunk corrupted": (lambda d: _chunks(d / "ego")[0].write_bytes(b"\x00" * 16), "field 'ego'"),
    "values changed": (lambda d: _ds_change(d, "lanes"), "field 'lanes': checksum differs"),
    "array truncated": (lambda d: _edit_json(d / "bev" / "zarr.json", _truncate), "field 'bev': shape"),
    "array deleted": (lambda d: shutil.rmtree(d / "frame"), "field 'frame'"),
    "scene index out of range": (_ds_consistent_scene_index, "scene indices"),
}


@pytest.mark.parametrize("case", list(DATASET_CASES))
def test_damaged_expert_dataset(case, ds):
    damage, fragment = DATASET_CASES[case]
    damage(ds)
    with pytest.raises(FormatError) as err:
        load_dataset(ds)
    assert fragment in str(err.value) and str(ds) in str(err.value)


def test_train_base_refuses_a_damaged_dataset(ds, tmp_path):
    _chunks(ds / "target")[0].unlink()
    code, out = _cli("train", "base", "ad-mlp", "--data", ds.parent, "--out", tmp_path / "p", "--epochs", "1")
    assert code == 2 and "target" in out and "chunk" in out, out


def test_dataset_build_options_and_folders(tmp_path, monkeypatch):
    from mpa.scene import catalog

    # the catalog of a fresh clone (the suite listed, not built), whether or not this checkout built it
    fresh = tmp_path / "fresh_scenes"
    fresh.mkdir()
    shutil.copy(catalog.REPO_SCENES / "manifest.json", fresh / "manifest.json")
    (fresh / "demo").symlink_to(catalog.REPO_SCENES / "demo")
    monkeypatch.setattr(catalog, "REPO_SCENES", fresh)
    (tmp_path / "afile").write_text("x")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    legacy = tmp_path / "legacy"
    (legacy / "train.zarr").mkdir(parents=True)
    (legacy / "train.zarr" / "photo.jpg").write_text("mine")  # a foreign folder where the dataset goes
    ok = ["--split", "demo", "--holdout", "1", "--stride", "30", "--image-hw", "24,42"]
    cases = [
        (["--image-hw", "a,b"], "--image-hw"),
        (["--image-hw", "48"], "--image-hw"),
        (["--image-hw", "0,84"], "--image-hw"),
        (["--image-hw", "100000,100000"], "--image-hw"),
        (["--stride", "0"], "--stride"),
        (["--stride", "-2"], "--stride"),
        (["--split", "no-such-split"], "no scenes in split"),
        (["--split", "train"], "not built"),
        (["--holdout", "2"], "--holdout 2 leaves no training scenes"),
        (["--holdout", "-1"], "--holdout"),
        (["--out", tmp_path / "afile"], "is a file"),
        (["--out", mine], "did not write"),
        (["--out", legacy], "not an expert dataset"),
    ]
    for extra, fragment in cases:
        args = list(ok)
        for i in range(0, len(extra), 2):
            if extra[i] in args:
                args[args.index(extra[i]) + 1] = extra[i + 1]
            else:
                args += extra[i : i + 2]
        if "--out" not in args:
            args += ["--out", tmp_path / "o"]
        code, out = _cli("dataset", "build", *args)
        assert code == 2 and fragment in out, (extra, out)
    assert (mine / "notes.txt").read_text() == "mine" and sorted(os.listdir(mine)) == ["notes.txt"]
    assert (legacy / "train.zarr" / "photo.jpg").read_text() == "mine"
    assert not (tmp_path / "o" / "train.zarr").exists()


def test_dataset_build_writes_verified_datasets_and_replaces_only_its_own(tmp_path):
    ok = ["dataset", "build", "--split", "demo", "--holdout", "1", "--stride", "30", "--image-hw", "24,42"]
    code, out = _cli(*ok, "--out", tmp_path / "d")
    assert code == 0, out
    first = load_dataset(tmp_path / "d" / "train.zarr")
    assert first["attrs"]["arrays"]["images"]["shape"] == list(first["images"].shape)
    assert load_dataset(tmp_path / "d" / "val.zarr")["attrs"]["scenes"] == ["intersection_left"]
    code, out = _cli(*ok, "--out", tmp_path / "d")  # a rebuild replaces its own datasets
    assert code == 0, out
    np.testing.assert_array_equal(load_dataset(tmp_path / "d" / "train.zarr")["images"], first["images"])
    (tmp_path / "d" / "train.zarr" / "extra.txt").write_text("mine")  # a foreign file inside
    code, out = _cli(*ok, "--out", tmp_path / "d")
    assert code == 2 and "extra.txt" in out, out
    assert (tmp_path / "d" / "train.zarr" / "extra.txt").read_text() == "mine"
