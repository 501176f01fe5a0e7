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


# ------------------------------------------------------------------ pipe security (issue 14, item 3)
def _fifo(path, mode):
    import os

    os.mkfifo(path)
    os.chmod(path, mode)  # chmod, not mkfifo's mode: the umask must not change the test
    return path


@pytest.mark.parametrize("mode", [0o666, 0o620, 0o602, 0o660])
def test_pre_existing_pipe_writable_by_others_is_refused(tmp_path, mode):
    from mpa.bridge.pipes import UnsafePipe

    _fifo(tmp_path / "obs_pipe", mode)
    with pytest.raises(UnsafePipe, match=f"obs_pipe: unsafe pipe: mode {mode:04o} is writable by group or others"):
        make_pipes(tmp_path)
    with pytest.raises(UnsafePipe, match="writable by group or others"):
        receive(tmp_path / "obs_pipe", timeout=0.2)  # the helpers check at every open, too


def test_regular_file_or_symlink_in_place_of_a_pipe_is_refused(tmp_path):
    import os

    from mpa.bridge.pipes import UnsafePipe

    (tmp_path / "obs_pipe").write_bytes(b"\x80\x04K\x01.")
    os.chmod(tmp_path / "obs_pipe", 0o600)
    with pytest.raises(UnsafePipe, match="obs_pipe: unsafe pipe: is a regular file, not a named pipe"):
        make_pipes(tmp_path)
    with pytest.raises(UnsafePipe, match="regular file"):
        receive(tmp_path / "obs_pipe", timeout=0.2)
    elsewhere = tmp_path / "private"
    elsewhere.mkdir(mode=0o700)
    _fifo(elsewhere / "real", 0o600)  # even a symlink to a pipe of ours is refused (lstat)
    d = tmp_path / "d"
    d.mkdir(mode=0o700)
    os.symlink(elsewhere / "real", d / "plan_pipe")
    with pytest.raises(UnsafePipe, match="plan_pipe: unsafe pipe: is a symlink"):
        make_pipes(d)
    d2 = tmp_path / "d2"
    d2.mkdir(mode=0o700)
    os.symlink(tmp_path / "missing", d2 / "obs_pipe")  # a dangling symlink: mkfifo must not follow it
    with pytest.raises(UnsafePipe, match="obs_pipe: unsafe pipe: is a symlink"):
        make_pipes(d2)
    assert not (tmp_path / "missing").exists()
    (d2 / "obs_pipe").unlink()
    os.mkdir(d2 / "obs_pipe")
    with pytest.raises(UnsafePipe, match="is a folder"):
        make_pipes(d2)


@pytest.mark.parametrize("mode", [0o777, 0o770, 0o702])
def test_folder_writable_by_others_and_not_sticky_is_refused(tmp_path, mode):
    import os

    from mpa.bridge.pipes import UnsafePipe

    d = tmp_path / "shared"
    d.mkdir()
    os.chmod(d, mode)
    with pytest.raises(UnsafePipe, match=f"shared: unsafe pipe folder: mode {mode:04o} is writable by group or others"):
        make_pipes(d)
    assert not (d / "obs_pipe").exists()  # refused before anything was created
    os.chmod(d, mode | 0o1000)  # sticky and ours (like /tmp for its owner): accepted
    obs, plan = make_pipes(d)
    assert oct(obs.stat().st_mode & 0o7777) == "0o600" and oct(plan.stat().st_mode & 0o7777) == "0o600"


@pytest.mark.skipif(not hasattr(__import__("os"), "geteuid") or __import__("os").geteuid() != 0, reason="needs root")
def test_pipe_or_folder_owned_by_another_user_is_refused(tmp_path):
    import os

    from mpa.bridge.pipes import UnsafePipe

    _fifo(tmp_path / "obs_pipe", 0o600)
    os.chown(tmp_path / "obs_pipe", 12345, 12345)
    with pytest.raises(UnsafePipe, match="obs_pipe: unsafe pipe: owned by uid 12345, not by the current user"):
        make_pipes(tmp_path)
    d = tmp_path / "theirs"
    d.mkdir(mode=0o755)
    os.chown(d, 12345, 12345)
    with pytest.raises(UnsafePipe, match="theirs: unsafe pipe folder: owned by uid 12345"):
        make_pipes(d)


def test_ownership_is_checked_against_the_current_user(tmp_path, monkeypatch):
    import os

    from mpa.bridge.pipes import UnsafePipe

    make_pipes(tmp_path)
    monkeypatch.setattr(os, "geteuid", lambda: os.stat(tmp_path).st_uid + 1)  # we are someone else now
    with pytest.raises(UnsafePipe, match="owned by uid"):
        make_pipes(tmp_path)
    with pytest.raises(UnsafePipe, match="owned by uid"):
        send(tmp_path / "obs_pipe", "x", timeout=0.2)


def test_our_pipes_are_0600_whatever_the_umask(tmp_path):
    import os
    import stat

    for umask in (0o000, 0o022, 0o277):
        out = tmp_path / f"u{umask:o}" / "out"
        out.parent.mkdir()
        old = os.umask(umask)
        try:
            obs, plan = make_pipes(out)
        finally:
            os.umask(old)
        for p in (obs, plan):
            st = os.lstat(p)
            assert stat.S_ISFIFO(st.st_mode) and stat.S_IMODE(st.st_mode) == 0o600
        assert stat.S_IMODE(os.stat(out).st_mode) == 0o700
    out = tmp_path / "u0" / "out"
    assert make_pipes(out) == (out / "obs_pipe", out / "plan_pipe")  # our own 0600 pipes are accepted


def test_swap_between_check_and_open_is_caught(tmp_path, monkeypatch):
    import os

    from mpa.bridge import pipes

    obs, _ = make_pipes(tmp_path)
    other = _fifo(tmp_path / "other", 0o600)
    real_verify = pipes.verify_pipe
    monkeypatch.setattr(pipes, "verify_pipe", lambda p: real_verify(other))  # checked one inode ...
    with pytest.raises(pipes.UnsafePipe, match="replaced between check and open"):
        pipes.receive(obs, timeout=0.2)  # ... opened another
    os.unlink(obs)
    os.symlink(other, obs)  # swapped for a symlink after the check: O_NOFOLLOW refuses it
    with pytest.raises(pipes.UnsafePipe, match="became a symlink"):
        pipes.receive(obs, timeout=0.2)


def test_oversized_message_is_refused(tmp_path):
    from mpa.bridge.pipes import MessageTooLarge

    obs_pipe, plan_pipe = make_pipes(tmp_path)
    big = np.zeros(5000)  # ~40 kB pickled
    with pytest.raises(MessageTooLarge, match="exceeds the limit of 1000 bytes"):
        send(obs_pipe, big, timeout=0.2, max_bytes=1000)
    errors = []
    t = threading.Thread(target=lambda: _send_catching(obs_pipe, big, errors))
    t.start()
    with pytest.raises(MessageTooLarge, match="obs_pipe: message exceeds the limit of 1000 bytes"):
        receive(obs_pipe, timeout=30, max_bytes=1000)
    t.join(30)
    send_small = threading.Thread(target=lambda: send(obs_pipe, np.zeros(3), timeout=30))
    send_small.start()
    assert receive(obs_pipe, timeout=30, max_bytes=1000).shape == (3,)  # under the limit: fine
    send_small.join(30)


def _send_catching(path, message, errors):
    try:
        send(path, message, timeout=30)
    except Exception as exc:  # the reader hangs up after the limit: a broken pipe here
        errors.append(exc)


def test_message_naming_a_callable_is_refused_even_from_a_safe_pipe(tmp_path):
    import os
    import pickle

    from mpa.bridge.pipes import UnsafePipe

    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    obs_pipe, _ = make_pipes(tmp_path)

    def writer():
        for _ in range(2000):
            try:
                fd = os.open(obs_pipe, os.O_WRONLY | os.O_NONBLOCK)
                break
            except OSError:
                import time

                time.sleep(0.005)
        os.write(fd, pickle.dumps(({"rgb": {}}, {"x": Evil()})))
        os.close(fd)

    t = threading.Thread(target=writer)
    t.start()
    with pytest.raises(UnsafePipe, match="refusing to load global posix.system"):
        receive(obs_pipe, timeout=30)
    t.join(30)


def test_cli_serve_hugsim_refuses_unsafe_pipes_and_oversized_messages(tmp_path):
    import os

    from typer.testing import CliRunner

    from mpa.cli import app

    runner = CliRunner()
    bad = tmp_path / "bad"
    bad.mkdir(mode=0o700)
    _fifo(bad / "obs_pipe", 0o666)
    res = runner.invoke(app, ["agent", "serve-hugsim", "--output", str(bad), "--timeout", "5"])
    assert res.exit_code == 2 and "obs_pipe: unsafe pipe: mode 0666 is writable by group or others" in res.stderr
    assert "Traceback" not in res.output
    shared = tmp_path / "shared"
    shared.mkdir()
    os.chmod(shared, 0o777)
    res = runner.invoke(app, ["agent", "serve-hugsim", "--output", str(shared), "--timeout", "5"])
    assert res.exit_code == 2 and "unsafe pipe folder" in res.stderr and "not sticky" in res.stderr
    res = runner.invoke(app, ["agent", "serve-hugsim", "--output", str(tmp_path), "--max-message-mb", "0"])
    assert res.exit_code == 2 and "--max-message-mb" in res.stderr
    ok = tmp_path / "ok"
    obs_pipe, _ = make_pipes(ok)
    t = threading.Thread(target=lambda: _send_catching(obs_pipe, ({"rgb": np.zeros(4000)}, _info()), []))
    t.start()
    res = runner.invoke(
        app, ["agent", "serve-hugsim", "--output", str(ok), "--timeout", "30", "--max-message-mb", "0.01"]
    )
    t.join(30)
    assert res.exit_code == 2 and "exceeds the limit of 10485 bytes" in res.stderr, res.output
