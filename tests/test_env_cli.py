import json
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

from mpa.errors import InputError
from mpa.scene.catalog import resolve_scene
from mpa.scene.io import load_scene
from mpa.sim.env import ClosedLoopEnv
from mpa.sim.observers import BEVRasterObserver

HUGSIM_INFO_KEYS = {
    "ego_pos",
    "ego_rot",
    "ego_velo",
    "ego_steer",
    "accelerate",
    "steer_rate",
    "timestamp",
    "command",
    "ego_box",
    "obj_boxes",
    "rc",
    "collision",
}


def test_env_api_and_info_keys():
    env = ClosedLoopEnv(load_scene(resolve_scene("straight_lead")))
    obs, info = env.reset(seed=0)
    assert HUGSIM_INFO_KEYS <= set(info)
    assert env.observation_space.contains(obs)
    plan = np.stack([np.arange(1, 7) * 4.0, np.zeros(6)], -1)
    obs, reward, terminated, truncated, info = env.step(plan)
    assert isinstance(reward, float) and not terminated and not truncated
    assert info["timestamp"] == 0.25 and info["rewards"].shape == (4,)
    assert len(info["ego_box"]) == 7 and all(len(b) == 7 for b in info["obj_boxes"])
    with pytest.raises(InputError):
        env.step(np.full((6, 2), np.nan))


def test_env_control_mode_and_bev_observer():
    env = ClosedLoopEnv(
        load_scene(resolve_scene("intersection_left")), observer=BEVRasterObserver(64, 0.5), action_mode="control"
    )
    obs, info = env.reset(seed=1)
    assert obs.shape == (6, 64, 64) and obs[0].sum() > 0 and obs[1].sum() > 0 and obs[5].sum() > 0
    assert (obs[1] <= obs[0]).mean() > 0.95  # lane centre lines lie on the drivable area
    obs, *_ = env.step({"acc": 1.0, "steer_rate": 0.0})
    assert env.observation_space.contains(obs)
    assert isinstance(env, gym.Env)


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "mpa.cli", *args], capture_output=True, text=True, timeout=300)


def test_cli_contract(tmp_path):
    res = run_cli("scenes", "list", "--json")
    assert res.returncode == 0, res.stderr
    scenes = json.loads(res.stdout)
    assert {"straight_lead", "intersection_left"} <= {s["id"] for s in scenes}
    assert all(set(s) == {"id", "split", "path", "built"} for s in scenes)
    out = tmp_path / "ep"
    res = run_cli(
        "sim",
        "run",
        "--scene",
        scenes[0]["path"],
        "--agent",
        "route-follower",
        "--seed",
        "3",
        "--out",
        str(out),
        "--export-hugsim",
        "--max-steps",
        "40",
    )
    assert res.returncode == 0, res.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    keys = {"rc", "nc", "dac", "ttc", "com", "hdscore", "scoring_seconds"}
    assert set(metrics) == keys - {"scoring_seconds"} | {
        "scene",
        "agent",
        "seed",
        "steps",
        "termination",
        "wall_seconds",
    }
    assert 0 < metrics["wall_seconds"] < 600
    assert json.loads(res.stdout) == metrics and metrics["seed"] == 3 and metrics["agent"] == "route-follower"
    assert (out / "frames.csv").is_file() and (out / "episode.png").is_file()
    ours = json.loads(run_cli("score", str(out), "--json").stdout)
    theirs = json.loads(run_cli("score", "--hugsim", str(out / "hugsim"), "--json").stdout)
    assert set(ours) == keys
    for k in keys - {"scoring_seconds"}:
        assert ours[k] == pytest.approx(metrics[k]) and theirs[k] == pytest.approx(metrics[k])


def test_cli_bad_input_exits_with_a_message(tmp_path):
    res = run_cli("score", str(tmp_path), "--json")
    assert res.returncode == 2 and "record.json" in res.stderr
    res = run_cli("sim", "run", "--scene", str(tmp_path / "nope"), "--out", str(tmp_path / "o"))
    assert res.returncode == 2 and "nope" in res.stderr
    res = run_cli("sim", "run", "--agent", "teleporter", "--out", str(tmp_path / "o"))
    assert res.returncode == 2 and "teleporter" in res.stderr


def test_env_passes_gymnasium_checker():
    import warnings

    from gymnasium.utils.env_checker import check_env

    env = ClosedLoopEnv(load_scene(resolve_scene("straight_lead")))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unbounded Box warnings: positions have no natural bound
        check_env(env, skip_render_check=True)


def test_episode_png_is_written_and_not_blank(tmp_path):
    import cv2

    from mpa.config import SimConfig
    from mpa.episodes.runner import run_episode
    from mpa.records.figures import render_episode_png
    from mpa.registry import make_agent

    scene = load_scene(resolve_scene("intersection_left"))
    rec = run_episode(scene, make_agent("route-follower"), seed=0, config=SimConfig(max_steps=30))
    img = cv2.imread(str(render_episode_png(rec, scene, tmp_path / "e.png")))
    assert img is not None and img.shape[0] > 200 and img.std() > 10


def test_env_with_camera_observations_like_hugsim():
    from mpa.render.observer import CameraObserver
    from mpa.render.splats import Semantic

    env = ClosedLoopEnv(load_scene(resolve_scene("straight_lead")), observer=CameraObserver(48, 80))
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"rgb", "semantic", "depth"} and len(obs["rgb"]) == 6
    assert env.observation_space.contains(obs)
    front = obs["semantic"]["CAM_FRONT"]
    assert (front[-5:] == Semantic.ROAD).mean() > 0.5  # the road is in front of the ego
    assert (front[:3] == Semantic.SKY).mean() > 0.2 or (front[:3] == Semantic.BUILDING).mean() > 0.2
    assert obs["depth"]["CAM_FRONT"][-1].mean() < obs["depth"]["CAM_FRONT"][30].mean()  # near ground is closer
    obs2, *_ = env.step(np.stack([np.arange(1, 7) * 4.0, np.zeros(6)], -1))
    assert not np.array_equal(obs["rgb"]["CAM_FRONT"], obs2["rgb"]["CAM_FRONT"])  # the view moved
