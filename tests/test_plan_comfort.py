"""``plan_comfort``: HUGSIM's comfort checks of ego-frame candidate plans, as the evaluator would
score each one if it were driven. Checked against the evaluator on recorded episodes and on
hand-computed plans."""

import dataclasses

import numpy as np
import pytest

from mpa.config import SimConfig
from mpa.episodes.runner import run_episode
from mpa.metrics.hugsim import COMFORT_CHECKS, SubMetric, plan_comfort, score_episode
from mpa.registry import make_agent
from mpa.scene.catalog import resolve_scene
from mpa.scene.io import load_scene

DT = 0.5


def straight(speeds):
    """(H, 2) waypoints along +x at 0.5 s spacing driving the given speeds (m/s) between them."""
    return np.stack([np.cumsum(np.asarray(speeds, float) * DT), np.zeros(len(speeds))], -1)


def check(plan, name):
    return bool(plan_comfort(plan, DT)[COMFORT_CHECKS.index(name)])


def test_a_steady_plan_passes_every_check():
    assert plan_comfort(straight([8.0] * 6), DT).all()


def test_hand_computed_violations():
    # 8 m/s then 5 m/s: the scored speeds 8, 8, 5 (the current pose is point 0) -> -6 m/s^2 < -4.05
    assert not check(straight([8, 8, 5, 5, 5, 5]), "lon_acc")
    assert check(straight([8, 8, 7, 7, 7, 7]), "lon_acc")  # -2 m/s^2 is fine
    # +1 m/s per 0.5 s is +2 m/s^2 <= 2.40; +1.5 m/s is +3 m/s^2 > 2.40
    assert check(straight([5, 6, 7, 8, 9, 10]), "lon_acc")
    assert not check(straight([5, 6.5, 8, 9.5, 11, 12.5]), "lon_acc")
    # a speed bump: acc +2, -2, 0 -> jerk +-8 m/s^3 <= 8.37; a bigger one fails
    assert check(straight([8, 8, 9, 8, 8, 8]), "lon_jerk")
    assert not check(straight([8, 8, 9.2, 8, 8, 8]), "lon_jerk")


def test_yaw_rate_on_a_circle():
    """A plan on a circle of radius R at speed v turns at v / R rad/s; the check is |rate| <= 0.95."""

    def arc(v, radius):
        t = np.arange(1, 7) * DT
        a = v * t / radius
        return np.stack([radius * np.sin(a), radius * (1 - np.cos(a))], -1)

    assert check(arc(8.0, 20.0), "yaw_rate")  # 0.4 rad/s
    assert not check(arc(8.0, 6.0), "yaw_rate")  # 1.33 rad/s


def test_batched_shapes_match_one_at_a_time():
    rng = np.random.default_rng(0)
    plans = straight([8.0] * 6) + rng.normal(0, 0.4, (3, 4, 6, 2))
    batched = plan_comfort(plans, DT)
    assert batched.shape == (3, 4, len(COMFORT_CHECKS))
    for i in np.ndindex(3, 4):
        np.testing.assert_array_equal(batched[i], plan_comfort(plans[i], DT))


@pytest.mark.parametrize("agent", ["ad-mlp", "ltf"])
def test_equals_the_evaluators_com_on_the_executed_plans(agent):
    """Scored as driven plans, the checks give the evaluator's per-frame COM exactly."""
    scene = load_scene(resolve_scene("straight_lead"))
    record = run_episode(scene, make_agent(agent), 0, SimConfig(max_steps=30), agent)
    score = score_episode(record.to_scoring())
    ours = plan_comfort(record.arrays.plan, record.meta.get("plan_dt", DT)).all(-1)
    np.testing.assert_array_equal(ours[score.frame_index], score.frame_metrics[:, SubMetric.COM] == 1.0)


def test_equals_the_evaluator_on_jittered_plans():
    """The recorded plans replaced by jittered ones (noise the size of an out-of-distribution
    base plan's): some frames pass, most fail, and the evaluator's COM agrees frame by frame."""
    scene = load_scene(resolve_scene("straight_lead"))
    record = run_episode(scene, make_agent("ad-mlp"), 0, SimConfig(max_steps=30), "ad-mlp")
    rng = np.random.default_rng(1)
    plan = record.arrays.plan
    jittered = plan + rng.normal(0, 0.3, plan.shape) * (rng.random(len(plan)) < 0.7)[:, None, None]
    record = dataclasses.replace(record, arrays=record.arrays.replace(plan=jittered))
    score = score_episode(record.to_scoring())
    ours = plan_comfort(jittered, record.meta.get("plan_dt", DT)).all(-1)[score.frame_index]
    assert 0 < ours.sum() < 0.6 * len(ours)
    np.testing.assert_array_equal(ours, score.frame_metrics[:, SubMetric.COM] == 1.0)
