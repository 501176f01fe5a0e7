"""The reward scale: when can progress outbid a collision inside the look-ahead?"""

import numpy as np
import pytest

from mpa.counterfactual.oracle import rank
from mpa.sim.rewards import Principle, collision_margin, min_collision_weight, progress_bound

T, GAMMA, V, DT = 5, 0.9, 13.9, 0.25


def _q(rewards: np.ndarray) -> np.ndarray:
    """(4,) discounted per-principle return of (T, 4) per-step rewards."""
    return ((GAMMA ** np.arange(len(rewards)))[:, None] * rewards).sum(0)


def test_the_progress_bound_and_the_collision_weight_that_beats_it():
    geometric = 1 + 0.9 + 0.81 + 0.729 + 0.6561
    assert progress_bound(T, GAMMA, V, DT, 1.0) == pytest.approx(13.9 * 0.25 * geometric)
    assert min_collision_weight(1.0, T, GAMMA, V, DT) == pytest.approx(13.9 * 0.25 * geometric / 0.6561)
    assert collision_margin((1, 1, 20, 1), T, GAMMA, V, DT) == pytest.approx(20 * 0.6561 - 13.9 * 0.25 * geometric)


@pytest.mark.parametrize("delta", [-0.01, 0.01])
def test_the_margin_decides_whether_a_fast_plan_that_collides_last_outranks_a_safe_stop(delta):
    fast = np.zeros((T, 4))
    fast[:, Principle.ROUTE] = V * DT  # full speed every step
    fast[-1, Principle.COLLISION] = -1.0  # and a collision at the look-ahead's last step
    stop = np.zeros((T, 4))  # no progress, no collision
    w = np.array([1.0, 1.0, min_collision_weight(1.0, T, GAMMA, V, DT) + delta, 1.0])
    totals = rank(np.stack([_q(fast), _q(stop)]), w)
    margin = collision_margin(w, T, GAMMA, V, DT)
    assert np.sign(margin) == np.sign(delta)
    assert (totals[0] > totals[1]) == (margin < 0)  # the collision wins only below the bound
