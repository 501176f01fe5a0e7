import json

import numpy as np
import pytest
import torch

from mpa.errors import FormatError, InputError
from mpa.policies import features as F
from mpa.policies.dataset import build_dataset, load_dataset
from mpa.policies.models import load_policy, make_policy, save_policy
from mpa.policies.train import TrainConfig, open_loop_l2, train_policy
from mpa.scene.catalog import resolve_scene

HW = (24, 42)


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("data")
    build_dataset([resolve_scene("straight_lead")], out / "train.zarr", HW, stride=3)
    build_dataset([resolve_scene("intersection_left")], out / "val.zarr", HW, stride=3)
    return out


def test_dataset_holds_expert_waypoints_and_aux_truth(tiny_data):
    d = load_dataset(tiny_data / "train.zarr")
    n = len(d["ego"])
    assert n > 10 and d["images"].shape == (n, 6, *HW, 3) and d["target"].shape == (n, 6, 2)
    # the straight demo drives along +x at ~6-8 m/s: waypoints ahead, small lateral
    assert np.all(d["target"][:, :, 0] > 0) and np.abs(d["target"][:, :, 1]).max() < 1.0
    assert np.all(np.diff(d["target"][:, :, 0], axis=1) > 0)
    assert d["bev"].shape[1:] == (6, 32, 32) and d["bev"][:, 0].mean() > 0.05  # drivable area seen
    assert (d["agents"][:, :, 6] > 0).any()  # the lead car is detected
    assert d["images"].std() > 10  # rendered, not blank
    assert d["attrs"]["samples"] == n


@pytest.mark.parametrize("name", ["ad-mlp", "ltf", "vad"])
def test_training_reduces_the_loss_and_round_trips(name, tiny_data, tmp_path):
    info = train_policy(
        name,
        tiny_data / "train.zarr",
        tmp_path / name,
        TrainConfig(epochs=4, batch_size=16, lr=2e-3, seed=0),
        tiny_data / "val.zarr",
    )
    hist = info["history"]
    assert hist[-1]["l2"] < hist[0]["l2"]
    assert (tmp_path / name / "loss.png").stat().st_size > 1000
    pol = load_policy(tmp_path / name)
    d = load_dataset(tiny_data / "train.zarr")
    a = pol.predict(d["images"][:4], d["ego"][:4])
    assert a.shape == (4, 6, 2) and np.all(np.isfinite(a))
    again = train_policy(
        name, tiny_data / "train.zarr", tmp_path / f"{name}_2", TrainConfig(epochs=4, batch_size=16, lr=2e-3, seed=0)
    )
    assert again["history"][-1]["l2"] == pytest.approx(hist[-1]["l2"], rel=1e-5)  # same seed, same numbers
    z = pol.encode(torch.as_tensor(d["images"][:2]), torch.as_tensor(d["ego"][:2]))
    assert z.shape == (2, pol.cfg.latent_dim)
    l2 = open_loop_l2(pol, d)
    assert l2.shape == (6,) and l2[-1] >= l2[0]


def test_bad_checkpoints_and_inputs(tmp_path):
    pol = make_policy("ltf", image_hw=HW)
    save_policy(pol, tmp_path / "ltf")
    cfg = json.loads((tmp_path / "ltf" / "config.json").read_text())
    cfg["config"]["width"] = 32
    (tmp_path / "ltf" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(FormatError, match="does not match the config"):
        load_policy(tmp_path / "ltf")
    save_policy(make_policy("ad-mlp"), tmp_path / "mlp")
    cfg = json.loads((tmp_path / "mlp" / "config.json").read_text())
    cfg["config"]["name"] = "vad"
    (tmp_path / "mlp" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(FormatError):
        load_policy(tmp_path / "mlp")
    with pytest.raises(FormatError, match="config.json"):
        load_policy(tmp_path / "nothing")
    with pytest.raises(InputError, match="images must be"):
        pol.predict(np.zeros((1, 6, 10, 10, 3), np.uint8), np.zeros((1, F.EGO_DIM), np.float32))
    with pytest.raises(InputError, match="ego features"):
        pol.predict(np.zeros((1, 6, *HW, 3), np.uint8), np.zeros((1, 3), np.float32))


def test_policy_agent_drives_closed_loop(tiny_data, tmp_path):
    from mpa.config import SimConfig
    from mpa.episodes.runner import run_episode
    from mpa.policies.agent import PolicyAgent
    from mpa.scene.io import load_scene

    train_policy("ad-mlp", tiny_data / "train.zarr", tmp_path / "m", TrainConfig(epochs=3, batch_size=16, seed=0))
    agent = PolicyAgent(load_policy(tmp_path / "m"))
    rec = run_episode(load_scene(resolve_scene("straight_lead")), agent, seed=0, config=SimConfig(max_steps=20))
    assert rec.num_steps == 20 or rec.meta["termination"] != "running"
    assert rec.arrays.ego_state[-1, 0] > rec.arrays.ego_state[0, 0] + 5.0  # it drives forward


def test_constant_training_features_do_not_explode_at_deployment():
    pol = make_policy("ad-mlp")
    ego = np.random.default_rng(0).normal(size=(100, F.EGO_DIM)).astype(np.float32)
    ego[:, 3] = 11.1  # the train town's speed limit never varies
    pol.set_normalizer(ego, np.ones((100, 6, 2)))
    assert float(pol.ego_std[3]) == 1.0
    other_town = ego[:1].copy()
    other_town[0, 3] = 13.9
    z = pol._ego(torch.as_tensor(other_town))
    assert float(z.abs().max()) < 10.0
