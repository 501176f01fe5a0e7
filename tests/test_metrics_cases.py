"""Each HUGSIM sub-metric on hand-made episodes with known answers."""

import numpy as np

from mpa.metrics.episode import ScoringEpisode
from mpa.metrics.hugsim import SubMetric, score_episode
from tests.conftest import make_episode


def parked(x, y=0.0, n=8, name_count=1):
    b = np.zeros((n, name_count, 7))
    b[:, :, 0], b[:, :, 1] = x, y
    b[:, :, 3:6] = [1.8, 4.5, 1.6]
    return b


def test_clean_drive_scores_full_marks():
    s = score_episode(make_episode())
    assert np.all(s.frame_metrics == 1.0)
    assert s.as_dict()["hdscore"] == 100.0 * 0.5  # mean frame score 1 x RC 0.5


def test_collision_at_known_plan_step():
    # a parked car 14 m ahead: frame 0 plan reaches x = 12 +- 1.5 + 2.25 -> hits at t = 3 s only
    ep = make_episode(objs=parked(14.0))
    s = score_episode(ep)
    nc = s.frame_metrics[:, SubMetric.NC]
    # ego front at plan end = 4 * (0.25 f + 3) + 1.5 >= 14 - 2.25  <=> f >= -0.5 -> all frames
    assert np.all(nc == 0.0)
    far = score_episode(make_episode(objs=parked(40.0))).frame_metrics[:, SubMetric.NC]
    # frame f reaches 4 * (0.25 f + 3) + 1.5 >= 37.75 <=> f >= 14.25: none of the 8 frames
    assert np.all(far == 1.0)


def test_ttc_fails_where_nc_passes():
    # car at x = 20 (rear at 17.75): plan-end front = f + 13.5 < 17.75 for frames f < 4.25,
    # but shifted by v * 1 s (4 m): f + 17.5 >= 17.75 for f >= 1
    s = score_episode(make_episode(n=4, objs=parked(20.0, n=4)))
    nc, ttc = s.frame_metrics[:, SubMetric.NC], s.frame_metrics[:, SubMetric.TTC]
    assert np.all(nc == 1.0)
    assert ttc[0] == 1.0 and np.all(ttc[1:] == 0.0)


def test_pedestrians_are_ignored_by_nc():
    s = score_episode(make_episode(objs=parked(8.0), names=["pedestrian"]))
    assert np.all(s.frame_metrics[:, SubMetric.NC] == 1.0)


def test_static_points_trigger_nc_above_100():
    z = np.linspace(0.2, 1.3, 11)
    x, y = np.meshgrid(np.linspace(11.2, 12.8, 10), np.linspace(-0.5, 0.5, 10))
    few = np.stack([x.ravel()[:100], y.ravel()[:100], np.full(100, 0.7)], -1)
    many = np.concatenate([few, few[:5] + [0, 0, 0.1]])
    assert np.all(score_episode(make_episode(scene=few)).frame_metrics[:, SubMetric.NC] == 1.0)
    assert score_episode(make_episode(scene=many)).frame_metrics[0, SubMetric.NC] == 0.0
    del z


def test_dac_half_off_the_ground():
    # ground only for y < 0: each footprint has 2 of 4 cells -> ratio 0.5 -> DAC 1;
    # ground only for y < -0.5 (outside the ego's left half and more): 0 cells -> 0
    gx, gy = np.meshgrid(np.arange(-10, 100, 0.2), np.arange(-3, -0.01, 0.2), indexing="ij")
    half = np.stack([gx.ravel(), gy.ravel()], -1)
    assert np.all(score_episode(make_episode(ground=half)).frame_metrics[:, SubMetric.DAC] == 1.0)
    quarter = half[(half[:, 1] < 0) & (half[:, 0] < 12.0)]
    dac = score_episode(make_episode(ground=quarter)).frame_metrics[:, SubMetric.DAC]
    assert dac[0] == 0.0  # the plan leaves the ground before x = 12


def test_comfort_violation_from_a_jerk_spike():
    def spike(plan, ego):
        plan = plan.copy()
        plan[:, 3, 0] += 3.0  # one waypoint jumps 3 m forward and back: huge jerk
        return plan

    s = score_episode(make_episode(plan_fn=spike))
    assert np.all(s.frame_metrics[:, SubMetric.COM] == 0.0)
    assert np.all(score_episode(make_episode()).frame_metrics[:, SubMetric.COM] == 1.0)


def test_frames_with_short_plans_are_skipped_and_rc_is_capped():
    ep = make_episode()
    ep = ScoringEpisode(**{**ep.__dict__, "plan_len": np.array([1, 6, 6, 6, 6, 6, 6, 6]), "rc": np.full(8, 1.3)})
    s = score_episode(ep)
    assert len(s.frame_score) == 7 and s.rc == 1.0
