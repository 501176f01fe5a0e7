"""Training CLIs and functions on a tiny counterfactual dataset; the MPA agent in closed loop;
data-parallel training equals one process with the summed batch."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from mpa.cli import app
from mpa.counterfactual.generate import GenerateConfig, generate
from mpa.errors import InputError
from mpa.registry import make_agent
from mpa.scene.catalog import resolve_scene
from mpa.training import TrainConfig

CFG = GenerateConfig(base="ad-mlp", horizon=2, beams=1, frame_stride=30, cameras=True, image_hw=(48, 84))


@pytest.fixture(scope="module")
def cf_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("cf")
    generate([resolve_scene("straight_lead")], out, CFG, make_agent=make_agent)
    return out


@pytest.fixture(scope="module")
def trained(cf_data, tmp_path_factory):
    from mpa.method.train import train_adapter, train_baseline, train_value

    root = tmp_path_factory.mktemp("assets")
    quick = TrainConfig(epochs=2, batch_size=16)
    train_adapter("ad-mlp", [cf_data], root / "mpa" / "adapter-ad-mlp", quick, device="cpu")
    train_value([cf_data], root / "mpa" / "value", quick, device="cpu")
    for name in ("ad-mlp-cf", "bc-safe", "diffusion"):
        train_baseline(name, [cf_data], root / "policies" / name, TrainConfig(epochs=1, batch_size=16), device="cpu")
    return root


def test_policy_baselines_fine_tune_the_base_policy(cf_data, tmp_path):
    """bc-safe starts from the shipped ltf (weights and normalizer): with a zero learning rate it
    is the base policy itself, and one real epoch moves it off."""
    from mpa.method.train import train_baseline
    from mpa.policies.agent import policy_assets
    from mpa.policies.models import load_policy

    ltf = load_policy(policy_assets() / "ltf").state_dict()
    for lr, same in ((0.0, True), (1e-3, False)):
        out = tmp_path / f"bc-{lr}"
        info = train_baseline("bc-safe", [cf_data], out, TrainConfig(epochs=1, batch_size=16, lr=lr), device="cpu")
        assert info["fine_tuned_from"].endswith("ltf")
        tuned = load_policy(out).state_dict()
        assert all(torch.equal(tuned[k], v) for k, v in ltf.items()) == same


@pytest.mark.parametrize("name", ["ad-mlp-cf", "diffusion"])
def test_baseline_snapshots_do_not_change_the_run(cf_data, tmp_path, name):
    """A snapshot is the model after that epoch of the run: its history is the run's first
    epochs, and saving it leaves the run itself alone (the final weights equal those of the same
    run without snapshots, byte for byte)."""
    from mpa.method.train import train_baseline

    cfg = TrainConfig(epochs=3, batch_size=16)
    train_baseline(name, [cf_data], tmp_path / "plain", cfg, device="cpu")
    snaps = {1: tmp_path / "ep1", 2: tmp_path / "ep2"}
    train_baseline(name, [cf_data], tmp_path / "final", cfg, device="cpu", snapshots=snaps)
    weights = {k: (tmp_path / k / "model.safetensors").read_bytes() for k in ("plain", "final", "ep1", "ep2")}
    assert weights["final"] == weights["plain"]
    assert len({weights["final"], weights["ep1"], weights["ep2"]}) == 3
    final = json.loads((tmp_path / "final" / "history.json").read_text())
    for e, folder in snaps.items():
        training = json.loads((folder / "config.json").read_text())["training"]
        assert training["epochs_run"] == e and training["config"]["epochs"] == 3
        assert json.loads((folder / "history.json").read_text()) == final[:e]
    with pytest.raises(InputError, match="snapshot epochs"):  # a snapshot must come before the end
        train_baseline(name, [cf_data], tmp_path / "bad", cfg, device="cpu", snapshots={3: tmp_path / "ep3"})
    assert not (tmp_path / "bad").exists()


def test_training_writes_checkpoints_and_loss_curves(trained):
    for sub in ("mpa/adapter-ad-mlp", "mpa/value", "policies/ad-mlp-cf", "policies/bc-safe", "policies/diffusion"):
        folder = trained / sub
        assert (folder / "model.safetensors").is_file() and (folder / "loss.png").read_bytes()[:4] == b"\x89PNG"
        hist = json.loads((folder / "history.json").read_text())
        assert len(hist) >= 1 and all(np.isfinite(v) for v in hist[-1].values())


def test_mpa_agent_drives_and_records_learned_and_oracle_q(trained):
    from mpa.config import SimConfig
    from mpa.episodes.runner import EpisodeDriver, SelectionConfig
    from mpa.method.agent import MPAAgent
    from mpa.scene.io import load_scene

    agent = MPAAgent.from_name("mpa:ad-mlp+k=8", seed=0, assets=trained / "mpa")
    scene = load_scene(resolve_scene("straight_lead"))
    d = EpisodeDriver(scene, agent, 0, SimConfig(max_steps=4), SelectionConfig(candidates=True), "mpa:ad-mlp")
    while not d.done:
        view = d.step()
        np.testing.assert_allclose(view.executed, view.candidates[view.chosen])
        best = 1 + int(np.argmax(view.totals[1:]))  # candidate 0 is the base plan; samples need +1
        assert view.chosen == (best if view.totals[best] > view.totals[0] + 1.0 else 0)
        np.testing.assert_allclose(view.candidates[0], view.base_plan)
    rec = d.finish()
    assert rec.arrays.candidate_q.shape == (4, 9, 4)
    assert np.isfinite(rec.arrays.candidate_q_true).all()  # the oracle's Q beside the learned one
    assert not np.allclose(rec.arrays.candidate_q, rec.arrays.candidate_q_true)
    with pytest.raises(InputError, match="adapter checkpoint"):
        MPAAgent.from_name("mpa:ltf", assets=trained / "mpa")


def test_diffusion_baseline_is_reproducible(trained):
    from mpa.method.checkpoint import load_model

    m1 = load_model(trained / "policies" / "diffusion", "diffusion-planner", device="cpu")
    m2 = load_model(trained / "policies" / "diffusion", "diffusion-planner", device="cpu")
    images = np.zeros((1, 6, 48, 84, 3), np.uint8)
    ego = np.zeros((1, 29), np.float32)
    np.testing.assert_array_equal(m1.predict(images, ego), m2.predict(images, ego))
    assert m1.predict(images, ego).shape == (1, 6, 2)


def test_training_cli_errors_name_the_problem(tmp_path):
    r = CliRunner().invoke(
        app, ["train", "adapter", "ad-mlp", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "a")]
    )
    assert r.exit_code == 2 and "manifest.json" in r.output
    r = CliRunner().invoke(app, ["train", "baseline", "gail", "--data", str(tmp_path)])
    assert r.exit_code == 2 and "unknown baseline" in r.output
    r = CliRunner().invoke(app, ["train", "adapter", "ad-mlp", "--data", str(tmp_path), "--scheduler", "euler"])
    assert r.exit_code == 2 and "euler" in r.output


DDP_SCRIPT = """
import sys, torch, numpy as np
from safetensors.torch import save_file
from mpa.training import TrainConfig, fit
torch.manual_seed(0)
model = torch.nn.Linear(5, 3)
class M(torch.nn.Module):
    def __init__(self):
        super().__init__(); self.lin = model
    def losses(self, b):
        return {"loss": ((self.lin(b["x"]) - b["y"]) ** 2).mean()}
rng = np.random.default_rng(0)
x = torch.as_tensor(rng.normal(size=(256, 5)), dtype=torch.float32)
y = torch.as_tensor(rng.normal(size=(256, 3)), dtype=torch.float32)
m = M()
fit(m, 256, lambda i: {"x": x[i], "y": y[i]}, TrainConfig(epochs=3, batch_size=int(sys.argv[2]), lr=1e-2), device="cpu")
import os
rank = os.environ.get("RANK", "s")
save_file({k: v.contiguous() for k, v in m.state_dict().items()}, sys.argv[1] + f"/rank{rank}.st")
"""


def test_data_parallel_equals_one_process_with_the_summed_batch(tmp_path):
    from safetensors.torch import load_file

    script = tmp_path / "ddp.py"
    script.write_text(DDP_SCRIPT)
    env_run = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    subprocess.run([*env_run, str(script), str(tmp_path), "16"], check=True, timeout=300)
    subprocess.run([sys.executable, str(script), str(tmp_path), "32"], check=True, timeout=300)
    r0, r1, single = (load_file(str(tmp_path / f"rank{k}.st")) for k in ("0", "1", "s"))
    for k in single:
        torch.testing.assert_close(r0[k], r1[k], rtol=0, atol=0)  # ranks stay in lockstep
        torch.testing.assert_close(r0[k], single[k], rtol=1e-5, atol=1e-6)


def test_stored_base_plans_come_from_each_beams_own_state_and_history(cf_data):
    """The base plan stored with every transition is what the base policy plans from the
    stored state's cameras and ego features (up to the 0.05 m augmentation noise): the
    parent-index -> stored-state mapping and the per-beam pose history are consistent."""
    from mpa.counterfactual.shards import load_shards
    from mpa.policies.agent import PolicyAgent

    d = load_shards(cf_data)
    policy = PolicyAgent.from_name("ad-mlp").policy
    s = d["state"]
    pred = policy.predict(d["state_images"][s], d["state_features"][s])
    err = np.abs(pred - d["base_plan"]).max((1, 2))
    assert len(err) > 20 and np.all(err < 0.3), np.sort(err)[-5:]
    assert d["depth"].max() >= 1  # beams beyond the first step are covered


def test_the_adapter_learns_the_a_star_of_its_weights_and_records_them(cf_data, tmp_path):
    """a* follows the given principle weights: the adapter's residual normalizer is the mean of
    (a* - base plan) over the states with a safe candidate; which states those are does not
    depend on the weights, so between two weightings the base plans cancel and the normalizers
    differ by the difference of the mean a*, computed here by brute force over each state's
    stored candidates. The checkpoint records the weights."""
    from mpa.method.checkpoint import load_model
    from mpa.method.data import load_counterfactual

    data = load_counterfactual([cf_data])
    res_mean, best_mean = {}, {}
    for w in ((1.0, 1.0, 20.0, 1.0), (0.0, 1.0, 20.0, 1.0)):
        out = tmp_path / f"adapter-{w[0]}"
        info = train_adapter_once(cf_data, out, w)
        assert info["a_star_weights"] == list(w)
        assert json.loads((out / "config.json").read_text())["training"]["a_star_weights"] == list(w)
        chosen = []
        for state in np.unique(data["state"]):
            rows = np.flatnonzero(data["state"] == state)
            safe = [r for r in rows if not data["collided"][r] and data["returns"][r, 2] >= 0]
            if safe:
                chosen.append(data["plan"][max(safe, key=lambda r: float(data["returns"][r] @ np.asarray(w)))])
        assert info["states"] == len(chosen)
        res_mean[w[0]] = load_model(out, "adapter", device="cpu").res_mean.numpy()
        best_mean[w[0]] = np.mean(chosen, 0)
    assert not np.allclose(best_mean[1.0], best_mean[0.0], atol=0.1)  # the two weightings choose other a*
    np.testing.assert_allclose(res_mean[1.0] - res_mean[0.0], best_mean[1.0] - best_mean[0.0], atol=1e-3)


def train_adapter_once(cf_data, out, weights):
    from mpa.method.train import train_adapter

    return train_adapter("ad-mlp", [cf_data], out, TrainConfig(epochs=1, batch_size=16), weights=weights, device="cpu")


@pytest.mark.parametrize("bad", ["1,1,20", "1,x,20,1", "1,-1,20,1", "0,0,0,0", "1,nan,20,1"])
def test_a_star_weights_on_the_command_line_are_checked(tmp_path, bad):
    for cmd in (["train", "adapter", "ad-mlp"], ["train", "baseline", "bc-safe"]):
        r = CliRunner().invoke(app, [*cmd, "--data", str(tmp_path), "--weights", bad, "--out", str(tmp_path / "m")])
        assert r.exit_code == 2 and "--weights" in r.output, r.output
        assert not (tmp_path / "m").exists()


def test_an_adapter_without_the_braking_check_learns_the_plain_a_star(tmp_path):
    """``--no-braking-check``: on data made with ``--tail``, the adapter trains as on the same
    scene generated without it (same states, same a*, same seed: the same weights), while with
    the check it learns another a* (the scene holds a state whose best plan is doomed)."""
    import dataclasses

    from mpa.method.checkpoint import load_model
    from mpa.method.train import train_adapter

    scene, cfg_data = [resolve_scene("intersection_left")], dataclasses.replace(CFG, frame_stride=8)
    generate(scene, tmp_path / "no-tail", cfg_data, make_agent=make_agent)
    generate(scene, tmp_path / "tail", dataclasses.replace(cfg_data, tail=28), make_agent=make_agent)
    cfg = TrainConfig(epochs=1, batch_size=16)
    weights = {}
    for name, data, check in (("ref", "no-tail", True), ("plain", "tail", False), ("checked", "tail", True)):
        info = train_adapter("ad-mlp", [tmp_path / data], tmp_path / name, cfg, device="cpu", braking_check=check)
        assert info["braking_check"] is check
        weights[name] = load_model(tmp_path / name, "adapter", device="cpu").state_dict()
    same = lambda a, b: all(torch.equal(weights[a][k], weights[b][k]) for k in weights[a])  # noqa: E731
    assert same("plain", "ref") and not same("checked", "ref")
    r = CliRunner().invoke(
        app,
        ["train", "adapter", "ad-mlp", "--data", str(tmp_path / "tail"), "--no-braking-check", "--epochs", "1"]
        + ["--out", str(tmp_path / "cli"), "--device", "cpu"],
    )
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "cli" / "config.json").read_text())["training"]["braking_check"] is False


def test_train_baseline_cli_saves_snapshots_beside_the_checkpoint(cf_data, tmp_path):
    out = tmp_path / "ad-mlp-cf"
    args = ["train", "baseline", "ad-mlp-cf", "--data", str(cf_data), "--out", str(out), "--epochs", "2"]
    r = CliRunner().invoke(app, [*args, "--snapshots", "1"])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "ad-mlp-cf-ep1" / "config.json").read_text())["training"]["epochs_run"] == 1
    for bad, says in (("2", "snapshot epochs [2]"), ("one", "comma-separated epochs")):
        r = CliRunner().invoke(app, [*args[:5], "--out", str(tmp_path / "other"), "--epochs", "2", "--snapshots", bad])
        assert r.exit_code == 2 and says in r.output and "Traceback" not in r.output, (bad, r.output)
    assert not (tmp_path / "other").exists()


class _Interrupt(Exception):
    """What a stop does to a training: it ends mid-run."""


def _stop_at(epoch: int):
    def progress(row):
        if row["epoch"] == epoch:
            raise _Interrupt

    return progress


@pytest.mark.parametrize("name", ["bc-safe", "diffusion"])
def test_an_interrupted_baseline_goes_on_to_the_same_weights(cf_data, tmp_path, name):
    """A run stopped in its third epoch and started again with the same state file ends with the
    weights and history of the run never stopped, byte for byte (the diffusion loss draws noise
    and timesteps from torch's generator: the state carries it); the snapshot the first session
    wrote is the uninterrupted run's, and the state file is gone with the checkpoint."""
    from mpa.method.train import train_baseline
    from mpa.training.state import state_file

    cfg = TrainConfig(epochs=4, batch_size=16)
    train_baseline(name, [cf_data], tmp_path / "plain", cfg, device="cpu", snapshots={1: tmp_path / "plain-ep1"})
    out, state = tmp_path / "resumed", state_file(tmp_path / "resumed")
    snaps = {1: tmp_path / "resumed-ep1"}
    with pytest.raises(_Interrupt):
        train_baseline(name, [cf_data], out, cfg, device="cpu", snapshots=snaps, resume=state, progress=_stop_at(3))
    assert state.is_file() and not out.exists()
    seen = []
    info = train_baseline(name, [cf_data], out, cfg, device="cpu", snapshots=snaps, resume=state, progress=seen.append)
    assert [r["epoch"] for r in seen] == [3, 4]  # only the epochs the first session did not finish
    for a, b in (("plain", "resumed"), ("plain-ep1", "resumed-ep1")):
        assert (tmp_path / a / "model.safetensors").read_bytes() == (tmp_path / b / "model.safetensors").read_bytes()
    plain = json.loads((tmp_path / "plain" / "history.json").read_text())
    assert json.loads((out / "history.json").read_text()) == plain and info["epochs_run"] == 4
    assert not state.exists()


def test_a_training_state_of_another_run_is_refused(cf_data, tmp_path):
    """The state of another configuration, other data or a damaged file: an error naming the
    file and the field, and the file is left where it is (the run did not write it)."""
    from mpa.method.train import train_baseline, train_value
    from mpa.training.state import state_file

    cfg = TrainConfig(epochs=3, batch_size=16)
    state = state_file(tmp_path / "x")
    with pytest.raises(_Interrupt):
        train_baseline("ad-mlp-cf", [cf_data], tmp_path / "x", cfg, device="cpu", resume=state, progress=_stop_at(2))
    saved = state.read_bytes()
    cases = (
        (
            lambda: train_baseline(
                "ad-mlp-cf", [cf_data], tmp_path / "x", TrainConfig(epochs=3, batch_size=8), device="cpu", resume=state
            ),
            "field 'config'",
        ),
        (
            lambda: train_baseline(
                "ad-mlp-cf", [cf_data], tmp_path / "x", cfg, weights=(1, 1, 5, 1), device="cpu", resume=state
            ),
            "field 'identity'",
        ),
        (lambda: train_value([cf_data], tmp_path / "x", cfg, device="cpu", resume=state), "field 'identity'"),
    )
    for run, says in cases:
        with pytest.raises(InputError, match=says) as err:
            run()
        assert str(state) in str(err.value) and state.read_bytes() == saved
    state.write_bytes(saved[: len(saved) // 2])  # a torn copy
    with pytest.raises(InputError, match="not a readable training state"):
        train_baseline("ad-mlp-cf", [cf_data], tmp_path / "x", cfg, device="cpu", resume=state)
    assert not (tmp_path / "x").exists()


def test_a_training_state_of_data_made_again_is_refused(cf_data, tmp_path):
    """The same data folder with other content (data generated again, e.g. on another machine):
    the state's data fingerprint (the manifest's hash) differs, so the run does not go on."""
    import shutil

    from mpa.method.train import train_baseline
    from mpa.training.state import state_file

    data = tmp_path / "data"
    shutil.copytree(cf_data, data)
    cfg = TrainConfig(epochs=3, batch_size=16)
    state = state_file(tmp_path / "x")
    with pytest.raises(_Interrupt):
        train_baseline("ad-mlp-cf", [data], tmp_path / "x", cfg, device="cpu", resume=state, progress=_stop_at(2))
    manifest = data / "manifest.json"
    manifest.write_text(manifest.read_text() + "\n")  # other bytes, same arrays: still another dataset
    with pytest.raises(InputError, match="field 'identity'"):
        train_baseline("ad-mlp-cf", [data], tmp_path / "x", cfg, device="cpu", resume=state)


def test_the_training_state_is_safetensors_and_json_not_a_pickle(cf_data, tmp_path):
    from safetensors import safe_open

    from mpa.method.train import train_adapter
    from mpa.training.state import FORMAT, state_file

    state = state_file(tmp_path / "a")
    with pytest.raises(_Interrupt):
        train_adapter(
            "ad-mlp", [cf_data], tmp_path / "a", TrainConfig(epochs=3), device="cpu", resume=state, progress=_stop_at(2)
        )
    with safe_open(str(state), framework="pt") as f:
        meta = json.loads(f.metadata()["state"])
        assert "model/" in next(iter(k for k in f.keys() if k.startswith("model/")))[:6]
    assert meta["format"] == FORMAT and meta["epochs_done"] == 1 and meta["identity"]["kind"] == "adapter"
    assert meta["minutes"] > 0


def test_train_cli_resumes_by_default_and_refuses_a_foreign_state(cf_data, tmp_path):
    from mpa.training.state import state_file

    out = tmp_path / "ad-mlp-cf"
    state = state_file(out)
    state.write_bytes(b"not a training state")
    args = ["train", "baseline", "ad-mlp-cf", "--data", str(cf_data), "--out", str(out), "--epochs", "1"]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 2 and str(state) in r.output and "Traceback" not in r.output, r.output
    r = CliRunner().invoke(app, [*args, "--no-resume"])
    assert r.exit_code == 0, r.output
    assert state.read_bytes() == b"not a training state"  # --no-resume leaves it alone


def test_a_reproduce_job_goes_on_from_its_state_file(cf_data, tmp_path):
    """`mpa reproduce`'s training jobs keep their state beside the checkpoint folder (outside it:
    a folder with config.json is a finished checkpoint)."""
    from mpa.evaluation.reproduce import TrainJob, run_train_job
    from mpa.training.state import state_file

    job = TrainJob("baseline", "ad-mlp-cf", (str(cf_data),), 2, 16, 0, lr=1e-4, folder="epochs-2/ad-mlp-cf")
    state = state_file(tmp_path / "epochs-2" / "ad-mlp-cf")
    state.parent.mkdir()
    state.write_bytes(b"garbage")
    with pytest.raises(InputError, match=str(state)):
        run_train_job(job, str(tmp_path))
    state.unlink()
    assert run_train_job(job, str(tmp_path)) == "ad-mlp-cf"
    assert (tmp_path / "epochs-2" / "ad-mlp-cf" / "config.json").is_file() and not state.exists()


def test_a_q_fine_tune_starts_from_its_init_weights_and_keeps_its_normalizer(trained, cf_data, tmp_path, monkeypatch):
    """At a learning rate of 1e-12 a fine-tune moves no weight measurably: it equals its init
    (a fresh training of the same run would not), records the init, and keeps the init's
    normalizer although its data's returns are twice the init's (a fresh normalizer would
    differ); --init equal to --out is refused."""
    from safetensors.torch import load_file

    import mpa.method.train as train
    from mpa.method.train import train_value

    load = train.load_counterfactual

    def doubled(dirs):
        data = dict(load(dirs))
        data["returns"] = 2 * data["returns"]
        return data

    monkeypatch.setattr(train, "load_counterfactual", doubled)
    init = trained / "mpa" / "value"
    out = tmp_path / "value-ft"
    info = train_value([cf_data], out, TrainConfig(epochs=1, batch_size=16, lr=1e-12), device="cpu", init=init)
    assert info["epochs_run"] == 1
    a, b = load_file(init / "model.safetensors"), load_file(out / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.allclose(a[k], b[k], atol=1e-9, rtol=0) for k in a)
    fresh = tmp_path / "value-fresh"
    train_value([cf_data], fresh, TrainConfig(epochs=1, batch_size=16, lr=1e-12), device="cpu")
    c = load_file(fresh / "model.safetensors")
    assert any(not torch.allclose(a[k], c[k]) for k in a if "encoder" not in k)  # a fresh start differs
    assert json.loads((out / "config.json").read_text())["training"]["init"] == str(init)
    for name in ("ret_mean", "ret_std", "ego_mean", "ego_std", "plan_scale"):
        assert torch.equal(a[name], b[name])
    assert not torch.equal(a["ret_std"], c["ret_std"])  # the doubled returns' own normalizer
    r = CliRunner().invoke(
        app, ["train", "value", "--data", str(cf_data), "--out", str(out), "--init", str(out), "--epochs", "1"]
    )
    assert r.exit_code == 2 and "--init" in r.output and "Traceback" not in r.output, r.output


def test_a_q_trained_on_whole_states_records_its_batches(cf_data, tmp_path):
    """--within-state-weight: batches of whole states (about --batch-size transitions), the
    within-state loss logged per epoch, the setting and the states per batch in the config."""
    from mpa.method.data import load_counterfactual, state_table

    out = tmp_path / "value-ws"
    args = ["train", "value", "--data", str(cf_data), "--out", str(out), "--epochs", "2", "--batch-size", "40"]
    r = CliRunner().invoke(app, [*args, "--within-state-weight", "1"])
    assert r.exit_code == 0, r.output
    training = json.loads((out / "config.json").read_text())["training"]
    st = load_counterfactual([cf_data])["state"]
    assert training["within_state_weight"] == 1.0
    assert training["states_per_batch"] == max(1, round(40 * len(state_table(st)) / len(st)))
    assert all(row["within_state"] > 0 for row in training["history"])
    r = CliRunner().invoke(app, [*args, "--within-state-weight", "-1", "--no-resume"])
    assert r.exit_code == 2 and "--within-state-weight" in r.output and "Traceback" not in r.output


def test_the_base_if_safe_target_is_the_base_plan_where_that_is_safe(cf_data, tmp_path):
    """ad-mlp-cf on ad-mlp's own data with a zero learning rate: the loss is ad-mlp's distance to
    its targets. With ``base-if-safe`` the targets of the states whose base plan is safe are what
    ad-mlp planned there, so the loss is a* 's only on the rest; with a* it is a*'s everywhere."""
    from mpa.method.data import load_counterfactual, per_state
    from mpa.method.train import train_baseline

    table = per_state(load_counterfactual([cf_data]), np.array([1.0, 1.0, 20.0, 1.0]))
    assert table["base_safe"].any()
    losses = {}
    for target in ("a-star", "base-if-safe"):
        cfg = TrainConfig(epochs=1, batch_size=16, lr=0.0)
        info = train_baseline("ad-mlp-cf", [cf_data], tmp_path / target, cfg, device="cpu", target=target)
        assert info["target"] == target
        losses[target] = info["history"][0]["l2"]
    moved = np.abs(table["best"] - table["base_plan"]).max((1, 2)) > 1e-3
    assert losses["a-star"] > 0.1 and (table["base_safe"] & moved).any()
    # here every state's base plan is safe: the targets are ad-mlp's own plans (as stored, to
    # float precision of the re-rendered inputs), a* is metres away
    assert table["base_safe"].all() and losses["base-if-safe"] < 0.05 < 1.0 < losses["a-star"]
    with pytest.raises(InputError, match="imitation target"):
        train_baseline("ad-mlp-cf", [cf_data], tmp_path / "x", TrainConfig(epochs=1), device="cpu", target="best")


@pytest.mark.parametrize(
    "name,plain,base", [("bc-safe-anchored", "bc-safe", "ltf"), ("ad-mlp-cf-anchored", "ad-mlp-cf", "ad-mlp")]
)
def test_an_anchored_baseline_is_its_plain_one_with_the_base_if_safe_target(cf_data, tmp_path, name, plain, base):
    from mpa.method.train import train_baseline

    cfg = TrainConfig(epochs=1, lr=0.0)
    info = train_baseline(name, [cf_data], tmp_path / "a", cfg, device="cpu")
    assert info["target"] == "base-if-safe" and Path(info["fine_tuned_from"]).name == base
    default = train_baseline(plain, [cf_data], tmp_path / "b", cfg, device="cpu")
    assert default["target"] == "a-star" and Path(default["fine_tuned_from"]).name == base
    forced = train_baseline(plain, [cf_data], tmp_path / "c", cfg, device="cpu", target="base-if-safe")
    assert forced["states"] == info["states"]  # the same states: the name only sets the default target
    # and the same model: with a zero learning rate both are the base policy
    assert (tmp_path / "a" / "model.safetensors").read_bytes() == (tmp_path / "c" / "model.safetensors").read_bytes()


def test_the_loss_curve_plots_every_logged_component_on_a_log_axis(tmp_path):
    """loss.png, beside every checkpoint: a line per logged component with the history's values
    over its epochs (a zero clipped at 1e-4 for the log axis), and a real PNG on disk."""
    import cv2

    from mpa.training import loss_curve_figure, loss_curve_png

    history = [
        {"epoch": 1, "loss": 2.0, "q_route": 0.5, "q_collision": 1.0},
        {"epoch": 2, "loss": 1.0, "q_route": 0.25, "q_collision": 0.0},
        {"epoch": 3, "loss": 0.5, "q_route": 0.125, "q_collision": 0.5},
    ]
    fig = loss_curve_figure(history, "value")
    (ax,) = fig.axes
    assert ax.get_yscale() == "log" and ax.get_xlabel() == "epoch" and "value" in ax.get_title()
    lines = {line.get_label(): line for line in ax.get_lines()}
    assert list(lines) == ["loss", "q_route", "q_collision"]
    np.testing.assert_array_equal(lines["loss"].get_xdata(), [1, 2, 3])
    np.testing.assert_allclose(lines["q_route"].get_ydata(), [0.5, 0.25, 0.125])
    np.testing.assert_allclose(lines["q_collision"].get_ydata(), [1.0, 1e-4, 0.5])
    loss_curve_png(history, tmp_path / "loss.png", "value")
    img = cv2.imread(str(tmp_path / "loss.png"))
    assert img is not None and img.shape[:2] == (300, 520) and img.std() > 10
    loss_curve_png([], tmp_path / "empty.png", "nothing trained")  # an empty history: axes, no lines
    assert cv2.imread(str(tmp_path / "empty.png")) is not None
