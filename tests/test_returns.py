"""Candidate returns with the braking tail: the fallback stops the ego as fast as HUGSIM's
vehicle can, on the route, and a plan that cannot be braked out of a collision counts as one."""

import numpy as np
import pytest

from mpa.counterfactual.returns import BRAKING_TAIL, TAIL_COUNTS, braking_plans, candidate_returns
from mpa.errors import InputError
from mpa.sim.engine import Engine
from mpa.sim.rewards import Principle
from tests.conftest import car, straight_scene


def _parked_car_at(x: float) -> Engine:
    rows = np.zeros((1, 80, 4))
    rows[0, :, 0] = x
    return Engine(straight_scene([car("p")], rows))


def test_braking_plans_cover_the_stopping_distance_along_the_route():
    eng = Engine(straight_scene())
    st = eng.reset(1)  # the expert's first row: x = 0, v = 8 m/s
    plan = braking_plans(eng, st)[0]
    # hand-computed: v t - a t^2 / 2 with a = 2 m/s^2 until the stop at 4 s (16 m)
    t = np.arange(1, 7) * 0.5
    expected = np.where(t < 4.0, 8.0 * t - t**2, 16.0)
    np.testing.assert_allclose(plan[:, 0], expected, atol=1e-9)
    np.testing.assert_allclose(plan[:, 1], 0.0, atol=1e-9)
    stopped = st.replace(ego=st.ego.copy())
    stopped.ego[:, 3] = 0.0
    np.testing.assert_allclose(braking_plans(eng, stopped), 0.0, atol=1e-9)


def test_the_tail_brakes_to_a_stop_within_the_vehicle_limits():
    eng = Engine(straight_scene())
    st = eng.reset(1)
    out = candidate_returns(eng, st, braking_plans(eng, st), horizon=1, gamma=0.9, tail=BRAKING_TAIL)
    assert out.rewards.shape == (1, 1, 4) and out.tail_rewards.shape == (BRAKING_TAIL, 1, 4)
    assert not out.doomed[0]
    # the fallback's own progress: 16 m at 2 m/s^2 from 8 m/s (the tracker's lag on top)
    travelled = np.concatenate([out.rewards, out.tail_rewards])[:, 0, Principle.ROUTE].sum()
    assert 14.0 < travelled < 20.0
    assert np.abs(out.tail_rewards[-4:, 0, Principle.ROUTE]).max() < 0.05  # and stands still
    progress = np.concatenate([out.rewards, out.tail_rewards])[:, 0, Principle.ROUTE]
    assert np.all(progress >= -1e-9)


def test_a_plan_that_cannot_brake_out_of_a_collision_counts_as_one():
    eng = _parked_car_at(38.0)
    st = eng.reset(2)
    fast = np.stack([np.arange(1, 7) * 6.0, np.zeros(6)], -1)  # 12 m/s towards the parked car
    slow = np.stack([np.arange(1, 7) * 2.0, np.zeros(6)], -1)  # 4 m/s
    plans = np.stack([fast, slow])
    w = np.array([1.0, 1.0, 20.0, 1.0])
    paper = candidate_returns(eng, st, plans, horizon=5, gamma=0.9)  # T = 5 steps: 1.25 s
    assert np.all(paper.returns[:, Principle.COLLISION] == 0)  # neither collides within T
    assert paper.returns[0] @ w > paper.returns[1] @ w  # so progress ranks the fast one first
    tail = candidate_returns(eng, st, plans, horizon=5, gamma=0.9, tail=BRAKING_TAIL)
    np.testing.assert_array_equal(tail.rewards, paper.rewards)  # the plan's own steps are unchanged
    assert tail.doomed.tolist() == [True, False]  # braking from 12 m/s cannot stop before the car
    hit = np.flatnonzero(tail.tail_rewards[:, 0, Principle.COLLISION] < 0)
    assert len(hit) == 1 and np.all(tail.tail_rewards[hit[0] + 1 :, 0] == 0)  # a collision ends the episode
    seen = []  # the diagnostics hook sees every fallback step, with the rewards stored
    watch = lambda e, k, s, out: seen.append((k, out.rewards))  # noqa: E731
    candidate_returns(eng, st, plans, horizon=5, gamma=0.9, tail=BRAKING_TAIL, observe=watch)
    assert [k for k, _ in seen] == list(range(BRAKING_TAIL))
    np.testing.assert_array_equal(np.stack([r for _, r in seen]), tail.tail_rewards)
    # hand-computed: the doomed plan's collision return is one colliding step at T, the rest as before
    expected = paper.returns.copy()
    expected[0, Principle.COLLISION] = -(0.9**5)
    np.testing.assert_allclose(tail.returns, expected)
    assert tail.returns[1] @ w > tail.returns[0] @ w  # now the slow plan ranks first
    with pytest.raises(InputError, match="braking tail"):
        candidate_returns(eng, st, plans, horizon=5, gamma=0.9, tail=-1)
    with pytest.raises(InputError, match="obstacles_ahead"):
        candidate_returns(eng, st, plans, horizon=5, gamma=0.9, tail=1, tail_counts="anything")


def _doomed(eng: Engine, plans: np.ndarray) -> dict[str, list[bool]]:
    st = eng.reset(len(plans))
    return {
        c: candidate_returns(eng, st, plans, horizon=5, gamma=0.9, tail=BRAKING_TAIL, tail_counts=c).doomed.tolist()
        for c in TAIL_COUNTS
    }


def test_only_what_braking_cannot_avoid_dooms_a_plan_when_asked():
    fast = np.stack([np.arange(1, 7) * 6.0, np.zeros(6)], -1)  # 12 m/s
    slow = np.stack([np.arange(1, 7) * 2.0, np.zeros(6)], -1)  # 4 m/s
    # a parked car ahead and a static obstacle ahead: both counts doom the fast plan alone
    assert _doomed(_parked_car_at(38.0), np.stack([fast, slow])) == {c: [True, False] for c in TAIL_COUNTS}
    # a static obstacle: 400 points on a 2 m square (a collision is > 100 inside the ego box)
    wall = np.stack(np.meshgrid(*[np.arange(0.0, 2.0, 0.1)] * 2, [0.5]), -1).reshape(-1, 3) + [38.0, -1.0, 0.0]
    assert _doomed(Engine(straight_scene(obstacles=wall)), np.stack([fast, slow])) == {
        c: [True, False] for c in TAIL_COUNTS
    }
    # a follower replaying its log at 12 m/s from 20 m behind: it runs into the braking ego
    rows = np.zeros((1, 80, 4))
    rows[0, :, 0] = -20.0 + 3.0 * np.arange(80)
    rows[0, :, 3] = 12.0
    follower = Engine(straight_scene([car("f")], rows))
    paper = candidate_returns(follower, follower.reset(1), slow[None], horizon=5, gamma=0.9)
    assert paper.returns[0, Principle.COLLISION] == 0  # not within the plan's own T steps
    assert _doomed(follower, slow[None]) == {"collision_or_off_road": [True], "obstacles_ahead": [False]}
    # a plan that ends beside the road (y = 5.5 m; the road is 3.5 m either side): the fallback
    # starts off the road, which the collision principle counts, but nothing is there to hit
    aside = np.stack([np.arange(1, 7) * 2.0, np.linspace(1.0, 5.5, 6)], -1)
    assert _doomed(Engine(straight_scene()), aside[None]) == {
        "collision_or_off_road": [True],
        "obstacles_ahead": [False],
    }
