"""Bad input to the file readers: model checkpoints, CommonRoad scenarios, our episode records and
the scene manifest. Every damaged file is made in code from a valid one (a shipped checkpoint, a
real CommonRoad scenario, a real 5-step record, a manifest) and must give a FormatError naming the
file and field, and `error: ...` with exit code 2 and no traceback through the command reading it.
"""

import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from mpa.errors import FormatError, InputError
from tests.conftest import DATA, REPO, assert_refused
from tests.conftest import run_cli as run

CR = DATA / "commonroad" / "ZAM_Tutorial-1_2_T-1.xml"
POLICIES = REPO / "assets" / "policies"
METHOD = REPO / "assets" / "mpa"


def _set(obj: dict, dotted: str, value) -> None:
    """Set (or, with value ``DELETE``, remove) a dotted key of a nested JSON object."""
    *parents, last = dotted.split(".")
    for p in parents:
        obj = obj[p]
    if value is DELETE:
        del obj[last]
    else:
        obj[last] = value


DELETE = object()


# ===================================================================== checkpoints
# the kinds and where their shipped checkpoints are; the field prefix inside config.json
CKPTS = {
    "policy": (POLICIES / "ad-mlp", "config."),
    "adapter": (METHOD / "adapter-ad-mlp", "config."),
    "value": (METHOD / "value", "config."),
    "diffusion-planner": (POLICIES / "diffusion", "config."),
}


def _copy_ckpt(kind: str, dest: Path) -> Path:
    src, _ = CKPTS[kind]
    dest.mkdir(parents=True)
    for name in ("config.json", "model.safetensors"):
        shutil.copy(src / name, dest / name)
    return dest


def _load(kind: str, folder: Path):
    if kind == "policy":
        from mpa.policies.models import load_policy

        return load_policy(folder, device="cpu")
    from mpa.method.checkpoint import load_model

    return load_model(folder, kind, device="cpu")


def _edit_config(folder: Path, dotted: str, value) -> None:
    p = folder / "config.json"
    meta = json.loads(p.read_text())
    _set(meta, dotted, value)
    p.write_text(json.dumps(meta))  # NaN / Infinity written as JSON's extension, as Python reads it


# (kind, dotted field (without the config. prefix), value, message fragment)
FIELD_CASES = [
    # the base policy's config
    ("policy", "width", "64", "must be an integer"),
    ("policy", "latent_dim", 1e7, "must be an integer in [1, 4096]"),
    ("policy", "latent_dim", 10_000_000, "must be an integer in [1, 4096]"),
    ("policy", "latent_dim", 0, "must be an integer in [1, 4096]"),
    ("policy", "latent_dim", -5, "must be an integer"),
    ("policy", "latent_dim", 128.0, "must be an integer"),
    ("policy", "latent_dim", True, "must be an integer"),
    ("policy", "latent_dim", None, "must be an integer"),
    ("policy", "width", 66, "multiple of 4"),
    ("policy", "width", 100_000, "must be an integer in [4, 1024]"),
    ("policy", "cameras", 1000, "must be an integer in [1, 16]"),
    ("policy", "image_hw", [48], "list of 2 integers"),
    ("policy", "image_hw", [48, 1e9], "image_hw[1]"),
    ("policy", "image_hw", "48x84", "list of 2 integers"),
    ("policy", "bev_size", 33, "multiple of 8"),
    ("policy", "bev_size", 4096, "must be an integer in [8, 128]"),
    ("policy", "queries", 1e6, "must be an integer"),
    ("policy", "name", "mlp", "unknown policy 'mlp'"),
    ("policy", "name", 3, "unknown policy 3"),
    ("policy", "name", DELETE, "missing"),
    ("policy", "queries", DELETE, "missing"),
    ("policy", "bogus", 1, "unknown config field"),
    ("policy", "ego_dim", 30, "the features have 29"),
    ("policy", "horizon", 8, "the features have 6"),
    # the adapter (nested diffusion config)
    ("adapter", "cond_dim", 1e7, "must be an integer in [1, 4096]"),
    ("adapter", "cond_dim", "128", "must be an integer"),
    ("adapter", "latent_dim", DELETE, "missing"),
    ("adapter", "base", "foo", "must be one of"),
    ("adapter", "diffusion", "ddim", "must be a JSON object"),
    ("adapter", "diffusion.modes", 1000, "must be an integer in [1, 64]"),
    ("adapter", "diffusion.modes", 0, "must be an integer in [1, 64]"),
    ("adapter", "diffusion.scheduler", "euler", "unknown scheduler 'euler'"),
    ("adapter", "diffusion.beta_schedule", "cosine", "must be one of"),
    ("adapter", "diffusion.widths", [48], "list of 2 integers"),
    ("adapter", "diffusion.widths", [48, 1e6], "widths[1]"),
    ("adapter", "diffusion.widths", [12, 96], "multiple of 8"),
    ("adapter", "diffusion.train_steps", 1e9, "must be an integer"),
    ("adapter", "diffusion.inference_steps", 1000, "must be an integer in [1, 100]"),
    ("adapter", "diffusion.relax", math.nan, "finite number"),
    ("adapter", "diffusion.relax", "0.1", "finite number"),
    ("adapter", "diffusion.horizon", 7, "must equal horizon"),
    ("adapter", "diffusion.extra", 1, "unknown config field"),
    # the Q model
    ("value", "hidden", 1e7, "must be an integer in [4, 1024]"),
    ("value", "hidden", 130, "multiple of 4"),
    ("value", "token_dim", -64, "must be an integer"),
    ("value", "bev_res", 0, "finite number in (0.0, 100.0]"),
    ("value", "bev_res", "1.5", "finite number"),
    ("value", "bev_res", 10**400, "finite number"),
    ("value", "lookup_offsets", [], "list of 1 to 16 numbers"),
    ("value", "lookup_offsets", [math.inf], "lookup_offsets[0]"),
    ("value", "encoder", "vad", "must be one of 'ltf'"),
    ("value", "image_hw", [48, 84, 3], "list of 2 integers"),
    ("value", "bev_grid", 1e5, "must be an integer"),
    # the diffusion planner baseline
    ("diffusion-planner", "seed", -1, "must be an integer in [0, 4294967295]"),
    ("diffusion-planner", "width", 1e7, "must be an integer"),
    ("diffusion-planner", "cameras", 0, "must be an integer in [1, 16]"),
    ("diffusion-planner", "diffusion.modes", 0, "must be an integer in [1, 64]"),
    ("diffusion-planner", "diffusion.inference_steps", 0, "must be an integer"),
]


@pytest.mark.parametrize(
    "kind, field, value, fragment", FIELD_CASES, ids=[f"{c[0]}-{c[1]}-{c[2]!r}"[:60] for c in FIELD_CASES]
)
def test_checkpoint_config_fields(tmp_path, kind, field, value, fragment):
    folder = _copy_ckpt(kind, tmp_path / "ckpt")
    prefix = CKPTS[kind][1]
    _edit_config(folder, prefix + field, value)
    with pytest.raises(FormatError) as err:
        _load(kind, folder)
    assert err.value.path.endswith("config.json")
    assert err.value.field is not None and err.value.field.startswith(prefix + field), err.value.field
    assert fragment in str(err.value), str(err.value)


def _truncate(p: Path) -> None:
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


def _nan_weights(p: Path) -> None:
    state = load_file(str(p))
    k = sorted(k for k, v in state.items() if v.dtype.kind == "f" and v.size)[0]
    state[k] = state[k].copy()
    state[k].flat[0] = np.nan
    save_file(state, str(p))


def _other_weights(kind: str):
    other = {"policy": METHOD / "value", "adapter": POLICIES / "ad-mlp"}.get(kind, POLICIES / "ad-mlp")

    def damage(p: Path) -> None:
        shutil.copy(other / "model.safetensors", p)

    return damage


def _wrong_shape(p: Path) -> None:
    state = load_file(str(p))
    k = sorted(k for k, v in state.items() if v.ndim == 2)[0]
    state[k] = np.zeros((state[k].shape[0] + 1, state[k].shape[1]), state[k].dtype)
    save_file(state, str(p))


# (name, file damaged, damage(path), fragment)
FILE_CASES = [
    ("config not JSON", "config.json", lambda p: p.write_text("{'kind': "), "not JSON"),
    ("config binary", "config.json", lambda p: p.write_bytes(b"\x89PNG\x00\xff\xfe"), "not JSON"),
    ("config empty", "config.json", lambda p: p.write_text(""), "not JSON"),
    ("config a list", "config.json", lambda p: p.write_text("[1, 2]"), "expected a JSON object, got list"),
    ("config a string", "config.json", lambda p: p.write_text('"ltf"'), "expected a JSON object, got str"),
    ("config deeply nested", "config.json", lambda p: p.write_text("[" * 100_000 + "]" * 100_000), "not JSON"),
    ("config a 5000-digit number", "config.json", lambda p: p.write_text('{"kind": ' + "1" * 5000 + "}"), "not JSON"),
    ("config missing", "config.json", lambda p: p.unlink(), "missing file"),
    ("weights missing", "model.safetensors", lambda p: p.unlink(), "missing file"),
    ("weights truncated", "model.safetensors", _truncate, "cannot read safetensors"),
    ("weights empty", "model.safetensors", lambda p: p.write_bytes(b""), "cannot read safetensors"),
    ("weights not safetensors", "model.safetensors", lambda p: p.write_text("hello"), "cannot read safetensors"),
    ("weights with NaN", "model.safetensors", _nan_weights, "NaN or infinite"),
    ("weights of a wrong shape", "model.safetensors", _wrong_shape, "does not match the config"),
]


@pytest.mark.parametrize("kind", list(CKPTS))
@pytest.mark.parametrize("name, target, damage, fragment", FILE_CASES, ids=[c[0] for c in FILE_CASES])
def test_checkpoint_files(tmp_path, kind, name, target, damage, fragment):
    folder = _copy_ckpt(kind, tmp_path / "ckpt")
    damage(folder / target)
    with pytest.raises(FormatError) as err:
        _load(kind, folder)
    assert err.value.path.endswith(target), str(err.value)
    assert fragment in str(err.value), str(err.value)


@pytest.mark.parametrize("kind", list(CKPTS))
def test_checkpoint_weights_of_another_model(tmp_path, kind):
    folder = _copy_ckpt(kind, tmp_path / "ckpt")
    _other_weights(kind)(folder / "model.safetensors")
    with pytest.raises(FormatError, match="model.safetensors"):
        _load(kind, folder)


def test_checkpoint_kind_and_config_key(tmp_path):
    folder = _copy_ckpt("adapter", tmp_path / "a")
    from mpa.method.checkpoint import load_model

    with pytest.raises(FormatError, match="expected 'value'"):
        load_model(folder, "value")
    _edit_config(folder, "config", DELETE)
    with pytest.raises(FormatError, match="field 'config': missing"):
        load_model(folder, "adapter")
    _edit_config(folder, "config", [1, 2])
    with pytest.raises(FormatError, match="field 'config': must be a JSON object"):
        load_model(folder, "adapter")


def test_every_shipped_checkpoint_still_loads():
    from mpa.method.checkpoint import load_model
    from mpa.policies.models import load_policy

    for name in ("ad-mlp", "ltf", "vad", "ad-mlp-cf", "bc-safe"):
        load_policy(POLICIES / name, device="cpu")
    load_model(POLICIES / "diffusion", "diffusion-planner", device="cpu")
    for name in ("adapter-ad-mlp", "adapter-ltf", "adapter-vad"):
        load_model(METHOD / name, "adapter", device="cpu")
    for name in ("value", "value-e1", "value-e2"):
        load_model(METHOD / name, "value", device="cpu")


def test_config_bounds_apply_in_code_too():
    """The same validation guards configs built in code (CLI options): an InputError naming the field."""
    from mpa.method.adapter import AdapterConfig
    from mpa.method.diffusion import DiffusionConfig
    from mpa.method.qmodel import QConfig
    from mpa.policies.models import make_policy

    with pytest.raises(InputError, match="'cond_dim'"):
        AdapterConfig(cond_dim=10_000_000)
    with pytest.raises(InputError, match="'modes'"):
        DiffusionConfig(modes=10_000)
    with pytest.raises(InputError, match="'hidden'"):
        QConfig(hidden=1.5)
    with pytest.raises(InputError, match="'width'"):
        make_policy("ltf", width=10**6)
    assert QConfig(image_hw=[24, 42]).image_hw == (24, 42)  # lists are normalized to tuples


def test_config_errors_cross_processes_intact():
    import pickle

    from mpa.checks import ConfigError

    err = pickle.loads(pickle.dumps(ConfigError("diffusion.modes", "must be an integer")))
    assert err.field == "diffusion.modes" and "diffusion.modes" in str(err)


# ---- the commands that read checkpoints
def test_cli_sim_run_refuses_a_damaged_base_policy(tmp_path, monkeypatch):
    monkeypatch.setenv("MPA_ASSETS", str(tmp_path))
    folder = _copy_ckpt("policy", tmp_path / "policies" / "ad-mlp")
    cases = [
        ("config.latent_dim", 1e7, "field 'config.latent_dim'"),
        ("config.width", "64", "field 'config.width'"),
        ("config.name", DELETE, "field 'config.name': missing"),
    ]
    original = (folder / "config.json").read_text()
    for field, value, fragment in cases:
        (folder / "config.json").write_text(original)
        _edit_config(folder, field, value)
        res = run("sim", "run", "--agent", "ad-mlp", "--max-steps", 2, "--out", tmp_path / "ep")
        assert_refused(res, "config.json", fragment)
    (folder / "config.json").write_text(original)
    _truncate(folder / "model.safetensors")
    assert_refused(run("sim", "run", "--agent", "ad-mlp", "--out", tmp_path / "ep"), "model.safetensors")
    assert not (tmp_path / "ep" / "record.json").exists()


def test_cli_sim_run_refuses_a_damaged_diffusion_baseline(tmp_path, monkeypatch):
    monkeypatch.setenv("MPA_ASSETS", str(tmp_path))
    folder = _copy_ckpt("diffusion-planner", tmp_path / "policies" / "diffusion")
    _edit_config(folder, "config.diffusion.modes", 1e7)
    res = run("sim", "run", "--agent", "diffusion", "--max-steps", 2, "--out", tmp_path / "ep")
    assert_refused(res, "config.json", "field 'config.diffusion.modes'")


EVAL_CASES = [
    ("value", "config.cond_dim", 1e7, "unknown config field"),  # the Q model has no cond_dim
    ("value", "config.hidden", 1e7, "field 'config.hidden'"),
    ("value", "config.hidden", "128", "field 'config.hidden'"),
    ("value", "config.bev_res", math.nan, "field 'config.bev_res'"),
    ("adapter", "config.cond_dim", 1e7, "field 'config.cond_dim'"),
    ("adapter", "config.diffusion.scheduler", "euler", "unknown scheduler"),
    ("adapter", "config.diffusion.modes", -1, "field 'config.diffusion.modes'"),
    ("adapter", "config", DELETE, "field 'config': missing"),
]


@pytest.mark.parametrize("kind, field, value, fragment", EVAL_CASES, ids=[f"{c[0]}-{c[1]}" for c in EVAL_CASES])
def test_cli_eval_refuses_damaged_method_checkpoints(tmp_path, kind, field, value, fragment):
    """`mpa eval --models DIR` loads the agents' checkpoints before any episode."""
    models = tmp_path / "models"
    folder = _copy_ckpt(kind, models / "bad")
    _edit_config(folder, field, value)
    option = "no-adapter+value=bad" if kind == "value" else "no-q+adapter=bad"
    res = run(
        "eval",
        "--agents",
        f"mpa:ad-mlp+{option}",
        "--scenes",
        REPO / "scenes" / "demo",
        "--seeds",
        0,
        "--max-steps",
        2,
        "--out",
        tmp_path / "out",
        "--models",
        models,
    )
    assert_refused(res, str(folder / "config.json"), fragment)


# ===================================================================== CommonRoad import
CR_TEXT = CR.read_text()


def _cut(text: str, tag: str) -> str:
    return re.sub(rf"\s*<{tag}\b.*?</{tag}>", "", text, flags=re.S)


def _in_block(text: str, start: str, tag: str, value: str, after: str = "") -> str:
    """The first ``<tag>...</tag>`` after ``start`` (and then ``after``) given ``value``: a damaged
    number in one element."""
    i = text.index(after, text.index(start))
    m = re.compile(rf"<{tag}>[^<]*</{tag}>").search(text, i)
    return text[: m.start()] + f"<{tag}>{value}</{tag}>" + text[m.end() :]


def _one_point_lanelet(text: str) -> str:
    m = re.search(r'<lanelet id="1">.*?</lanelet>', text, re.S).group(0)
    one = re.sub(r"(<leftBound>\s*<point>.*?</point>).*?(</leftBound>)", r"\1\2", m, flags=re.S)
    return text.replace(m, one)


def _shift_lanelet(text: str, dx: float) -> str:
    m = re.search(r'<lanelet id="3">.*?</lanelet>', text, re.S).group(0)
    moved = re.sub(r"<x>([-0-9.e]+)</x>", lambda g: f"<x>{float(g.group(1)) + dx}</x>", m)
    return text.replace(m, moved)


PP = "<planningProblem"
DYN = '<dynamicObstacle id="42">'
# (name, file text or None for "no file", extra CLI args, message fragment)
CR_CASES = [
    ("no obstacles", _cut(_cut(CR_TEXT, "dynamicObstacle"), "staticObstacle"), (), "no obstacle to import"),
    ("no planning problem", _cut(CR_TEXT, "planningProblem"), (), "field 'planningProblem'"),
    ("start at 1e30", _in_block(CR_TEXT, PP, "x", "1e30"), (), "planningProblem[100].initialState"),
    ("start NaN", _in_block(CR_TEXT, PP, "x", "nan"), (), "NaN or infinite"),
    ("start speed 1e30", _in_block(CR_TEXT, PP, "exact", "1e30", "<velocity>"), (), "velocity"),
    ("lanelet point 1e30", _in_block(CR_TEXT, '<lanelet id="1">', "x", "1e30"), (), "lanelet[1]"),
    ("lanelet point NaN", _in_block(CR_TEXT, '<lanelet id="1">', "x", "nan"), (), "lanelet[1]"),
    ("lanelet point inf", _in_block(CR_TEXT, '<lanelet id="2">', "y", "inf"), (), "lanelet[2]"),
    ("lanelet with 1 point", _one_point_lanelet(CR_TEXT), (), "polyline is not valid"),
    ("lanelets 5 km apart", _shift_lanelet(CR_TEXT, 5000.0), (), "the lanelet network spans"),
    ("obstacle at 1e30", _in_block(CR_TEXT, DYN, "x", "1e30"), (), "dynamicObstacle[42]"),
    ("obstacle position NaN", _in_block(CR_TEXT, DYN, "x", "nan"), (), "dynamicObstacle[42]"),
    ("obstacle orientation NaN", _in_block(CR_TEXT, DYN, "exact", "nan"), (), "orientation"),
    ("obstacle speed 1e30", _in_block(CR_TEXT, DYN, "exact", "1e30", "<velocity>"), (), "velocity"),
    ("obstacle size 1e30", _in_block(CR_TEXT, DYN, "length", "1e30"), (), ".shape"),
    ("time step 0", CR_TEXT.replace('timeStepSize="0.1"', 'timeStepSize="0"'), (), "timeStepSize"),
    ("time step NaN", CR_TEXT.replace('timeStepSize="0.1"', 'timeStepSize="nan"'), (), "timeStepSize"),
    ("not XML", "hello, world", (), "cannot read CommonRoad scenario"),
    ("binary", "\x00\x01\x02\xff", (), "cannot read CommonRoad scenario"),
    ("empty", "", (), "cannot read CommonRoad scenario"),
    ("XML, not CommonRoad", "<?xml version='1.0'?><foo><bar/></foo>", (), "cannot read CommonRoad scenario"),
    ("truncated", CR_TEXT[:5000], (), "cannot read CommonRoad scenario"),
    ("missing file", None, (), "CommonRoad file not found"),
    ("ego id unknown", CR_TEXT, ("--ego-obstacle", 999), "field 'dynamicObstacle[999]'"),
    ("ego id a static obstacle", CR_TEXT, ("--ego-obstacle", 43), "must be a dynamic obstacle"),
]


@pytest.mark.parametrize("name, text, args, fragment", CR_CASES, ids=[c[0] for c in CR_CASES])
def test_cli_import_commonroad_refuses_bad_scenarios(tmp_path, name, text, args, fragment):
    xml = tmp_path / "scenario.xml"
    if text is not None:
        xml.write_text(text)
    out = tmp_path / "out"
    res = run("scenes", "import-commonroad", xml, "--out", out, *args)
    assert_refused(res, "scenario.xml" if text is not None else str(xml), fragment)
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == (["scenario.xml"] if text is not None else [])


def test_import_commonroad_derives_a_safe_scene_id(tmp_path):
    from mpa.suite.commonroad_import import import_commonroad

    bad = tmp_path / "my scenario;rm.xml"
    bad.write_text(CR_TEXT)
    with pytest.raises(FormatError, match="not a safe name") as err:
        import_commonroad(bad)
    assert err.value.field == "file name"
    res = run("scenes", "import-commonroad", bad, "--out", tmp_path / "out")
    assert_refused(res, "not a safe name")


# ===================================================================== episode records
@pytest.fixture(scope="module")
def record_dir(tmp_path_factory):
    """A real 5-step record of the route follower on the bundled demo scene."""
    from mpa.config import SimConfig
    from mpa.episodes.runner import run_episode
    from mpa.registry import make_agent
    from mpa.scene.catalog import resolve_scene
    from mpa.scene.io import load_scene

    rec = run_episode(
        load_scene(resolve_scene("straight_lead")), make_agent("route-follower"), 0, SimConfig(max_steps=5)
    )
    return rec.save(tmp_path_factory.mktemp("rec") / "record")


def _meta(key, value):
    def damage(folder: Path) -> None:
        p = folder / "record.json"
        meta = json.loads(p.read_text())
        _set(meta, key, value)
        p.write_text(json.dumps(meta))

    return damage


def _array(key, fn):
    def damage(folder: Path) -> None:
        p = folder / "record.safetensors"
        arrays = load_file(str(p))
        out = fn(arrays[key].copy())
        if out is DELETE:
            del arrays[key]
        else:
            arrays[key] = out
        save_file(arrays, str(p))

    return damage


def _nan_at(a):
    a = a.astype(float)
    a.flat[0] = np.nan
    return a


def _inf_at(a):
    a = a.astype(float)
    a.flat[-1] = np.inf
    return a


def _plans_of(h: int):
    """Plans and candidates cut to ``h`` points together (consistent, but too short)."""

    def damage(folder: Path) -> None:
        _array("plan", lambda a: a[:, :h].copy())(folder)
        _array("candidates", lambda a: a[:, :, :h].copy())(folder)

    return damage


def _write(name, data: bytes):
    return lambda folder: (folder / name).write_bytes(data)


# (name, damage(folder), file named, message fragment)
RECORD_CASES = [
    ("json a string", _write("record.json", b'"hello"'), "record.json", "expected a JSON object, got str"),
    ("json a list", _write("record.json", b"[1, 2]"), "record.json", "expected a JSON object, got list"),
    ("json binary", _write("record.json", b"\x00\xff\xfe\x01"), "record.json", "not JSON"),
    ("json not JSON", _write("record.json", b"{'scene': "), "record.json", "not JSON"),
    ("json empty", _write("record.json", b""), "record.json", "not JSON"),
    ("json a 5000-digit number", _write("record.json", b'{"seed": ' + b"1" * 5000 + b"}"), "record.json", "JSON"),
    ("json deeply nested", _write("record.json", b"[" * 100_000 + b"]" * 100_000), "record.json", "not JSON"),
    ("json missing", lambda f: (f / "record.json").unlink(), "record.json", "missing file"),
    ("scene an int", _meta("scene", 5), "record.json", "field 'scene'"),
    ("scene a path", _meta("scene", "../../etc"), "record.json", "not a safe name"),
    ("agent a list", _meta("agent", ["x"]), "record.json", "field 'agent'"),
    ("termination a number", _meta("termination", 1), "record.json", "field 'termination'"),
    ("seed a string", _meta("seed", "0"), "record.json", "field 'seed'"),
    ("seed negative", _meta("seed", -1), "record.json", "field 'seed'"),
    ("steps not the arrays'", _meta("steps", 99), "record.json", "field 'steps'"),
    ("steps a float", _meta("steps", 5.5), "record.json", "field 'steps'"),
    ("plan_dt a string", _meta("plan_dt", "0.5"), "record.json", "field 'plan_dt'"),
    ("plan_dt negative", _meta("plan_dt", -0.5), "record.json", "field 'plan_dt'"),
    ("dt NaN", _meta("dt", math.nan), "record.json", "field 'dt'"),
    ("dt beyond floats", _meta("dt", 10**400), "record.json", "field 'dt'"),
    ("metrics a list", _meta("metrics", [1, 2]), "record.json", "field 'metrics'"),
    ("metric a string", _meta("metrics.rc", "high"), "record.json", "field 'metrics.rc'"),
    ("selection a list", _meta("selection", []), "record.json", "field 'selection'"),
    ("weight scale short", _meta("selection.agent_weight_scale", [1, 2]), "record.json", "agent_weight_scale"),
    ("weights NaN", _meta("selection.weights", [1, 1, math.nan, 1]), "record.json", "selection.weights"),
    ("agent_names a string", _meta("agent_names", "car"), "record.json", "field 'agent_names'"),
    ("agent_names too few", _meta("agent_names", ["car"]), "record.json", "field 'agent_names'"),
    ("agent_names numbers", _meta("agent_names", [1, 2, 3]), "record.json", "field 'agent_names[0]'"),
    ("arrays missing", lambda f: (f / "record.safetensors").unlink(), "record.safetensors", "missing file"),
    ("arrays truncated", lambda f: _truncate(f / "record.safetensors"), "record.safetensors", "cannot read"),
    ("arrays not safetensors", _write("record.safetensors", b"hello"), "record.safetensors", "cannot read"),
    ("plan missing", _array("plan", lambda a: DELETE), "record.safetensors", "field 'plan': missing"),
    ("chosen missing", _array("chosen", lambda a: DELETE), "record.safetensors", "field 'chosen': missing"),
    ("plan 3-D points", _array("plan", lambda a: np.zeros((*a.shape[:2], 3))), "record.safetensors", "'plan'"),
    ("plans of 1 point", _plans_of(1), "record.safetensors", "field 'plan': plans of 1 point"),
    ("plan of other H", _array("plan", lambda a: a[:, :4]), "record.safetensors", "H = 4"),
    ("ego_state a step short", _array("ego_state", lambda a: a[:-1]), "record.safetensors", "'ego_state'"),
    ("ego_state flat", _array("ego_state", lambda a: a.ravel()), "record.safetensors", "'ego_state'"),
    ("agent_boxes other A", _array("agent_boxes", lambda a: a[:, :1]), "record.safetensors", "'agent_boxes'"),
    ("timestamps NaN", _array("timestamps", _nan_at), "record.safetensors", "field 'timestamps'"),
    ("timestamps backwards", _array("timestamps", lambda a: a[::-1].copy()), "record.safetensors", "increasing"),
    ("ego_box inf", _array("ego_box", _inf_at), "record.safetensors", "field 'ego_box'"),
    ("rc NaN", _array("rc", _nan_at), "record.safetensors", "field 'rc'"),
    ("plan NaN", _array("plan", _nan_at), "record.safetensors", "field 'plan'"),
    ("valid agent box NaN", _array("agent_boxes", _nan_at), "record.safetensors", "field 'agent_boxes'"),
    ("ground NaN", _array("ground_points", _nan_at), "record.safetensors", "field 'ground_points'"),
    ("ground 2-D", _array("ground_points", lambda a: a[:, :2].copy()), "record.safetensors", "'ground_points'"),
    ("frame metrics inf", _array("frame_metrics", _inf_at), "record.safetensors", "'frame_metrics'"),
    ("agent_valid 2", _array("agent_valid", lambda a: a + 2), "record.safetensors", "0 or 1"),
    ("collision 7", _array("collision", lambda a: a + 7), "record.safetensors", "0 or 1"),
    ("chosen floats", _array("chosen", lambda a: a.astype(float)), "record.safetensors", "field 'chosen'"),
    ("chosen out of range", _array("chosen", lambda a: a + 5), "record.safetensors", "field 'chosen'"),
    ("no steps", _array("timestamps", lambda a: a[:0]), "record.safetensors", "'ego_state'"),
]


@pytest.fixture
def damaged_record(tmp_path, record_dir):
    def make(damage):
        folder = tmp_path / "rec"
        shutil.copytree(record_dir, folder)
        damage(folder)
        return folder

    return make


@pytest.mark.parametrize("name, damage, target, fragment", RECORD_CASES, ids=[c[0] for c in RECORD_CASES])
def test_episode_record_load(damaged_record, name, damage, target, fragment):
    from mpa.records.episode import EpisodeRecord

    with pytest.raises(FormatError) as err:
        EpisodeRecord.load(damaged_record(damage))
    assert err.value.path.endswith(target) and fragment in str(err.value), str(err.value)


@pytest.mark.parametrize("command", ["score", "record"])
@pytest.mark.parametrize("name, damage, target, fragment", RECORD_CASES, ids=[c[0] for c in RECORD_CASES])
def test_cli_refuses_damaged_records(tmp_path, damaged_record, command, name, damage, target, fragment):
    folder = damaged_record(damage)
    extra = ("--rrd", tmp_path / "x.rrd", "--no-cameras") if command == "record" else ("--json",)
    res = run(command, folder, *extra)
    assert_refused(res, target, fragment)
    assert not (tmp_path / "x.rrd").exists()


def test_the_undamaged_record_is_read(record_dir, tmp_path):
    res = run("score", record_dir, "--json")
    assert res.exit_code == 0, res.output
    res = run("record", record_dir, "--rrd", tmp_path / "x.rrd", "--no-cameras")
    assert res.exit_code == 0, res.output


# ===================================================================== the scene manifest
def _manifest_root(tmp_path, data) -> Path:
    root = tmp_path / "scenes"
    shutil.copytree(REPO / "scenes" / "demo", root / "demo")
    text = data if isinstance(data, (str, bytes)) else json.dumps(data)
    (root / "manifest.json").write_bytes(text.encode() if isinstance(text, str) else text)
    return root


GOOD_ENTRY = {"id": "straight_lead", "split": "demo", "path": "demo/straight_lead"}
# (name, manifest content, field / fragment)
MANIFEST_CASES = [
    ("not JSON", "{'scenes': ", "not JSON"),
    ("binary", b"\x00\xff\xfe\x89PNG", "not JSON"),
    ("empty", "", "not JSON"),
    ("a list", [GOOD_ENTRY], "expected a JSON object, got list"),
    ("a 5000-digit number", '{"scenes": ' + "1" * 5000 + "}", "not JSON"),
    ("scenes missing", {"format": "mpa-scene-manifest/1"}, "field 'scenes': missing"),
    ("scenes an int", {"scenes": 5}, "field 'scenes'"),
    ("scenes a dict", {"scenes": {"a": GOOD_ENTRY}}, "field 'scenes'"),
    ("scenes a string", {"scenes": "demo"}, "field 'scenes'"),
    ("entry a string", {"scenes": ["straight_lead"]}, "field 'scenes[0]'"),
    ("entry without id", {"scenes": [{"split": "demo", "path": "demo/x"}]}, "field 'scenes[0].id': missing"),
    ("entry without path", {"scenes": [{"id": "x", "split": "demo"}]}, "field 'scenes[0].path': missing"),
    ("entry without split", {"scenes": [{"id": "x", "path": "demo/x"}]}, "field 'scenes[0].split': missing"),
    ("id a traversal", {"scenes": [{**GOOD_ENTRY, "id": "../../x"}]}, "field 'scenes[0].id'"),
    ("id an int", {"scenes": [{**GOOD_ENTRY, "id": 7}]}, "field 'scenes[0].id'"),
    ("id with a slash", {"scenes": [{**GOOD_ENTRY, "id": "a/b"}]}, "not a safe name"),
    ("split a traversal", {"scenes": [{**GOOD_ENTRY, "split": "../x"}]}, "field 'scenes[0].split'"),
    ("path absolute", {"scenes": [{**GOOD_ENTRY, "path": "/etc"}]}, "field 'scenes[0].path'"),
    ("path up", {"scenes": [{**GOOD_ENTRY, "path": "../outside"}]}, "points outside"),
    ("path up inside", {"scenes": [{**GOOD_ENTRY, "path": "demo/../../x"}]}, "points outside"),
    ("path windows drive", {"scenes": [{**GOOD_ENTRY, "path": "C:\\x"}]}, "points outside"),
    ("path an int", {"scenes": [{**GOOD_ENTRY, "path": 3}]}, "field 'scenes[0].path'"),
    ("path empty", {"scenes": [{**GOOD_ENTRY, "path": ""}]}, "field 'scenes[0].path'"),
    ("second entry bad", {"scenes": [GOOD_ENTRY, {**GOOD_ENTRY, "path": "/x"}]}, "field 'scenes[1].path'"),
]


@pytest.mark.parametrize("name, data, fragment", MANIFEST_CASES, ids=[c[0] for c in MANIFEST_CASES])
def test_manifest(tmp_path, monkeypatch, name, data, fragment):
    import mpa.scene.catalog as catalog

    root = _manifest_root(tmp_path, data)
    with pytest.raises(FormatError) as err:
        catalog.list_scenes(root)
    assert err.value.path == str(root / "manifest.json") and fragment in str(err.value), str(err.value)
    monkeypatch.setattr(catalog, "REPO_SCENES", root)
    assert_refused(run("scenes", "list", "--json"), "manifest.json", fragment)


def test_manifest_errors_reach_scene_lookups(tmp_path, monkeypatch):
    import mpa.scene.catalog as catalog

    monkeypatch.setattr(catalog, "REPO_SCENES", _manifest_root(tmp_path, {"scenes": 5}))
    res = run("sim", "run", "--scene", "straight_lead", "--max-steps", 2, "--out", tmp_path / "ep")
    assert_refused(res, "manifest.json", "field 'scenes'")


def test_suite_manifest_and_built_flag(tmp_path):
    from mpa.scene.catalog import list_scenes

    root = _manifest_root(
        tmp_path, {"scenes": [GOOD_ENTRY, {"id": "A_straight_0000", "split": "train", "path": "suite/A_straight_0000"}]}
    )
    rows = list_scenes(root)
    assert [set(r) for r in rows] == [{"id", "split", "path", "built"}] * 2
    assert [r["built"] for r in rows] == [True, False]
    suite = root / "suite"
    suite.mkdir()
    (suite / "manifest.json").write_text(json.dumps({"scenes": [{**GOOD_ENTRY, "path": "../demo/straight_lead"}]}))
    with pytest.raises(FormatError, match=r"suite/manifest.json: field 'scenes\[0\].path'"):
        list_scenes(suite)


def test_an_unbuilt_suite_scene_says_how_to_build_it(tmp_path, monkeypatch):
    """A fresh clone lists the procedural suite without its folders: listing marks them, and a
    command that meets one says to build the suite (exit 2, no traceback)."""
    from mpa.scene import catalog

    entry = {"id": "A_straight_0000", "split": "train", "path": "suite/A_straight_0000"}
    monkeypatch.setattr(catalog, "REPO_SCENES", _manifest_root(tmp_path, {"scenes": [GOOD_ENTRY, entry]}))
    listed = run("scenes", "list", "--json")
    assert listed.exit_code == 0
    assert [e["built"] for e in json.loads(listed.stdout.splitlines()[0])] == [True, False]
    assert "1 of 2 scenes are not built" in listed.output and "mpa scenes build --seed 0" in listed.output
    res = run("sim", "run", "--scene", "A_straight_0000", "--max-steps", 2, "--out", tmp_path / "ep")
    assert_refused(res, "'A_straight_0000' (train split) is listed but not built", "mpa scenes build --seed 0")
    res = run("eval", "--agents", "route-follower", "--splits", "train", "--out", tmp_path / "ev")
    assert_refused(res, "1 of 1 scenes of split 'train' are not built", "mpa scenes build --seed 0")
    assert not (tmp_path / "ep").exists() and not (tmp_path / "ev").exists()
