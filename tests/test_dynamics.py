import math

import numpy as np

from mpa.config import VehicleParams
from mpa.sim.dynamics import KinematicBicycle


def test_forward_matches_hand_integration():
    m = KinematicBicycle(VehicleParams(), dt=0.25)
    s = np.array([1.0, 2.0, 0.3, 5.0, 0.05])
    u = np.array([1.0, 0.1])
    v = 5.0 + 1.0 * 0.25
    d = 0.05 + 0.1 * 0.25
    x = 1.0 + v * math.cos(0.3) * 0.25
    y = 2.0 + v * math.sin(0.3) * 0.25
    yaw = 0.3 + v * math.tan(d) / 2.7 * 0.25
    np.testing.assert_allclose(m.forward(s, u), [x, y, yaw, v, d], atol=1e-12)


def test_controls_are_clipped_to_hugsim_limits():
    m = KinematicBicycle()
    nxt = m.forward(np.zeros(5), np.array([10.0, 1.0]))
    assert math.isclose(nxt[3], 2.0 * 0.25)
    assert math.isclose(nxt[4], math.radians(15) * 0.25)


def test_forward_inverse_round_trip_batched_and_unbatched():
    m = KinematicBicycle()
    rng = np.random.default_rng(0)
    s = np.column_stack([rng.normal(size=(64, 3)), rng.uniform(0, 15, 64), rng.uniform(-0.3, 0.3, 64)])
    u = np.column_stack([rng.uniform(-2, 2, 64), rng.uniform(-0.2, 0.2, 64)])
    nxt = m.forward(s, u)
    np.testing.assert_allclose(m.inverse(s, nxt), u, atol=1e-9)
    assert m.is_consistent(s, nxt).all()
    for i in range(3):
        np.testing.assert_allclose(m.forward(s[i], u[i]), nxt[i], atol=1e-12)
