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
from mpa.sim.rewards import PRINCIPLE_NAMES
from mpa_viz import chart, layers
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


def test_candidates_are_coloured_by_rank():
    c = layers.rank_colors(np.array([3.0, -1e6, 1.0, 2.0]))
    # by rank, not value: the outlier does not squeeze the others into one colour
    np.testing.assert_array_equal(c, layers.rank_colors(np.array([4.0, 1.0, 2.0, 3.0])))
    np.testing.assert_array_equal(c[1], layers.RANK_RAMP[0].astype(np.uint8))  # worst: the ramp's start
    np.testing.assert_array_equal(c[0], layers.RANK_RAMP[-1].astype(np.uint8))  # best: its end
    assert len({tuple(x) for x in c}) == 4
    tied = layers.rank_colors(np.array([1.0, 5.0, 5.0]))
    np.testing.assert_array_equal(tied[1], tied[2])  # equal totals, one colour
    assert layers.rank_colors(np.array([])).shape == (0, 3)
    bar = layers.colorbar_image()
    np.testing.assert_array_equal(bar[0, 0], layers.RANK_RAMP[0])
    np.testing.assert_array_equal(bar[0, -1], layers.RANK_RAMP[-1])


@pytest.mark.parametrize("n_bars", [1, 3, 5])
def test_the_chart_legend_sits_below_the_longest_labels(n_bars):
    """Candidate labels wrap to up to three lines ("best = executed = base plan #20"); the legend
    and the labels never overlap, and everything stays inside the image."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    labels = ["best = executed = base plan #20", "inspected #3", "best #20 (oracle Q)", "previous #7", "base plan #0"]
    bars = [
        chart.Bar(label, np.ones(4), np.array([1.0, -0.5, -20.0, -1.0]), -20.5, comfortable=i % 2 == 0)
        for i, label in enumerate(labels[:n_bars])
    ]
    fig = chart.breakdown_figure(bars)
    FigureCanvasAgg(fig).draw()
    renderer = fig.canvas.get_renderer()
    (ax,) = fig.axes
    ticks = [t.get_window_extent(renderer) for t in ax.get_xticklabels()]
    one_line = ax.get_yticklabels()[0].get_window_extent(renderer).height
    assert ticks[0].height > 2.5 * one_line  # the first label wraps to three lines
    legend = (fig.legends or [ax.get_legend()])[0].get_window_extent(renderer)
    assert all(legend.y1 <= t.y0 for t in ticks), "the legend overlaps a candidate's label"
    width, height = fig.canvas.get_width_height()
    for box in [*ticks, legend]:
        assert box.x0 >= 0 and box.y0 >= 0 and box.x1 <= width and box.y1 <= height, "drawn outside the image"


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
    from mpa.metrics.hugsim import plan_comfort  # each candidate's comfort, as the evaluator would score it

    np.testing.assert_array_equal(f.comfortable, plan_comfort(rec.arrays.candidates[39], 0.5).all(-1))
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


def test_a_weight_change_moves_the_choice_visibly(tmp_path):
    """The ablation shows: candidates re-coloured by rank, the best one moves, the old best is
    drawn as the previous choice, and the chart stacks w * Q terms that sum to each total."""
    with _live_app(tmp_path, steps=2) as app:
        nodes = {}
        app.server.scene.add_line_segments = lambda name, *a, **kw: nodes.__setitem__(name, (a, kw))

        def set_weights(w):
            for slider, v in zip(app.weight_sl, w):
                slider.value = v
            app.on_weights()

        f = app.frame
        # the route-follower's candidates all stay near the route: give the dist column one
        # clear winner (#4) so the two weightings below must prefer different plans
        f.q = f.q.copy()
        f.q[:, 1] = -np.abs(np.arange(len(f.q)) - 4.0)
        set_weights([50.0, 0.0, 0.0, 0.0])  # progress only
        first, colors = f.best, nodes["/episode/plans/candidates"][0][1].copy()
        np.testing.assert_allclose(f.totals, f.q @ np.array([50.0, 0, 0, 0]))
        app.weight_sl[1].value = 50.0  # one slider: staying on the route now weighs as much
        app.on_weights()
        assert f.best == 4 != first
        assert app._previous(f) == first
        previous = nodes["/episode/plans/previous"]
        assert previous[1]["visible"] and previous[0][1] == layers.PREVIOUS_COLOR
        np.testing.assert_allclose(
            previous[0][0][:, 0, :2], f.candidates_world[first][:-1]
        )  # drawn where the old best lies
        chosen = nodes["/episode/plans/chosen"][0][0]
        np.testing.assert_allclose(chosen[:, 0, :2], f.candidates_world[f.best][:-1])
        assert (nodes["/episode/plans/candidates"][0][1] != colors).any(axis=-1).mean() > 0.2
        bars = app.chart_bars(f)
        assert [b.label for b in bars[:2]] == [f"best #{f.best}", f"previous #{first}"]
        for b, k in zip(bars, (f.best, first)):
            np.testing.assert_allclose(b.terms, f.q[k] * np.array([50.0, 50.0, 0, 0]))
            assert b.terms.sum() == pytest.approx(b.total) and b.total == pytest.approx(f.totals[k])
        base = app._base_candidate(f)
        assert base not in (f.best, first)
        original = f.chosen
        f.chosen = base  # an agent that executed its base plan: one bar says both
        labels = [b.label for b in app.chart_bars(f)]
        assert f"executed = base plan #{base}" in labels and not any(x == f"base plan #{base}" for x in labels)
        f.chosen = f.best
        assert app.chart_bars(f)[0].label == f"best = executed #{f.best}"
        f.chosen = original
        image = np.asarray(app.chart_image.image)
        assert image.shape == (*reversed(chart.SIZE), 3) and image.std() > 10  # drawn, not blank
        assert "m progress" in app.chart_md.content and f"**{bars[0].total:.2f}**" in app.chart_md.content
        # each bar says whether its plan passes HUGSIM's comfort checks, as plan_comfort computes them
        from mpa.metrics.hugsim import plan_comfort

        assert f.comfortable.shape == (len(f.q),)
        ego = app.live.driver.last.candidates  # this frame's candidates in the ego frame
        np.testing.assert_array_equal(f.comfortable, plan_comfort(ego, 0.5).all(-1))
        for b in bars:  # "best #4", "executed = base plan #0", ...: the candidate's index follows '#'
            assert b.comfortable == bool(f.comfortable[int(b.label.split("#")[1].split()[0])]), b.label
        marks = {True: "pass", False: "fail"}
        row = "| HUGSIM comfort of the plan | " + " | ".join(marks[b.comfortable] for b in bars)
        assert row in app.chart_md.content
        # an MPA agent's augmentations say which behaviour they are (here all 21 candidates are)
        from mpa.method.options import candidate_names

        app.candidate_names = candidate_names("mpa:ltf+no-adapter+no-base", len(f.q))
        assert app.chart_bars(f)[0].label == f"best #{f.best} ({app.candidate_names[f.best]})"
        assert app.candidate_names[7] == "augmentation x0.1 +0 deg"  # rotation 0, scale 0.1: the near stop
        app.candidate_names = None
        assert f"was #{first}" in app.metrics_md.content
        app.step()  # a new frame: the previous choice belongs to the last one
        assert app._previous(app.frame) == -1 and not nodes["/episode/plans/previous"][1]["visible"]


def test_principles_an_agent_ignores_are_disabled_with_the_reason(tmp_path):
    with _live_app(tmp_path, steps=0) as app:
        assert not any(s.disabled for s in app.weight_sl)
        app.agent_dd.value = "mpa:ltf"
        app.load_live("straight_lead")
        route = PRINCIPLE_NAMES.index("route")
        assert app.weight_sl[route].disabled and app.enable_cb[route].disabled
        assert not any(s.disabled for i, s in enumerate(app.weight_sl) if i != route)
        assert "route off" in app.principles_md.content and "by 0" in app.principles_md.content
        app.agent_dd.value = "route-follower"
        app.load_live("straight_lead")
        assert not any(s.disabled for s in app.weight_sl) and app.principles_md.content == ""


def test_long_actions_show_a_busy_line_and_play_says_pause(tmp_path):
    with _live_app(tmp_path, steps=0) as app:
        seen = []
        app.guarded(lambda: seen.append((app.busy_md.content, app.step_btn.disabled)), busy="loading the agent")
        assert seen == [("**Working:** loading the agent ...", True)]
        assert app.busy_md.content == "" and not app.step_btn.disabled
        app.guarded(lambda: 1 / 0, busy="exporting")  # a failure clears it too
        assert app.busy_md.content == "" and not app.step_btn.disabled and "Error" in app.status.content
        app.playing = True
        assert app.play_btn.label == "Pause" and app.replay_play_btn.label == "Pause replay"
        app.playing = False
        assert app.play_btn.label == "Play"


def test_replay_marks_where_the_episode_ended_and_jumps_can_repeat(tmp_path, demo):
    """The end (how and at which frame) is a labelled tick on the timeline and a marker in the
    scene; choosing the same step of the jump list twice jumps twice."""
    import dataclasses

    rec = run_episode(
        demo,
        make_agent("route-follower"),
        seed=0,
        config=SimConfig(max_steps=8),
        selection=SelectionConfig(candidates=True),
    )
    a = rec.arrays
    # a learned selector's record, made by hand: its choices differ from the oracle's at steps 2 and 5
    q_true = a.candidate_q.copy()
    chosen = np.argmax(a.candidate_q @ np.array([1.0, 1.0, 20.0, 1.0]), axis=1)
    for t in (2, 5):
        q_true[t, chosen[t], 0] -= 100.0
    rec = dataclasses.replace(rec, arrays=a.replace(candidate_q_true=q_true, chosen=chosen.astype(a.chosen.dtype)))
    folder = rec.save(tmp_path / "rec")
    with _live_app(tmp_path, steps=0) as app:
        nodes = {}
        real = app.server.scene.add_icosphere
        app.server.scene.add_icosphere = lambda name, **kw: (nodes.__setitem__(name, kw), real(name, **kw))
        app.open_record(folder)
        last = len(app.replay) - 1
        assert rec.meta["termination"] == "step_limit" and last == 7
        marks = {m.value: m.label for m in app.timeline._marks}
        assert marks == {0.0: "0", 7.0: "step_limit 7"}
        ball = nodes["/episode/termination"]
        assert ball.get("visible", True) and ball["position"][:2] == pytest.approx(a.ego_box[7, :2])
        assert app.jump_dd.options == ("-", "2", "5")
        for _ in range(2):
            app.show_replay(0)
            app.jump_dd.value = "5"
            app.jump_to_disagreement()  # (also run by the dropdown's callback: idempotent)
            assert app.frame.step == 5 and app.timeline.value == 5
            assert app.jump_dd.value == "-"  # ready to be chosen again
        app.load_live("straight_lead")
        assert nodes["/episode/termination"]["visible"] is False and app.timeline._marks == ()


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
            slider.press("ArrowRight")  # the keyboard moves a focused slider by its step
            _wait_until(lambda: app.weights[0] == 0.5)
            assert app.weights[0] == 0.5
            play = page.get_by_role("button", name="Play")
            play.focus()
            play.press("Space")  # space presses the focused Play button
            _wait_until(lambda: app.playing)
            assert app.playing
            page.get_by_role("button", name="Pause").press("Space")
            _wait_until(lambda: not app.playing)
            assert not app.playing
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
