import numpy as np
import pytest

from mpa.counterfactual.augment import augment
from mpa.counterfactual.oracle import oracle_q, rank
from mpa.errors import InputError
from mpa.sim.engine import Engine
from mpa.sim.rewards import Principle
from tests.conftest import car, straight_scene


def test_21_behaviours_with_mode_labels():
    base = np.stack([np.arange(1, 7) * 4.0, np.zeros(6)], -1)
    c = augment(base)
    assert c.plans.shape == (21, 6, 2) and c.modes.shape == (21, 2)
    k = [i for i, m in enumerate(c.modes) if tuple(m) == (1, 3)][0]  # 0 degrees, scale 1
    np.testing.assert_allclose(c.plans[k], base)
    k = [i for i, m in enumerate(c.modes) if tuple(m) == (2, 6)][0]  # +5 degrees, scale 2
    np.testing.assert_allclose(c.plans[k][-1], 2 * 24.0 * np.array([np.cos(np.radians(5)), np.sin(np.radians(5))]))
    noisy = augment(base, rng=np.random.default_rng(0))
    assert 0.03 < np.std(noisy.plans - c.plans) < 0.07
    with pytest.raises(InputError):
        augment(np.full((6, 2), np.nan))


def test_oracle_prefers_progress_and_punishes_collision():
    rows = np.zeros((1, 80, 4))
    rows[0, :, 0] = 14.0  # parked car ahead: reached within 1.25 s only by speeding up
    eng = Engine(straight_scene([car("p")], rows))
    st = eng.reset(1)
    base = np.stack([np.arange(1, 7) * 4.0, np.zeros(6)], -1)
    c = augment(base)
    q = oracle_q(eng, st, c.plans, horizon=5)
    assert q.shape == (21, 4)
    slow = [i for i, m in enumerate(c.modes) if tuple(m) == (1, 0)][0]
    fast = [i for i, m in enumerate(c.modes) if tuple(m) == (1, 6)][0]
    assert q[fast, Principle.ROUTE] > q[slow, Principle.ROUTE]
    assert q[fast, Principle.COLLISION] < 0 and q[slow, Principle.COLLISION] == 0
    # weights change the ranking
    w_progress = rank(q, [1, 0, 0, 0])
    w_safety = rank(q, [0, 0, 1, 0], enabled=[1, 1, 1, 1])
    assert (
        np.argmax(w_progress) != np.argmax(w_safety)
        or q[:, Principle.COLLISION].max() == q[np.argmax(w_progress), Principle.COLLISION]
    )
    np.testing.assert_allclose(rank(q, [1, 1, 1, 1], enabled=[0, 0, 0, 0]), 0.0)
