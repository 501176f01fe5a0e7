"""Viewer: scene-layer builders, replay index, live/CLI equivalence, rerun export, and a
headless-Chromium test of the running app."""

import contextlib
import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mpa.config import SimConfig
from mpa.episodes.runner import SelectionConfig, run_episode
from mpa.metrics.hugsim import score_episode
from mpa.registry import make_agent
from mpa.scene.catalog import resolve_scene
from mpa.scene.io import load_scene
from mpa_viz import layers
from mpa_viz.frames import ReplayIndex
from mpa_viz.live import LiveSession


class FakeScene:
    """Records what the layer builders add (name -> kwargs)."""

    def __init__(self):
        self.nodes = {}

    def __getattr__(self, method):
        if not method.startswith("add_"):
            raise AttributeError(method)

        def add(name, *args, **kwargs):
            self.nodes[name] = (method, args, kwargs)

        return add


class FakeServer:
    def __init__(self):
        self.scene = FakeScene()

    def atomic(self):
        import contextlib

        return contextlib.nullcontext()


@pytest.fixture(scope="module")
def demo():
    return load_scene(resolve_scene("straight_lead"))


def test_score_colors_run_red_to_green():
    c = layers.score_colors(np.array([0.0, 0.5, 1.0]))
    assert tuple(c[0]) == (255, 0, 38) and c[2][1] == 255 and c[2][0] == 0
    assert layers.score_colors(np.array([2.0, 2.0])).shape == (2, 3)


def test_layer_builders_name_their_nodes(demo):
    srv = FakeServer()
    layers.add_static_scene(srv, demo)
    assert {"/world/splats", "/world/lanes", "/world/route"} <= set(srv.scene.nodes)
    method, _, kw = srv.scene.nodes["/world/splats"]
    preview = layers.SPLAT_LEVELS["preview"]
    assert method == "add_gaussian_splats" and kw["covariances"].shape == (preview, 3, 3) and len(demo.splats) > preview
    layers.add_static_scene(srv, demo, splats="full")
    assert srv.scene.nodes["/world/splats"][2]["covariances"].shape == (len(demo.splats), 3, 3)
    kept = layers.preview_splats(demo.splats, 10)  # the largest footprints, in their order
    size = demo.splats.opacity.reshape(-1) * np.abs(demo.splats.scales).max(-1)
    assert sorted(np.round(kept.opacity.reshape(-1) * np.abs(kept.scales).max(-1), 12)) == sorted(
        np.round(np.sort(size)[-10:], 12)
    )
    live = LiveSession(demo)
    frame = live.step()
    layers.draw_frame(srv, frame)
    names = set(srv.scene.nodes)
    assert {"/episode/ego", "/episode/plans/base", "/episode/plans/candidates", "/episode/plans/chosen"} <= names
    assert len([n for n in names if n.startswith("/episode/agents/")]) == demo.num_agents
    segs = srv.scene.nodes["/episode/plans/candidates"][1][0]
    assert segs.shape == (21 * 6, 2, 3)


def test_replay_index_scrubs_and_keeps_running_metrics(tmp_path, demo):
    rec = run_episode(
        demo,
        make_agent("route-follower"),
        seed=0,
        config=SimConfig(max_steps=40),
        selection=SelectionConfig(candidates=True),
    )
    idx = ReplayIndex(rec)
    assert len(idx) == rec.num_steps == 40
    assert idx.frame_at_time(2.6) == 10 and idx.frame_at_time(-1) == 0 and idx.frame_at_time(1e3) == 39
    f = idx.frame(39)
    assert f.candidates_world.shape == (21, 7, 2) and f.trail.shape == (40, 2)
    assert f.metrics["hdscore"] == pytest.approx(rec.meta["metrics"]["hdscore"], abs=1e-9)
    assert f.metrics["nc"] == pytest.approx(rec.meta["metrics"]["nc"], abs=1e-9)
    w = idx.frame(5, weights=[0, 0, 1, 0])
    np.testing.assert_allclose(w.totals, w.q[:, 2])
    with pytest.raises(IndexError):
        idx.frame(40)


def test_viewer_driven_episode_equals_the_cli_episode(tmp_path, demo):
    live = LiveSession(demo, seed=3, mode="oracle", max_steps=50)
    while not live.done:
        live.step()
    viewer = live.record()
    out = tmp_path / "cli"
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "mpa.cli",
            "sim",
            "run",
            "--scene",
            "straight_lead",
            "--seed",
            "3",
            "--select",
            "oracle",
            "--candidates",
            "--max-steps",
            "50",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr
    from mpa.records.episode import EpisodeRecord

    cli = EpisodeRecord.load(out)
    assert cli.num_steps == viewer.num_steps
    shown = viewer.arrays.as_dict()
    for key, value in cli.arrays.as_dict().items():
        np.testing.assert_array_equal(value, shown[key], err_msg=key)


def test_changing_weights_reranks_the_current_candidates(demo):
    live = LiveSession(demo)
    f = live.step()
    before = f.best
    live.set_weights([0.0, 0.0, 1.0, 5.0], [True, True, True, True])
    np.testing.assert_allclose(f.totals, f.q @ np.array([0.0, 0.0, 1.0, 5.0]))
    live.set_weights([1.0, 1.0, 1.0, 1.0], [False, True, True, True])
    np.testing.assert_allclose(f.totals, f.q @ np.array([0.0, 1.0, 1.0, 1.0]))
    assert live.driver.selection.enabled == (False, True, True, True)
    del before


def test_rerun_export_verifies(tmp_path, demo):
    from mpa.records.rerun_export import write_rrd

    rec = run_episode(
        demo,
        make_agent("route-follower"),
        seed=0,
        config=SimConfig(max_steps=8),
        selection=SelectionConfig(candidates=True),
    )
    path = write_rrd(rec, tmp_path / "e.rrd", demo, (24, 40))
    rerun = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    res = subprocess.run([rerun, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    printed = subprocess.run([rerun, "rrd", "print", str(path)], capture_output=True, text=True, timeout=120).stdout
    for entity in ("/world/ego", "/world/candidates", "/cameras/CAM_FRONT", "/metrics/nc"):
        assert entity in printed


@contextlib.contextmanager
def _live_app(tmp_path, steps: int):
    """A viewer on a real viser server, live on straight_lead after ``steps`` steps."""
    import viser

    from mpa_viz.app import ViewerApp

    server = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    try:
        app = ViewerApp(server, tmp_path / "exports")
        app.load_live("straight_lead")
        for _ in range(steps):
            app.step()
        yield app
    finally:
        server.stop()


def test_export_stays_in_the_output_folder_and_scores_like_hugsim(tmp_path, demo):
    from mpa.records.hugsim_format import episode_from_hugsim

    with _live_app(tmp_path, steps=5) as app:
        paths = app.export()
        assert all((tmp_path / "exports") in p.resolve().parents for p in paths.values())
        row = json.loads(paths["json"].read_text())
        theirs = score_episode(episode_from_hugsim(paths["pkl"].parent)).as_dict()
        assert theirs == pytest.approx({k: row[k] for k in theirs})
        assert (paths["json"].parent / "record.json").is_file()  # the same episode folder as `mpa sim run`
        assert paths["csv"].read_text().count("\n") == 1 + 6  # header + the first step and 5 more
        app.guarded(lambda: app.open_record(str(tmp_path / "missing")))
        assert "Error" in app.status.content  # a message, not a dead server


def test_replay_shows_the_cameras_of_the_scrubbed_frame(tmp_path, demo):
    """Replay renders the six views from the splats at the frame's poses, the same images as
    live at that step."""
    from mpa.geometry import Box
    from mpa_viz.app import CAMERA_HW

    with _live_app(tmp_path, steps=6) as app:
        live_views = {name: np.asarray(h.image).copy() for name, h in app.cam_images.items()}
        paths = app.export()
        app.open_record(paths["json"].parent)
        assert app.record_path.value == str(paths["json"].parent)  # the box names what is open
        assert r"route-follower / straight\_lead / seed 0" in app.status.content  # markdown-escaped
        playing = app.playing
        app._toggle_play()  # the Replay tab's Play / Pause drives the same play loop
        assert app.playing != playing
        app._toggle_play()
        app.show_replay(6)  # the step the live view above showed (frame 0 is the start)
        f = app.frame
        ego = f.ego_box[[Box.X, Box.Y, Box.YAW]]
        agents = f.agent_boxes[:, [Box.X, Box.Y, Box.YAW]]
        want = app.renderer.render(ego, agents, f.agent_valid.astype(bool), *CAMERA_HW)
        for name, handle in app.cam_images.items():
            got = np.asarray(handle.image)
            assert got.std() > 5  # a rendered view, not black
            np.testing.assert_array_equal(got, want[name].rgb)
            np.testing.assert_array_equal(got, live_views[name])
        app.show_replay(0)
        assert not np.array_equal(np.asarray(app.cam_images["CAM_FRONT"].image), want["CAM_FRONT"].rgb)


def test_the_view_follows_the_ego_at_the_users_zoom(tmp_path, monkeypatch):
    """Chase and top-down move a client's camera with the ego and keep its distance; free leaves it."""
    from mpa_viz.app import ViewerApp

    class Camera:
        def __init__(self):
            self.position, self.look_at, self.up_direction = (0.0, 0.0, 50.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)

    class Client:
        def __init__(self):
            self.camera = Camera()

        def atomic(self):
            import contextlib

            return contextlib.nullcontext()

    import viser

    server = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    try:
        app = ViewerApp(server, tmp_path / "exports")
        client = Client()
        monkeypatch.setattr(server, "get_clients", lambda: {0: client})
        app.load_live("straight_lead")
        cam = client.camera
        cam.position, cam.look_at = (0.0, 0.0, 50.0), (0.0, 0.0, 0.0)  # the user zooms out to 50 m
        for _ in range(3):
            app.step()
        f = app.frame
        x, y = f.ego_box[0], f.ego_box[1]
        assert np.linalg.norm(np.subtract(cam.position, cam.look_at)) == pytest.approx(50.0)
        assert np.hypot(cam.look_at[0] - x, cam.look_at[1] - y) < 9.0  # looking at (just ahead of) the ego
        app.view_dd.value = "top-down"
        app.draw()
        assert cam.look_at == pytest.approx((x, y, 0.0)) and cam.position == pytest.approx((x, y, 50.0))
        app.view_dd.value = "free"
        before = cam.position
        app.step()
        assert cam.position == before
    finally:
        server.stop()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"

WAIT_MS = 180_000  # [ms] deadline of a state wait in the browser test (normal: about a second)


def _wait_until(condition, seconds: float = WAIT_MS / 1000) -> None:
    deadline = time.time() + seconds
    while not condition() and time.time() < deadline:
        time.sleep(0.05)


@pytest.mark.skipif(
    not Path(CHROMIUM).exists() and not os.environ.get("CI"),
    reason="needs Debian chromium (.ci/run installs it; never skipped in CI)",
)
def test_browser_step_and_slider_rerank(tmp_path):
    import viser
    from playwright.sync_api import sync_playwright

    from mpa_viz.app import ViewerApp

    port = _free_port()
    server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    try:
        app = ViewerApp(server, tmp_path / "exports")
        app.load_live("straight_lead")
        first_step = app.frame.step
        with sync_playwright() as p:
            browser = p.chromium.launch(
                executable_path=CHROMIUM,
                headless=True,
                args=[
                    "--no-sandbox",
                    "--no-first-run",
                    "--disable-background-networking",
                    "--disable-component-update",
                    "--disable-sync",
                ],
            )
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(f"http://127.0.0.1:{port}")
            page.wait_for_selector("canvas", timeout=WAIT_MS)
            # waits are on state (the step counter, the weight), with deadlines far above the
            # normal time, so the test also passes beside other work on the machine
            page.get_by_role("button", name="Step").click(timeout=WAIT_MS)
            _wait_until(lambda: app.frame.step != first_step)
            assert app.frame.step == first_step + 1
            frame = app.frame
            old_totals = frame.totals.copy()
            slider = page.get_by_role("slider").first  # "w route"
            slider.focus()
            slider.press("Home")  # route weight -> 0
            _wait_until(lambda: app.weights[0] == 0.0)
            assert app.weights[0] == 0.0
            np.testing.assert_allclose(frame.totals, frame.q @ (app.weights * app.enabled))
            assert not np.allclose(frame.totals, old_totals)  # the ranking was recomputed
            page.wait_for_timeout(4000)
            shot = tmp_path / "viewer.png"
            page.screenshot(path=str(shot))
            browser.close()
        import cv2

        img = cv2.imread(str(shot))
        assert img is not None and img.std() > 20  # not blank
    finally:
        server.stop()


def test_viewer_shows_a_message_for_a_checkpoint_of_the_wrong_kind(tmp_path, monkeypatch):
    import viser

    from mpa.policies.models import make_policy, save_policy
    from mpa_viz.app import ViewerApp

    save_policy(make_policy("ad-mlp"), tmp_path / "policies" / "ltf")  # an ad-mlp under the ltf name
    cfg = json.loads((tmp_path / "policies" / "ltf" / "config.json").read_text())
    cfg["config"]["name"] = "ltf"
    (tmp_path / "policies" / "ltf" / "config.json").write_text(json.dumps(cfg))
    monkeypatch.setenv("MPA_ASSETS", str(tmp_path))
    server = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    try:
        app = ViewerApp(server, tmp_path / "exports")
        app.agent_dd.options = ["route-follower", "ltf"]
        app._quiet = True
        app.agent_dd.value = "ltf"
        app._quiet = False
        app.guarded(lambda: app.load_live("straight_lead"))
        assert "Error" in app.status.content and "ltf" not in str(type(app.live))
    finally:
        server.stop()


def test_scene_top_view_png(tmp_path):
    import cv2

    from mpa.scene.figures import top_view

    img = cv2.imread(str(top_view(load_scene(resolve_scene("intersection_left")), tmp_path / "t.png")))
    assert img is not None and img.std() > 10


def test_mpa_agent_in_the_viewer_shows_learned_and_oracle_q(tmp_path, demo):
    """The shipped MPA checkpoints drive a live session; the frames carry the learned Q and the
    oracle's Q of the same candidates, and the disagreement list matches the record's."""
    live = LiveSession(demo, "mpa:ad-mlp", seed=0, max_steps=6)
    assert live.learned
    assert live.weight_note == "mpa:ad-mlp multiplies the weights: route x0"  # shown in the status line
    assert LiveSession(demo, "route-follower", seed=0, max_steps=2).weight_note == ""
    while not live.done:
        f = live.step()
        # the base plan (candidate 0) and 20 samples; a sample is driven only if it beats the base by 1
        assert f.q_true is not None and f.q.shape == f.q_true.shape == (21, 4)
        best = 1 + int(np.argmax(f.totals[1:]))
        assert f.chosen == (best if f.totals[best] > f.totals[0] + 1.0 else 0)
    rec = live.record()
    a = rec.arrays
    from mpa.sim.rewards import PrincipleWeights

    # ranked as the agent ranks: without the progress term (its default multiplier 0)
    w_agent = PrincipleWeights().as_array() * [0, 1, 1, 1]
    oracle_choice = np.argmax(a.candidate_q_true @ w_agent, -1)
    expected = [i for i in range(rec.num_steps) if oracle_choice[i] != a.chosen[i]]
    assert live.disagreements() == expected
    rec.save(tmp_path / "rec")
    from mpa.records.episode import EpisodeRecord

    replay = ReplayIndex(EpisodeRecord.load(tmp_path / "rec"))
    assert replay.disagreements() == expected
    f0 = replay.frame(0)
    w = w_agent
    assert f0.oracle_breakdown(f0.chosen)["total"] == pytest.approx(a.candidate_q_true[0, a.chosen[0]] @ w)
