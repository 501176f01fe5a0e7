"""The HUGSIM pipe protocol against mock peers, both directions."""

import threading

import numpy as np
import pytest

from mpa.bridge.hugsim_client import ExternalHugsimPolicy, InfoCruisePolicy, serve_hugsim
from mpa.bridge.pipes import DONE, PipeTimeout, ego_plan_to_hugsim, hugsim_plan_to_ego, make_pipes, receive, send


def test_frame_conversion_round_trip():
    plan = np.array([[4.0, 1.0], [8.0, 2.5]])
    h = ego_plan_to_hugsim(plan)
    np.testing.assert_allclose(h, [[-1.0, 4.0], [-2.5, 8.0]])  # x right, y forward
    np.testing.assert_allclose(hugsim_plan_to_ego(h), plan)


def _info(v=6.0, boxes=()):
    return {
        "ego_pos": [0.0, 0.0, 0.0],
        "ego_rot": [0.0, 0.0, 0.0],
        "ego_velo": v,
        "timestamp": 0.0,
        "obj_boxes": list(boxes),
        "ego_box": [0.0, 0.0, 0.0, 1.6, 3.0, 1.5, 0.0],
    }


def test_serve_hugsim_against_a_mock_simulator(tmp_path):
    obs_pipe, plan_pipe = make_pipes(tmp_path)
    result = {}
    server = threading.Thread(
        target=lambda: result.setdefault("sent", serve_hugsim(InfoCruisePolicy(), tmp_path, timeout=120))
    )
    server.start()
    plans = []
    for boxes in ((), ([12.0, 0.0, 0.0, 1.8, 4.5, 1.6, 0.0],)):
        send(obs_pipe, ({"rgb": {}}, _info(boxes=boxes)), timeout=120)  # what HUGSIM's closed_loop.py writes
        plans.append(receive(plan_pipe, timeout=120))
    send(obs_pipe, DONE, timeout=120)
    server.join(120)
    assert result["sent"] == 2
    free, blocked = (np.asarray(p) for p in plans)
    assert free.shape == (6, 2) and np.allclose(free[:, 0], 0.0) and np.all(np.diff(free[:, 1]) > 0)  # forward = +y
    assert blocked[-1, 1] < free[-1, 1]  # slows down behind the box


def test_external_policy_drives_our_env_through_a_mock_client(tmp_path):
    from mpa.scene.catalog import resolve_scene
    from mpa.scene.io import load_scene
    from mpa.sim.env import ClosedLoopEnv

    obs_pipe, plan_pipe = make_pipes(tmp_path)
    stop = threading.Event()
    seen = []

    def client():  # an AD client in HUGSIM's protocol: constant 4 m / 0.5 s forward plan
        while not stop.is_set():
            msg = receive(obs_pipe, timeout=120)
            if msg == DONE:
                return
            seen.append(sorted(msg[1]))
            send(plan_pipe, np.stack([np.zeros(6), np.arange(1, 7) * 4.0], -1), timeout=120)

    env = ClosedLoopEnv(load_scene(resolve_scene("straight_lead")))
    obs, info = env.reset(seed=0)
    # generous upper bounds: a cold CI run compiles the numba kernels during the first steps
    policy = ExternalHugsimPolicy(tmp_path, timeout=120)
    t = threading.Thread(target=client)
    t.start()
    x0 = info["ego_pos"][0]
    for _ in range(4):
        obs, _, term, trunc, info = env.step(policy.plan(obs, info))
    policy.close()
    t.join(120)
    assert info["ego_pos"][0] > x0 + 6.0 and abs(info["ego_pos"][1] - (-1.75)) < 0.3
    assert {"ego_pos", "ego_rot", "ego_velo", "obj_boxes", "command"} <= set(seen[0])


def test_missing_peer_times_out_instead_of_hanging(tmp_path):
    obs_pipe, plan_pipe = make_pipes(tmp_path)
    with pytest.raises(PipeTimeout):
        send(obs_pipe, ("obs", {}), timeout=0.3)
    with pytest.raises(PipeTimeout):
        receive(plan_pipe, timeout=0.3)
    policy = ExternalHugsimPolicy(tmp_path, timeout=0.3)
    with pytest.raises(PipeTimeout):
        policy.plan({}, _info())


def test_peer_closing_without_a_message_is_an_error(tmp_path):
    import os

    from mpa.bridge.pipes import PeerClosed

    obs_pipe, _ = make_pipes(tmp_path)

    def closer():
        fd = None
        for _ in range(200):
            try:
                fd = os.open(obs_pipe, os.O_WRONLY | os.O_NONBLOCK)
                break
            except OSError:
                import time

                time.sleep(0.01)
        os.write(fd, b"\x80\x04partial")  # a truncated pickle, then hang up
        os.close(fd)

    t = threading.Thread(target=closer)
    t.start()
    with pytest.raises(PeerClosed):
        receive(obs_pipe, timeout=5)
    t.join(5)


def test_info_policy_rejects_missing_keys():
    from mpa.errors import InputError

    with pytest.raises(InputError, match="ego_velo"):
        InfoCruisePolicy().plan({}, {"ego_pos": [0, 0, 0], "ego_rot": [0, 0, 0], "timestamp": 0.0, "obj_boxes": []})


def test_cli_serve_hugsim_times_out_with_a_message(tmp_path):
    import subprocess
    import sys

    res = subprocess.run(
        [sys.executable, "-m", "mpa.cli", "agent", "serve-hugsim", "--output", str(tmp_path), "--timeout", "0.5"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 2 and "obs_pipe" in res.stderr


def test_learned_policy_answers_hugsim_observations(tmp_path):
    from mpa.policies.agent import HugsimObsPolicy
    from mpa.policies.models import make_policy
    from mpa.render.cameras import NUSCENES_RIG

    pol = HugsimObsPolicy(make_policy("ltf", image_hw=(24, 42)).eval())
    obs = {"rgb": {c.name: np.full((90, 160, 3), 120, np.uint8) for c in NUSCENES_RIG}}
    info = {**_info(), "command": 2, "accelerate": 0.0}
    obs_pipe, plan_pipe = make_pipes(tmp_path)
    t = threading.Thread(target=lambda: serve_hugsim(pol, tmp_path, timeout=120))
    t.start()
    for k in range(3):
        send(obs_pipe, (obs, {**info, "timestamp": 0.25 * k, "ego_pos": [2.0 * k, 0.0, 0.0]}), timeout=120)
        plan = np.asarray(receive(plan_pipe, timeout=120))
        assert plan.shape == (6, 2) and np.all(np.isfinite(plan))
    send(obs_pipe, DONE, timeout=120)
    t.join(120)
    from mpa.errors import InputError

    with pytest.raises(InputError, match="missing cameras"):
        pol.plan({"rgb": {}}, {**info, "timestamp": 9.0})
    with pytest.raises(InputError, match="command"):
        pol.plan(obs, {k: v for k, v in info.items() if k != "command"})
