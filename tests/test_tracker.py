import numpy as np
import pytest

from mpa.config import TrackerParams
from mpa.errors import InputError
from mpa.sim.dynamics import KinematicBicycle
from mpa.sim.tracker import ILQRTracker


def straight(v, n=6, dt=0.5):
    return np.stack([np.arange(1, n + 1) * v * dt, np.zeros(n)], -1)


def closed_loop(plan_fn, v0, steps=24):
    """Drive the bicycle with the tracker re-planning every 0.25 s; return states."""
    trk, dyn = ILQRTracker(), KinematicBicycle()
    s = np.array([0.0, 0.0, 0.0, v0, 0.0])
    out = [s]
    for _ in range(steps):
        c, si = np.cos(s[2]), np.sin(s[2])
        world = plan_fn(s)
        local = np.stack(
            [
                c * (world[:, 0] - s[0]) + si * (world[:, 1] - s[1]),
                -si * (world[:, 0] - s[0]) + c * (world[:, 1] - s[1]),
            ],
            -1,
        )
        u = trk.track(local[None], s[3], s[4]).control[0]
        s = dyn.forward(s, u)
        out.append(s)
    return np.array(out)


def test_straight_plan_holds_speed_and_lane():
    r = ILQRTracker().track(straight(8.0)[None], 8.0, 0.0)
    assert abs(r.control[0, 0]) < 0.05 and abs(r.control[0, 1]) < 1e-6
    assert r.iterations_run[0] >= 1


def test_speed_up_and_stop_plans_give_signed_accelerations():
    trk = ILQRTracker()
    faster = trk.track(straight(10.0)[None], 6.0, 0.0).control[0, 0]
    stop = trk.track(np.zeros((1, 6, 2)) + [[0.5, 0.0]], 6.0, 0.0).control[0, 0]
    assert faster > 0.5 and stop < -1.0
    assert abs(stop) <= 3.0 + 1e-9  # tracker input bound


def test_curved_plan_steers_left_within_bounds():
    t = np.arange(1, 7) * 0.5
    r = 20.0
    ang = 8.0 * t / r
    plan = np.stack([r * np.sin(ang), r * (1 - np.cos(ang))], -1)
    res = ILQRTracker().track(plan[None], 8.0, 0.0)
    assert res.control[0, 1] > 0
    assert np.all(np.abs(res.inputs[..., 1]) <= 0.4 + 1e-9)
    assert np.all(np.abs(res.states[..., 4]) <= np.pi / 3 + 1e-9)


def test_closed_loop_tracking_converges_on_a_curve_and_stops():
    r = 25.0

    def arc_plan(s):
        th = np.arctan2(s[0], r - s[1]) + 8.0 * np.arange(1, 7) * 0.5 / r
        return np.stack([r * np.sin(th), r - r * np.cos(th)], -1)

    states = closed_loop(arc_plan, 8.0, steps=40)
    radial = np.hypot(states[:, 0], states[:, 1] - r)
    # stays within a third of a lane of the arc (the heading reference of each waypoint is
    # the chord direction, so the tracker cuts the curve slightly), and settles
    assert np.abs(radial[-10:] - r).max() < 0.8
    assert np.ptp(radial[-10:]) < 0.05

    def stop_plan(s):  # waypoints closing in on a stop line at x = 20
        x = s[0] + (20.0 - s[0]) * np.arange(1, 7) / 6.0
        return np.stack([x, np.zeros(6)], -1)

    stopped = closed_loop(stop_plan, 6.0, steps=60)
    assert stopped[-1, 3] < 0.5 and abs(stopped[-1, 0] - 20.0) < 1.5


def test_batched_equals_single_and_numba_equals_numpy():
    rng = np.random.default_rng(1)
    plans = np.cumsum(rng.uniform(1, 5, (21, 6, 2)) * [1, 0.2], axis=1)
    speeds = rng.uniform(0, 12, 21)
    steer = rng.uniform(-0.1, 0.1, 21)
    fast = ILQRTracker().track(plans, speeds, steer)
    ref = ILQRTracker(backend="numpy").track(plans, speeds, steer)
    np.testing.assert_allclose(fast.control, ref.control, atol=1e-9)
    np.testing.assert_array_equal(fast.iterations_run, ref.iterations_run)
    for i in (0, 7, 20):
        one = ILQRTracker().track(plans[i], speeds[i], steer[i])
        np.testing.assert_allclose(one.control[0], fast.control[i], atol=1e-12)


def test_fixed_iteration_count_is_respected():
    res = ILQRTracker(TrackerParams(iterations=3)).track(straight(8.0)[None] * [1, 1.1], 5.0, 0.0)
    assert res.iterations_run[0] <= 3


@pytest.mark.parametrize(
    "bad",
    [np.full((6, 2), np.nan), np.zeros((6, 3)), np.zeros((1,)), np.array([[np.inf, 0]] * 6)],
)
def test_bad_plans_raise(bad):
    with pytest.raises(InputError):
        ILQRTracker().track(bad, 5.0, 0.0)


def test_bad_parameters_raise():
    with pytest.raises(InputError):
        TrackerParams(iterations=0)
    with pytest.raises(InputError):
        TrackerParams(max_acceleration=-1.0)


def test_out_of_range_sim_and_vehicle_parameters_raise():
    from mpa.config import SimConfig, VehicleParams

    with pytest.raises(InputError, match="dt"):
        SimConfig(dt=-0.25)
    with pytest.raises(InputError, match="max_steer"):
        VehicleParams(max_steer=2.0)
    with pytest.raises(InputError, match="traffic_jitter"):
        SimConfig(traffic_jitter=1.5)
