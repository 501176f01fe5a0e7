import numpy as np
import pytest

from mpa.counterfactual.augment import AugmentConfig
from mpa.counterfactual.beam import BeamConfig, beam_search
from mpa.errors import InputError
from mpa.registry import make_agent
from mpa.scene.catalog import resolve_scene
from mpa.scene.io import load_scene
from mpa.sim.engine import Engine


@pytest.fixture(scope="module")
def engine():
    return Engine(load_scene(resolve_scene("straight_lead")))


def test_identity_augmentation_reproduces_the_reference_rollout(engine):
    agent = make_agent("route-follower")
    ident = AugmentConfig(rotations_deg=(0.0,), scales=(1.0,), noise_std=0.0)
    st = engine.reset(1, seed=0)
    steps = beam_search(engine, st, agent, BeamConfig(horizon=6, beams=1, augment=ident))
    ref = st
    for s in steps:
        plan = agent.plan_batch(engine, ref)
        np.testing.assert_allclose(s.plans[0], plan[0])
        ref, out = engine.step_plans(ref, plan)
        np.testing.assert_allclose(s.rewards[0], out.rewards[0])
    assert len(steps) == 6 and all(s.kept.sum() == 1 for s in steps)


def test_beam_keeps_exactly_k_and_ranks_by_cumulative_reward(engine):
    st = engine.reset(1, seed=0)
    steps = beam_search(engine, st, make_agent("route-follower"), BeamConfig(horizon=3, beams=4, lateral_limit=5.0))
    for s in steps:
        assert s.kept.sum() == 4
        alive = ~s.rejected_lateral & ~s.rejected_reward & ~s.collided
        assert s.cumulative[s.kept].min() >= s.cumulative[alive & ~s.kept].max()
    assert len(steps[1].plans) == 4 * 21  # every kept beam branches into the 21 behaviours


def test_filters_drop_what_they_should(engine):
    st = engine.reset(1, seed=0)
    steps = beam_search(engine, st, make_agent("route-follower"), BeamConfig(horizon=5, beams=3, lateral_limit=0.02))
    for s in steps:  # rotated branches drift sideways after a few steps
        np.testing.assert_array_equal(s.rejected_lateral, s.lateral > 0.02)
        assert not s.kept[s.rejected_lateral].any()
    assert any(s.rejected_lateral.any() for s in steps)
    strict = beam_search(
        engine, st, make_agent("route-follower"), BeamConfig(horizon=1, beams=3, lateral_limit=5.0, min_step_reward=1.5)
    )
    r = strict[0]
    w = r.rewards.sum(1)
    np.testing.assert_array_equal(r.rejected_reward, w < 1.5)
    assert not r.kept[r.rejected_reward].any()


def test_bad_configs():
    with pytest.raises(InputError):
        BeamConfig(beams=0)
    with pytest.raises(InputError):
        BeamConfig(lateral_limit=0.0)
