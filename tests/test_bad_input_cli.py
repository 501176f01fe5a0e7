"""Bad input at the command line: foreign output folders survive, names never become paths outside
the output, resumes with other settings are refused, and every bad value is `error: ...` with exit
code 2 (no traceback), also when the error happens in a worker process."""

import json
import shutil
from pathlib import Path

import pytest

from mpa.scene.builders import BUILDERS
from mpa.scene.io import save_scene
from mpa.storage.outputs import MARKER
from tests.conftest import DATA, assert_refused
from tests.conftest import run_cli as run

COMMONROAD = DATA / "commonroad" / "ZAM_Tutorial-1_2_T-1.xml"


@pytest.fixture
def scene_dir(tmp_path):
    """A small valid scene folder, made in code."""
    return save_scene(BUILDERS["straight_lead"](steps=30), tmp_path / "scenes" / "straight_lead")


def _foreign(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    note = folder / "my-notes.txt"
    note.write_text("a user's file")
    return note


# every writing command against an existing folder that holds a user's file
WRITERS = {
    "import-commonroad": lambda d, scene: ("scenes", "import-commonroad", COMMONROAD, "--out", d),
    "sim run": lambda d, scene: ("sim", "run", "--scene", scene, "--max-steps", 2, "--out", d),
    "eval": lambda d, scene: (
        "eval",
        "--agents",
        "route-follower",
        "--scenes",
        scene.parent,
        "--seeds",
        0,
        "--max-steps",
        2,
        "--out",
        d,
    ),
    "scenes build": lambda d, scene: ("scenes", "build", "--count", 1, "--workers", 1, "--out", d),
    "scenes figures": lambda d, scene: ("scenes", "figures", scene, "--out", d),
    "benchmark": lambda d, scene: ("benchmark", "--quick", "--out", d),
    "study": lambda d, scene: ("study", "samples", "--quick", "--out", d),
    "train value": lambda d, scene: ("train", "value", "--data", d.parent / "nodata", "--out", d),
    "train adapter": lambda d, scene: ("train", "adapter", "ltf", "--data", d.parent / "nodata", "--out", d),
    "train baseline": lambda d, scene: ("train", "baseline", "bc-safe", "--data", d.parent / "nodata", "--out", d),
    "train base": lambda d, scene: ("train", "base", "ad-mlp", "--data", d.parent / "nodata", "--out", d),
}


@pytest.mark.parametrize("command", sorted(WRITERS))
def test_writing_commands_refuse_a_foreign_folder_and_keep_its_files(command, tmp_path, scene_dir):
    target = tmp_path / "users-folder"
    note = _foreign(target)
    before = sorted(p.name for p in target.iterdir())
    result = run(*WRITERS[command](target, scene_dir))
    assert_refused(result, str(target))
    assert note.read_text() == "a user's file"
    assert sorted(p.name for p in target.iterdir()) == before  # nothing added, nothing removed


def test_import_commonroad_into_the_working_folder_deletes_nothing(tmp_path, monkeypatch):
    note = _foreign(tmp_path)
    monkeypatch.chdir(tmp_path)
    assert_refused(run("scenes", "import-commonroad", COMMONROAD, "--out", "."), "refusing")
    assert note.is_file() and sorted(p.name for p in tmp_path.iterdir()) == ["my-notes.txt"]


def test_import_commonroad_replaces_only_its_own_scene_folder(tmp_path):
    out = tmp_path / "zam"
    first = run("scenes", "import-commonroad", COMMONROAD, "--out", out)
    assert first.exit_code == 0, first.output
    assert run("scenes", "import-commonroad", COMMONROAD, "--out", out).exit_code == 0  # ours: replaced
    extra = out / "my-notes.txt"
    extra.write_text("keep me")  # a scene folder of ours that now also holds a user's file
    assert_refused(run("scenes", "import-commonroad", COMMONROAD, "--out", out), "my-notes.txt")
    assert extra.read_text() == "keep me" and (out / "scene.json").is_file()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]  # no temp folder left


def test_record_export_never_overwrites_a_file_that_is_not_a_recording(tmp_path, scene_dir):
    ep = tmp_path / "ep"
    assert run("sim", "run", "--scene", scene_dir, "--max-steps", 2, "--out", ep).exit_code == 0
    victim = tmp_path / "report.rrd"
    victim.write_text("not a rerun file")
    assert_refused(run("record", ep, "--rrd", victim, "--no-cameras"), "not a rerun recording")
    assert victim.read_text() == "not a rerun file"


def test_sim_run_reuses_its_own_output_folder(tmp_path, scene_dir):
    out = tmp_path / "ep"
    for _ in range(2):
        result = run("sim", "run", "--scene", scene_dir, "--max-steps", 2, "--out", out)
        assert result.exit_code == 0, result.output
    assert json.loads((out / MARKER).read_text())["kind"] == "mpa sim run"
    # another command does not take it over
    assert_refused(run("scenes", "figures", scene_dir, "--out", out), "output of `mpa sim run`")


def _scene_with_id(tmp_path, scene_dir, new_id, name="evil"):
    folder = tmp_path / "bad-scenes" / name
    shutil.copytree(scene_dir, folder)
    meta = json.loads((folder / "scene.json").read_text())
    meta["id"] = new_id
    (folder / "scene.json").write_text(json.dumps(meta))
    return folder


@pytest.mark.parametrize("bad_id", ["../../x", "a/b", "..", "", ".hidden", "x" * 200, "a\nb", "/abs"])
def test_scene_ids_that_would_address_paths_are_refused(tmp_path, scene_dir, bad_id):
    folder = _scene_with_id(tmp_path, scene_dir, bad_id)
    out = tmp_path / "results"
    assert_refused(run("sim", "run", "--scene", folder, "--max-steps", 2, "--out", tmp_path / "ep"), "scene id")
    result = run("eval", "--agents", "route-follower", "--scenes", folder.parent, "--seeds", 0, "--out", out)
    assert_refused(result, "scene.json", "'id'", "not a safe name")
    assert not (tmp_path.parent / "x").exists() and not (tmp_path / "x").exists()


@pytest.mark.parametrize("agent", ["mpa:../../x", "oracle:../x", "mpa:ltf+value=../x", "a/b", "route-follower/.."])
def test_agent_names_that_would_address_paths_are_refused(tmp_path, scene_dir, agent):
    out = tmp_path / "results"
    result = run("eval", "--agents", agent, "--scenes", scene_dir.parent, "--seeds", 0, "--out", out)
    assert_refused(result, "not a safe name")
    assert not out.exists()


def test_scene_folders_with_the_same_id_are_refused(tmp_path, scene_dir):
    _scene_with_id(tmp_path, scene_dir, "straight_lead", "one")
    _scene_with_id(tmp_path, scene_dir, "straight_lead", "two")
    result = run("eval", "--agents", "route-follower", "--scenes", tmp_path / "bad-scenes", "--out", tmp_path / "r")
    assert_refused(result, "same scene id")


def test_eval_resume_with_other_settings_is_refused(tmp_path, scene_dir):
    out = tmp_path / "results"
    base = ("eval", "--agents", "route-follower", "--scenes", scene_dir.parent, "--seeds", 0, "--out", out)
    assert run(*base, "--max-steps", 3).exit_code == 0
    assert run(*base, "--max-steps", 3).exit_code == 0  # the same settings resume
    assert_refused(run(*base, "--max-steps", 4), "other settings", "max_steps: 3 in the folder, 4 now")
    models = tmp_path / "models"
    models.mkdir()
    assert_refused(run(*base, "--max-steps", 3, "--models", models), "other settings", "models")
    # and an episode stored under other settings is never reused under the new label
    settings = out / "settings.json"
    settings.unlink()
    assert_refused(run(*base, "--max-steps", 4), "max_steps")


@pytest.mark.slow
def test_a_worker_error_reaches_the_user_intact(tmp_path, scene_dir):
    """The worker (spawned process) raises FormatError; the user sees its file and field."""
    good = scene_dir.parent
    bad = good / "broken"
    shutil.copytree(scene_dir, bad)
    meta = json.loads((bad / "scene.json").read_text())
    meta["id"], meta["dt"] = "broken", "fast"
    (bad / "scene.json").write_text(json.dumps(meta))
    result = run(
        "eval",
        "--agents",
        "route-follower",
        "--scenes",
        good,
        "--seeds",
        0,
        "--max-steps",
        2,
        "--workers",
        2,
        "--out",
        tmp_path / "r",
    )
    assert_refused(result, "broken/scene.json", "field 'dt'")
    assert "pickl" not in result.output


# bad values at the command line: (arguments, message fragment); SCENE / OUT are filled in
BAD_OPTIONS = [
    (("sim", "run", "--seed", -1), "--seed"),
    (("sim", "run", "--max-steps", 0), "--max-steps"),
    (("sim", "run", "--weights", "1,nan,1,1"), "--weights"),
    (("sim", "run", "--weights", "1,1,1"), "--weights"),
    (("sim", "run", "--weights", "a,b,c,d"), "--weights"),
    (("sim", "run", "--select", "best"), "--select"),
    (("sim", "run", "--agent", "mpa:ltf+guide=nan"), "guidance"),
    (("sim", "run", "--agent", "mpa:ltf+steps=0"), "denoising steps"),
    (("sim", "run", "--agent", "mpa:ltf+k=100000000"), "samples k"),
    (("sim", "run", "--agent", "mpa:ltf+k=1e8"), "unknown MPA option"),
    (("sim", "run", "--agent", "mpa:ltf+margin=-1"), "margin"),
    (("sim", "run", "--agent", "no-such-agent"), "unknown agent"),
    (("sim", "run", "--scene", "no_such_scene"), "no_such_scene"),
    (("eval", "--agents", "route-follower", "--scenes", "MISSING"), "not found"),
    (("eval", "--agents", "route-follower", "--scenes", "AFILE"), "a file"),
    (("eval", "--agents", "route-follower", "--splits", "nope"), "unknown split"),
    (("eval", "--agents", "route-follower", "--scenes", "SCENES", "--workers", 0), "--workers"),
    (("eval", "--agents", "route-follower", "--scenes", "SCENES", "--seeds", -3), "--seeds"),
    (("eval", "--agents", "route-follower", "--scenes", "SCENES", "--out", "AFILE"), "is a file"),
    (("eval", "--agents", "route-follower", "--scenes", "SCENES", "--out", "UNDERFILE"), "cannot create"),
    (("eval", "--agents", "route-follower", "--scenes", "SCENES", "--out", "/proc/mpa-out"), "cannot create"),
    (("sim", "run", "--out", "AFILE", "--max-steps", 2), "is a file"),
    (("sim", "run", "--out", "/proc", "--max-steps", 2), "not writable"),
    (("scenes", "build", "--count", 0), "--count"),
    (("scenes", "build", "--count", 1, "--town", "C", "--out", "OUT"), "--town"),
    (("scenes", "import-commonroad", COMMONROAD, "--out", "OUT", "--town", "Z"), "--town"),
    (("scenes", "figures", "SCENE", "--height", 0, "--out", "OUT"), "--height"),
    (("train", "value", "--data", "MISSING", "--lr", "nan", "--out", "OUT"), "--lr"),
    (("train", "value", "--data", "MISSING", "--collision-weight", "-1", "--out", "OUT"), "--collision-weight"),
    (("train", "adapter", "ltf", "--data", "MISSING", "--modes", 0, "--out", "OUT"), "--modes"),
    (("train", "adapter", "/", "--data", "MISSING", "--out", "OUT"), "not a safe name"),
    (("train", "base", "ad-mlp", "--epochs", 0, "--out", "OUT"), "--epochs"),
    (("viz", "--port", 0), "--port"),
]


@pytest.mark.parametrize("args,fragment", BAD_OPTIONS, ids=[" ".join(map(str, a[:4])) for a, _ in BAD_OPTIONS])
def test_bad_options_are_clear_errors(tmp_path, scene_dir, args, fragment):
    afile = tmp_path / "a-file.txt"
    afile.write_text("x")
    fill = {
        "SCENE": scene_dir,
        "SCENES": scene_dir.parent,
        "OUT": tmp_path / "out",
        "MISSING": tmp_path / "missing",
        "AFILE": afile,
        "UNDERFILE": afile / "sub",
    }
    args = [fill.get(a, a) if isinstance(a, str) else a for a in args]
    if args[:2] == ["sim", "run"] and "--scene" not in args:
        args += ["--scene", scene_dir]
    if args[:2] == ["sim", "run"] and "--out" not in args:
        args += ["--out", tmp_path / "ep"]
    assert_refused(run(*args), fragment)
    assert afile.read_text() == "x"
