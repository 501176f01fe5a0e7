"""The one checkpoint format (``mpa.weights``): every model kind saves and loads through it, and a
config.json of an older format is refused with a message naming the format and how to rebuild."""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from mpa.errors import FormatError
from mpa.method.adapter import AdapterConfig, ResidualAdapter
from mpa.method.baselines import DiffusionPlanner, DiffusionPlannerConfig
from mpa.method.checkpoint import load_model, save_model
from mpa.method.diffusion import DiffusionConfig
from mpa.method.qmodel import QConfig, QModel
from mpa.policies.models import load_policy, make_policy, save_policy
from mpa.weights import CHECKPOINT_FORMAT
from tests.conftest import REPO

TINY = DiffusionConfig(modes=2, widths=(16, 32), train_steps=50, inference_steps=10, relax=0.0)
PLANNER = DiffusionPlannerConfig(image_hw=(24, 42), width=16, diffusion=dataclasses.replace(TINY, modes=1))
HW = (24, 42)


def _models():
    torch.manual_seed(0)
    return {
        "policy-ad-mlp": ("policy", make_policy("ad-mlp")),
        "policy-ltf": ("policy", make_policy("ltf", image_hw=HW, width=16)),
        "policy-vad": ("policy", make_policy("vad", image_hw=HW, width=16)),
        "adapter": ("adapter", ResidualAdapter(AdapterConfig(base="ltf", diffusion=TINY))),
        "value": ("value", QModel(QConfig(token_dim=16, bev_grid=2, hidden=16))),
        "diffusion-planner": ("diffusion-planner", DiffusionPlanner(PLANNER)),
    }


def _save(kind, model, folder, training=None):
    return save_policy(model, folder, training) if kind == "policy" else save_model(model, folder, training)


def _load(kind, folder):
    return load_policy(folder, device="cpu") if kind == "policy" else load_model(folder, kind, device="cpu")


@pytest.mark.parametrize("name", list(_models()))
def test_every_kind_round_trips(tmp_path, name):
    kind, model = _models()[name]
    with torch.no_grad():  # not the initial values: every tensor must really come back
        for t in model.state_dict().values():
            if t.is_floating_point():
                t.add_(torch.randn_like(t) * 0.01)
    _save(kind, model, tmp_path / name, {"note": "test", "epochs_run": 3})
    meta = json.loads((tmp_path / name / "config.json").read_text())
    assert list(meta) == ["format", "kind", "config", "training"]
    assert meta["format"] == CHECKPOINT_FORMAT and meta["kind"] == kind
    assert meta["config"] == json.loads(json.dumps(dataclasses.asdict(model.cfg)))
    assert {k: v for k, v in meta["training"].items() if k != "provenance"} == {"note": "test", "epochs_run": 3}
    assert meta["training"]["provenance"]["code"]["package"]  # added to every summary
    back = _load(kind, tmp_path / name)
    assert type(back) is type(model) and back.cfg == model.cfg
    own, got = model.state_dict(), back.state_dict()
    assert list(own) == list(got)
    for k in own:
        torch.testing.assert_close(got[k], own[k].cpu(), rtol=0, atol=0)


def test_a_model_saved_without_a_training_summary_still_records_its_provenance(tmp_path):
    save_model(QModel(QConfig(token_dim=16, bev_grid=2, hidden=16)), tmp_path / "q")
    training = json.loads((tmp_path / "q" / "config.json").read_text())["training"]
    assert set(training) == {"provenance"} and training["provenance"]["data"] == []
    load_model(tmp_path / "q", "value", device="cpu")


def test_every_checkpoint_records_how_it_was_made(tmp_path):
    import hashlib
    import subprocess

    data = tmp_path / "cf"
    data.mkdir()
    (data / "manifest.json").write_text('{"format": "x", "shards": {}}')
    summary = {"data": [str(data), str(tmp_path / "no-manifest")], "config": {"seed": 7, "epochs": 1}, "minutes": 0.1}
    save_model(QModel(QConfig(token_dim=16, bev_grid=2, hidden=16)), tmp_path / "q", summary)
    prov = json.loads((tmp_path / "q" / "config.json").read_text())["training"]["provenance"]
    want = hashlib.sha256((data / "manifest.json").read_bytes()).hexdigest()
    assert prov["data"] == [
        {"path": str(data), "manifest_sha256": want},
        {"path": str(tmp_path / "no-manifest"), "manifest_sha256": None},
    ]
    assert prov["seed"] == 7 and prov["versions"]["torch"] == torch.__version__ and prov["command"]
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True)
    if head.returncode == 0:  # a git checkout (CI's clean clone is one): the commit the code runs from
        assert prov["code"]["commit"] == head.stdout.strip() and isinstance(prov["code"]["dirty"], bool)
    load_model(tmp_path / "q", "value", device="cpu")  # the reader accepts it


def _old_policy_layout(meta: dict) -> dict:  # the flat PolicyConfig fields + "training"
    return {**meta["config"], **({"training": meta["training"]} if "training" in meta else {})}


def _old_method_layout(meta: dict) -> dict:  # {"kind", "config", "training"}
    return {k: v for k, v in meta.items() if k != "format"}


OLD = [
    ("policy", "ad-mlp", _old_policy_layout, "mpa train base ad-mlp"),
    ("policy", "bc-safe", _old_policy_layout, "mpa train baseline"),
    ("adapter", "adapter", _old_method_layout, "mpa train adapter"),
    ("value", "value", _old_method_layout, "mpa train value"),
    ("diffusion-planner", "diffusion", _old_method_layout, "mpa train baseline diffusion"),
]


@pytest.mark.parametrize("kind, folder_name, old, hint", OLD, ids=[f"{c[0]}-{c[1]}" for c in OLD])
def test_an_old_format_is_refused_with_how_to_rebuild(tmp_path, kind, folder_name, old, hint):
    model = {m[0]: m[1] for m in _models().values()}[kind]
    folder = _save(kind, model, tmp_path / folder_name, {"epochs_run": 1})
    p = folder / "config.json"
    p.write_text(json.dumps(old(json.loads(p.read_text()))))
    with pytest.raises(FormatError) as err:
        _load(kind, folder)
    assert err.value.path == str(p) and err.value.field == "format"
    assert f"expected '{CHECKPOINT_FORMAT}'" in str(err.value) and hint in str(err.value), str(err.value)


def test_another_format_version_and_unknown_top_level_fields_are_refused(tmp_path):
    folder = save_model(QModel(QConfig(token_dim=16, bev_grid=2, hidden=16)), tmp_path / "q")
    p = folder / "config.json"
    meta = json.loads(p.read_text())
    p.write_text(json.dumps({**meta, "format": "mpa-checkpoint/2"}))
    with pytest.raises(FormatError, match=r"field 'format': format 'mpa-checkpoint/2', expected 'mpa-checkpoint/1'"):
        load_model(folder, "value")
    p.write_text(json.dumps({**meta, "notes": "hi"}))
    with pytest.raises(FormatError, match="field 'notes': unknown checkpoint field"):
        load_model(folder, "value")
    p.write_text(json.dumps({**meta, "kind": "policy"}))
    with pytest.raises(FormatError, match="a 'policy' checkpoint, expected 'value'"):
        load_model(folder, "value")


def test_every_shipped_checkpoint_is_in_the_one_format():
    folders = [p.parent for p in sorted((REPO / "assets").glob("*/*/config.json"))]
    assert len(folders) >= 11
    for f in folders:
        meta = json.loads(Path(f / "config.json").read_text())
        assert meta["format"] == CHECKPOINT_FORMAT, f
        assert meta["kind"] in ("policy", "adapter", "value", "diffusion-planner"), f
        assert set(meta) <= {"format", "kind", "config", "training"}, f


def test_the_shipped_adapters_q_models_and_baselines_are_the_committed_runs():
    """assets/ holds one `mpa reproduce` run's models (``bench.ship_models --from OUT --prune``):
    every shipped adapter, Q model and baseline is byte for byte the committed run's checkpoint
    (docs/results/run/models), and records the provenance of a clean checkout."""
    from mpa.registry import BASELINES

    run = REPO / "docs" / "results" / "run" / "models"
    shipped = sorted((REPO / "assets" / "mpa").glob("*/config.json"))
    baselines = [n for n in BASELINES if (REPO / "assets" / "policies" / n).is_dir()]
    assert set(baselines) == set(BASELINES)  # every baseline the run trains
    shipped += [REPO / "assets" / "policies" / n / "config.json" for n in baselines]
    assert len(shipped) >= 3 * 3 + 4 * 3 + len(baselines)  # 3 bases' adapters, 4 Q models, 3 seeds each
    for config in shipped:
        name = config.parent.name
        for f in ("config.json", "model.safetensors"):
            assert (config.parent / f).read_bytes() == (run / name / f).read_bytes(), f"{name}/{f}"
        code = json.loads(config.read_text())["training"]["provenance"]["code"]
        assert not code["dirty"] and len(code["commit"]) == 40, name
    # and so does its choice on validation: the variants the registry lists by name
    chosen = json.loads((run.parent / "selection.json").read_text())
    selection = json.loads((REPO / "assets" / "mpa" / "selection.json").read_text())
    assert (selection["chosen"], selection["paper_chosen"]) == (chosen["chosen"], chosen["paper_chosen"])


def test_the_recorded_command_is_one_to_type_again(tmp_path):
    """A run of ``python -m mpa.cli`` records that command, not the package's anonymous
    ``__main__.py``; a script records its name; and a real ``-m`` run records its package."""
    from importlib.machinery import ModuleSpec

    from mpa.provenance import command_of

    spec = ModuleSpec("mpa.cli.__main__", None)
    main = str(REPO / "mpa" / "cli" / "__main__.py")
    want = ["python", "-m", "mpa.cli", "reproduce", "--seed", "0"]
    assert command_of([main, "reproduce", "--seed", "0"], spec) == want
    assert command_of(["/venv/bin/mpa", "train", "value"], None) == ["mpa", "train", "value"]
    assert command_of([main, "x"], None) == ["__main__.py", "x"]  # no spec: the file name, as it was
    assert command_of([], None) == [] and command_of([""], None) == []
    # a real `python -m` run of a package (a package of this test's own, nothing of mpa runs)
    pkg = tmp_path / "pkgx"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "__main__.py").write_text(
        "import json, sys\nfrom mpa.provenance import command_of\n"
        "print(json.dumps(command_of(sys.argv, sys.modules['__main__'].__spec__)))\n"
    )
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{REPO}"}
    out = subprocess.run([sys.executable, "-m", "pkgx", "--seed", "3"], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout) == ["python", "-m", "pkgx", "--seed", "3"]
