"""Batched episodes (``mpa.episodes.batch``): every world's record equals the record of the
same episode run alone, for every kind of agent, also when worlds finish at different steps."""

from __future__ import annotations

import numpy as np
import pytest

from mpa.agents.route_follower import RouteFollower
from mpa.config import SimConfig
from mpa.episodes.batch import WorldGroup, run_batch
from mpa.episodes.runner import run_episode
from mpa.errors import InputError
from mpa.registry import make_agent
from mpa.scene.catalog import resolve_scene
from mpa.scene.io import load_scene

SEEDS = (0, 1, 2)


def assert_same_record(alone, batched) -> None:
    assert alone.meta == batched.meta
    assert alone.agent_names == batched.agent_names
    others = batched.arrays.as_dict()
    for key, value in alone.arrays.as_dict().items():
        other = others[key]
        assert value.dtype == other.dtype and value.shape == other.shape, key
        assert np.array_equal(value, other, equal_nan=True), key


@pytest.fixture(scope="module")
def straight():
    return load_scene(resolve_scene("straight_lead"))


def _alone(scene, name, seed, cfg):
    return run_episode(scene, make_agent(name, seed=seed), seed, cfg, name)


@pytest.mark.parametrize(
    "names",
    [
        ("route-follower", "ltf", "ad-mlp"),
        ("diffusion", "oracle:ad-mlp"),
        ("mpa:ltf", "mpa:ad-mlp+no-q"),
    ],
)
def test_batch_equals_alone(straight, names):
    cfg = SimConfig(max_steps=6)
    records = run_batch(straight, [WorldGroup(n, make_agent(n, seed=7), SEEDS) for n in names], cfg)
    assert [(r.meta["agent"], r.meta["seed"]) for r in records] == [(n, s) for n in names for s in SEEDS]
    for rec in records:
        assert_same_record(_alone(straight, rec.meta["agent"], rec.meta["seed"], cfg), rec)


def test_a_batch_of_eight_equals_alone(straight):
    """8 worlds: the default batch of ``mpa eval`` (160 adapter chains in one denoising batch)."""
    cfg = SimConfig(max_steps=3)
    seeds = tuple(range(8))
    records = run_batch(straight, [WorldGroup("mpa:ltf", make_agent("mpa:ltf"), seeds)], cfg)
    for rec in records:
        assert_same_record(_alone(straight, "mpa:ltf", rec.meta["seed"], cfg), rec)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["mpa:ltf+ddpm", "mpa:ltf+no-adapter", "mpa:vad+guide=1", "vad", "bc-safe"])
def test_batch_equals_alone_options(straight, name):
    cfg = SimConfig(max_steps=4)
    records = run_batch(straight, [WorldGroup(name, make_agent(name), SEEDS)], cfg)
    for rec in records:
        assert_same_record(_alone(straight, name, rec.meta["seed"], cfg), rec)


def test_worlds_that_finish_early_leave_the_batch(straight):
    """The naive driver (ignores agents) hits the lead car; the others drive on: the batch
    shrinks and the remaining worlds' records stay those of their runs alone."""
    cfg = SimConfig(max_steps=60)
    naive = run_episode(straight, RouteFollower(ignore_agents=True), 0, cfg, "naive")
    assert naive.meta["termination"] == "collision_agent" and naive.meta["steps"] < 60
    steps = []
    groups = [
        WorldGroup("naive", RouteFollower(ignore_agents=True), (0, 1)),
        WorldGroup("ad-mlp", make_agent("ad-mlp"), (0, 1)),
    ]
    records = run_batch(straight, groups, cfg, progress=steps.append)
    assert steps[0] == 4 and steps[-1] < 4  # worlds left the batch
    assert sum(steps) == sum(r.meta["steps"] for r in records)
    assert_same_record(naive, records[0])
    assert_same_record(_alone(straight, "ad-mlp", 1, cfg), records[3])


def test_batch_refuses_a_shared_agent(straight):
    agent = make_agent("route-follower")
    with pytest.raises(InputError, match="its own agent"):
        run_batch(straight, [WorldGroup("a", agent, (0,)), WorldGroup("b", agent, (1,))])
    with pytest.raises(InputError, match="at least one episode"):
        run_batch(straight, [])


def test_agent_refuses_other_worlds_than_reset(straight):
    from mpa.sim.engine import Engine

    engine = Engine(straight)
    state = engine.reset_worlds([0, 1])
    agent = make_agent("mpa:ad-mlp")
    agent.reset(engine, state, seeds=[0, 1])
    with pytest.raises(InputError, match="2 worlds"):
        agent.act(engine, state.take([0, 1, 1]))
