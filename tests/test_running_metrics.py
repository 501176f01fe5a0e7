"""The running scorer (mpa.metrics.running) equals score_episode of every prefix, float for
float: on hand-made episodes with collisions, TTC events, off-road frames, comfort violations,
unscored frames and walks that stop early, on closed-loop episodes of the demo scene, and in
the viewer (live panel and replay)."""

import math

import numpy as np
import pytest

from mpa.agents.route_follower import RouteFollower
from mpa.config import SimConfig
from mpa.episodes.runner import SelectionConfig, run_episode
from mpa.metrics.episode import ScoringEpisode
from mpa.metrics.hugsim import SubMetric, score_episode
from mpa.metrics.running import RunningScore, first_frames, prefix_results
from mpa.registry import make_agent
from mpa.scene.catalog import resolve_scene
from mpa.scene.io import load_scene
from mpa_viz.frames import ReplayIndex
from mpa_viz.live import LiveSession
from tests.conftest import make_episode as make_synthetic_episode

KEYS = ("rc", "nc", "dac", "ttc", "com", "hdscore")


def same(a: dict, b: dict) -> bool:
    """Equal float for float (NaN equals NaN)."""
    return set(a) == set(b) and all(a[k] == b[k] or (math.isnan(a[k]) and math.isnan(b[k])) for k in a)


def check_every_prefix(ep: ScoringEpisode) -> RunningScore:
    running = RunningScore(ep.ground_xy, ep.scene_xyz)
    horizon = (ep.plan_len.max() + 1) * ep.plan_dt.max()
    for n in range(1, ep.num_frames + 1):
        running.add_frame(ep, n - 1)
        ref = score_episode(first_frames(ep, n))
        got = running.result()
        assert same(got, ref.as_dict()), (n, got, ref.as_dict())
        mine = running.score()
        np.testing.assert_array_equal(mine.frame_metrics, ref.frame_metrics)
        np.testing.assert_array_equal(mine.frame_score, ref.frame_score)
        np.testing.assert_array_equal(mine.frame_index, ref.frame_index)
        # bounded work: only frames younger than one plan horizon wait for later frames
        ts = ep.timestamps[:n]
        assert running.num_pending <= np.count_nonzero(ts > ts[-1] - horizon - 1e-9)
    assert prefix_results(ep)[-1] == running.result() or same(prefix_results(ep)[-1], running.result())
    return running


# ---------------------------------------------------------------- hand-made episodes
def make_episode(n=40, **kw):
    """The shared synthetic episode, longer: 40 frames on a 150 m strip, RC up to 1.2."""
    return make_synthetic_episode(n=n, **{"ground_length": 150.0, "rc_end": 1.2, **kw})


def boxes(x, y=0.0, n=40):
    b = np.zeros((n, 1, 7))
    b[:, 0, 0], b[:, 0, 1] = x, y
    b[:, 0, 3:6] = [1.8, 4.5, 1.6]
    return b


def eventful(n=40) -> ScoringEpisode:
    """A car coming the other way in the ego's lane (NC and TTC fail only through future
    boxes), a parked pedestrian, a stretch without ground, comfort spikes, unscored frames."""
    t = np.arange(n) * 0.25
    oncoming = boxes(60.0 - 6.0 * t, n=n)  # closes at 10 m/s: hits ~frame 24
    crossing = boxes(30.0, 8.0 - 2.0 * t, n=n)  # crosses the lane around t = 4 s
    walker = boxes(20.0, 0.5, n=n)
    objs = np.concatenate([oncoming, crossing, walker], 1)

    def spikes(plan, ego):
        plan = plan.copy()
        plan[5:9, 3, 0] += 3.0  # four frames with a jerk spike
        plan[12, :, 2] = np.linspace(0, 1.5, 6)  # a yaw-rate violation
        return plan

    gx, gy = np.meshgrid(np.r_[np.arange(-10, 40, 0.3), np.arange(55, 150, 0.3)], np.arange(-3, 3, 0.3), indexing="ij")
    ground = np.stack([gx.ravel(), gy.ravel()], -1)  # no ground for 40 <= x < 55
    ep = make_episode(n=n, objs=objs, names=["car", "car", "pedestrian"], ground=ground, plan_fn=spikes)
    valid = ep.obj_valid.copy()
    valid[10:14, 1] = False  # the crossing car drops out of the tracker for a moment
    key = np.ones(n, bool)
    key[[3, 17]] = False
    plan_len = np.full(n, 6)
    plan_len[[7, 30]] = [1, 3]  # one unscored (< 2 points), one short plan
    return ScoringEpisode(**{**ep.__dict__, "obj_valid": valid, "is_key_frame": key, "plan_len": plan_len})


def test_eventful_episode_has_every_kind_of_event():
    s = score_episode(eventful())
    m = s.frame_metrics
    for sub in (SubMetric.NC, SubMetric.TTC, SubMetric.COM):
        assert (m[:, sub] == 0).any() and (m[:, sub] == 1).any(), sub
    assert (m[:, SubMetric.DAC] < 1).any() and (m[:, SubMetric.DAC] == 1).any()
    assert ((m[:, SubMetric.TTC] == 0) & (m[:, SubMetric.NC] == 1)).any()  # TTC fails before NC does
    assert len(s.frame_index) == 40 - 3 and s.rc == 1.0


def test_running_equals_every_prefix_of_an_eventful_episode():
    check_every_prefix(eventful())


def test_provisional_collision_is_revised_when_the_future_arrives():
    """Frame 0's plan meets the oncoming car only at its last points: in the first frames' prefix
    the walk stops early and NC is 1; once those frames are recorded it becomes 0."""
    ep = make_episode(n=16, objs=boxes(32.0 - 6.0 * np.arange(16) * 0.25, n=16))
    running = RunningScore(ep.ground_xy, ep.scene_xyz)
    nc0 = []
    for i in range(ep.num_frames):
        running.add_frame(ep, i)
        nc0.append(running.score().frame_metrics[0, SubMetric.NC])
    assert nc0[0] == 1.0 and nc0[-1] == 0.0
    check_every_prefix(ep)


@pytest.mark.parametrize(
    "kw",
    [
        dict(plan_dt=0.3),  # not a multiple of the frame spacing: the walk stops after the pose
        dict(plan_dt=0.75, dt=0.25),
        dict(dt=0.5, speed=8.0),
        dict(objs=boxes(14.0)),  # a parked car straight ahead
        dict(objs=np.zeros((40, 0, 7))),
    ],
)
def test_running_equals_every_prefix_across_timings(kw):
    check_every_prefix(make_episode(**kw))


def test_static_points_and_no_ground():
    x, y = np.meshgrid(np.linspace(41.2, 42.8, 12), np.linspace(-0.5, 0.5, 12))
    wall = np.stack([x.ravel(), y.ravel(), np.full(x.size, 0.7)], -1)
    check_every_prefix(make_episode(scene=wall))
    ep = make_episode(n=6, ground=np.zeros((0, 2)))  # DAC 0 everywhere (score_episode non-strict)
    assert check_every_prefix(ep).result()["dac"] == 0.0


def test_no_scored_frame_yet_gives_nan_like_score_episode():
    ep = make_episode(n=5)
    ep = ScoringEpisode(**{**ep.__dict__, "plan_len": np.array([1, 1, 6, 6, 6])})
    running = check_every_prefix(ep)
    assert running.result()["nc"] == 100.0
    first = RunningScore(ep.ground_xy, ep.scene_xyz)
    assert first.result() == {}
    first.add_frame(ep, 0)
    assert math.isnan(first.result()["hdscore"]) and first.result()["rc"] == 100 * ep.rc[0]


def test_out_of_order_frames_are_refused():
    from mpa.errors import FormatError

    ep = make_episode(n=3)
    running = RunningScore(ep.ground_xy, ep.scene_xyz)
    running.add_frame(ep, 1)
    with pytest.raises(FormatError, match="strictly increase"):
        running.add_frame(ep, 0)


# ---------------------------------------------------------------- closed-loop episodes
@pytest.fixture(scope="module")
def demo():
    return load_scene(resolve_scene("straight_lead"))


@pytest.mark.parametrize("agent", ["route-follower", "naive"])
def test_running_equals_every_prefix_of_a_demo_episode(demo, agent):
    drv = RouteFollower(ignore_agents=True) if agent == "naive" else make_agent(agent)
    rec = run_episode(demo, drv, seed=0, config=SimConfig(max_steps=80), agent_name=agent)
    ep = rec.to_scoring()
    if agent == "naive":  # drives into the lead car
        assert rec.meta["termination"] == "collision_agent"
        assert (score_episode(ep).frame_metrics[:, SubMetric.NC] == 0).any()
    check_every_prefix(ep)
    assert same(prefix_results(ep)[-1], rec.meta["metrics"])


def test_live_panel_equals_mpa_score_of_the_same_steps(demo):
    live = LiveSession(demo, agent="route-follower", seed=1, max_steps=60)
    shown = []
    while not live.done:
        shown.append(live.step().metrics)
    rec = live.record()
    ep = rec.to_scoring()
    assert len(shown) == rec.num_steps
    for n in (1, 2, 7, 11, 12, len(shown) // 2, len(shown)):
        assert same(shown[n - 1], score_episode(first_frames(ep, n)).as_dict()), n
    assert all(same(a, b) for a, b in zip(shown, prefix_results(ep)))
    assert same(shown[-1], rec.meta["metrics"])
    assert live.frames[-1].trail.shape == (len(shown), 2)
    np.testing.assert_array_equal(live.frames[3].trail, rec.arrays.ego_box[:4, :2])


def test_live_panel_of_a_colliding_drive_equals_its_partial_records(demo, monkeypatch):
    import mpa_viz.live as live_mod

    monkeypatch.setattr(live_mod, "make_agent", lambda name, seed=0, **kw: RouteFollower(ignore_agents=True))
    live = LiveSession(demo, agent="route-follower", seed=0, max_steps=80)
    for _ in range(30):
        if live.done:
            break
        frame = live.step()
        partial = live.partial_record()
        assert same(frame.metrics, partial.meta["metrics"])
        assert same(frame.metrics, score_episode(partial.to_scoring()).as_dict())
    while not live.done:
        live.step()
    rec = live.record()
    assert rec.meta["termination"] == "collision_agent"
    assert same(live.frames[-1].metrics, rec.meta["metrics"]) and rec.meta["metrics"]["nc"] < 100


def test_replay_shows_mpa_score_of_each_prefix(demo, tmp_path):
    rec = run_episode(
        demo,
        RouteFollower(ignore_agents=True),
        seed=0,
        config=SimConfig(max_steps=80),
        selection=SelectionConfig(candidates=True),
    )
    rec.save(tmp_path / "rec")
    from mpa.records.episode import EpisodeRecord

    loaded = EpisodeRecord.load(tmp_path / "rec")
    idx = ReplayIndex(loaded)
    ep = loaded.to_scoring()
    for i in (0, 1, 5, 10, len(idx) - 2, len(idx) - 1):
        ref = score_episode(first_frames(ep, i + 1)).as_dict()
        assert same(idx.frame(i).metrics, ref), i
    assert same(idx.frame(len(idx) - 1).metrics, rec.meta["metrics"])


# ---------------------------------------------------------------- benchmark (not a test)
def bench(long_frames: int = 2000) -> None:
    """Per-step cost of the live panel's scores, early and late in an episode:
    ``python tests/test_running_metrics.py``. Timings are the minimum and median over 11 steps
    around each step (the machine is shared; the minimum is the least disturbed)."""
    import time

    import mpa_viz.live as live_mod

    def around(ts, n, w=5):
        a = 1e3 * np.asarray(ts[max(n - 1 - w, 0) : n + w])
        return f"min {a.min():7.3f} ms  median {np.median(a):7.3f} ms"

    scene = load_scene(resolve_scene("straight_lead"))
    saved = live_mod.make_agent
    live_mod.make_agent = lambda name, seed=0, **kw: RouteFollower(v_target=3.0)  # a 208-step episode
    try:
        live = live_mod.LiveSession(scene, agent="route-follower", seed=0, max_steps=400)
    finally:
        live_mod.make_agent = saved
    step_t, drive_t, score_t, old_t = [], [], [], {}
    feed, drive = live._score_last_step, live.driver.step

    def timed_drive():
        t0 = time.perf_counter()
        out = drive()
        drive_t.append(time.perf_counter() - t0)
        return out

    live.driver.step = timed_drive

    def timed_feed():
        t0 = time.perf_counter()
        feed()
        live.scorer.result()
        score_t.append(time.perf_counter() - t0)

    live._score_last_step = timed_feed
    while not live.done:
        t0 = time.perf_counter()
        live.step()
        step_t.append(time.perf_counter() - t0)
        if len(step_t) in (10, 200):  # what the step cost before: re-score the record so far
            old = []
            for _ in range(5):
                t0 = time.perf_counter()
                live.partial_record()  # builds the record and runs score_episode on it
                old.append(time.perf_counter() - t0)
            old_t[len(step_t)] = old
    print(f"live session, straight_lead, {len(step_t)} steps (route-follower at 3 m/s, candidates on)")
    for n in (10, 200):
        viewer = np.asarray(step_t) - np.asarray(drive_t)
        print(f"  step {n:4d}: LiveSession.step {around(step_t, n)}, of which EpisodeDriver.step {around(drive_t, n)}")
        print(f"  step {n:4d}: the viewer's part {around(viewer, n)}, of which scoring {around(score_t, n)}")
        print(f"  step {n:4d}: old re-scoring (partial_record + score_episode) {around(old_t[n], 3)}")
    # the scorer alone on a long hand-made episode, against re-scoring each prefix
    ep = make_episode(n=long_frames, speed=1.0, objs=boxes(60.0 - 0.5 * np.arange(long_frames) * 0.25, n=long_frames))
    running = RunningScore(ep.ground_xy, ep.scene_xyz)
    add_t = []
    for i in range(ep.num_frames):
        t0 = time.perf_counter()
        running.add_frame(ep, i)
        running.result()
        add_t.append(time.perf_counter() - t0)
    print(f"scorer alone, hand-made episode of {long_frames} frames")
    for n in (10, 200, long_frames):
        rescore = []
        for _ in range(3):
            t0 = time.perf_counter()
            score_episode(first_frames(ep, n))
            rescore.append(time.perf_counter() - t0)
        print(
            f"  frame {n:5d}: RunningScore.add + result {around(add_t, n)}; score_episode(prefix) {around(rescore, 2)}"
        )


if __name__ == "__main__":
    bench()
