"""On-policy counterfactual data (``states="agent"``): the states are the agent's own closed-loop
drive (checked against the episode runner's record of the same agent and seed), the transitions
are the candidates it ranked there, and their returns are the simulator's (checked against the
oracle's independent rollout at the first state)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from mpa.counterfactual.generate import GenerateConfig, _jsonable, generate
from mpa.counterfactual.onpolicy import AGENT_MODE, BASE_MODE, candidates_with_base
from mpa.counterfactual.oracle import oracle_q
from mpa.counterfactual.shards import load_shards
from mpa.episodes.runner import run_episode
from mpa.errors import InputError
from mpa.registry import make_agent
from mpa.scene.catalog import resolve_scene
from mpa.scene.io import load_scene
from mpa.sim.engine import Engine

STRAIGHT = resolve_scene("straight_lead")


def _generate(tmp_path, agent: str, stride: int, seed: int = 3):
    cfg = GenerateConfig(base=agent, states="agent", horizon=4, frame_stride=stride, image_hw=(24, 42), seed=seed)
    generate([STRAIGHT], tmp_path / "cf", cfg, make_agent=make_agent)
    return cfg, load_shards(tmp_path / "cf")


def test_candidates_with_base_adds_the_base_plan_only_when_missing():
    rng = np.random.default_rng(0)
    cands, base = rng.normal(size=(5, 6, 2)), rng.normal(size=(6, 2))
    plans, modes = candidates_with_base(cands, base)
    assert plans.shape == (6, 6, 2) and np.array_equal(plans[-1], base)
    assert [tuple(m) for m in modes] == [(AGENT_MODE, k) for k in range(5)] + [BASE_MODE]
    cands[2] = base  # the agent ranks its base plan itself (MPA with the margin)
    plans, modes = candidates_with_base(cands, base)
    assert plans.shape == (5, 6, 2) and [tuple(m) for m in modes] == [(AGENT_MODE, k) for k in range(5)]


def test_states_are_the_agents_own_drive_and_returns_the_simulators(tmp_path):
    agent, stride, seed = "oracle:ad-mlp", 10, 3
    cfg, d = _generate(tmp_path, agent, stride, seed)
    rec = run_episode(load_scene(STRAIGHT), make_agent(agent, seed=seed), seed=seed)
    frames = np.arange(0, rec.num_steps, stride)
    per_state = np.unique(d["frame"][np.unique(d["state"], return_index=True)[1]])
    np.testing.assert_array_equal(per_state, frames)  # a state every `stride` steps of the whole episode
    np.testing.assert_allclose(d["state_ego"], rec.arrays.ego_state[frames], atol=1e-5)
    for i, f in enumerate(frames):  # the candidates the agent ranked at that step, then its base plan
        mine = d["state"] == i
        k = len(rec.arrays.candidates[f])  # 21 noisy augmentations: none is the base plan exactly
        np.testing.assert_allclose(d["plan"][mine][:k], rec.arrays.candidates[f], atol=1e-5)
        np.testing.assert_allclose(d["plan"][mine][k], d["base_plan"][mine][0])
        assert mine.sum() == k + 1 and tuple(d["mode"][mine][k]) == BASE_MODE
        totals = d["returns"][mine] @ np.asarray(cfg.weights)
        np.testing.assert_allclose(d["best"][mine][0], d["plan"][mine][np.argmax(totals)])
    # the returns at the first state: the oracle's own rollout of the same plans
    engine = Engine(load_scene(STRAIGHT))
    first = d["state"] == 0
    q = oracle_q(engine, engine.reset(1, seed=seed), d["plan"][first].astype(float), cfg.horizon, cfg.gamma)
    np.testing.assert_allclose(d["returns"][first], q, atol=1e-4)
    disc = cfg.gamma ** np.arange(cfg.horizon)
    np.testing.assert_allclose(d["returns"], np.einsum("t,ntp->np", disc, d["rewards"]), atol=1e-5)
    assert np.array_equal(d["collided"], (d["rewards"][:, :, 2] < 0).any(1))
    assert json.loads((tmp_path / "cf" / "settings.json").read_text())["settings"]["states"] == "agent"


@pytest.mark.slow
def test_an_mpa_agent_in_the_papers_configuration_gets_its_base_plan_added(tmp_path):
    agent = "mpa:ad-mlp+paper+k=4"
    cfg, d = _generate(tmp_path, agent, stride=25)
    rec = run_episode(load_scene(STRAIGHT), make_agent(agent, seed=3), seed=3)
    frames = np.arange(0, rec.num_steps, 25)
    for i, f in enumerate(frames):
        mine = d["state"] == i
        assert mine.sum() == 5  # 4 adapter samples and the base plan
        np.testing.assert_allclose(d["plan"][mine][:4], rec.arrays.candidates[f], atol=1e-5)
        np.testing.assert_allclose(d["plan"][mine][4], d["base_plan"][mine][0])
        assert tuple(d["mode"][mine][4]) == BASE_MODE
    assert d["state_images"].shape[1:] == (6, 24, 42, 3) and d["state_images"].any()  # the Q model's cameras


def test_settings_and_bad_input(tmp_path):
    assert "states" not in _jsonable(GenerateConfig())  # teacher-forced datasets of before stay valid
    assert _jsonable(GenerateConfig(states="agent"))["states"] == "agent"
    with pytest.raises(InputError, match="states"):
        GenerateConfig(states="dagger")
    cmd = [sys.executable, "-m", "mpa.cli", "counterfactual", "generate", "--split", "demo", "--out", str(tmp_path)]
    proc = subprocess.run([*cmd, "--states", "mine"], capture_output=True, text=True)
    assert proc.returncode == 2 and "states" in proc.stderr and "Traceback" not in proc.stderr
