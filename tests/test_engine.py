import dataclasses

import numpy as np
import pytest

from mpa.config import SimConfig
from mpa.episodes.runner import run_episode
from mpa.errors import InputError
from mpa.registry import make_agent
from mpa.sim.engine import Engine
from mpa.sim.rewards import Principle
from tests.conftest import car, straight_scene


def straight_plans(b, v=8.0):
    return np.stack([np.arange(1, 7) * 0.5 * v, np.zeros(6)], -1)[None].repeat(b, 0)


def test_collision_with_agent_terminates_at_known_step():
    rows = np.zeros((1, 80, 4))
    rows[0, :, 0] = 30.0  # parked car, rear at 27.75
    eng = Engine(straight_scene([car("p")], rows))
    st = eng.reset(1)
    # ego at 8 m/s: front = 1.5 + 2 t_step; hits when front >= 27.75
    for step in range(1, 40):
        st, out = eng.step(st, np.zeros((1, 2)))
        if out.terminated[0]:
            break
    assert out.collision_agent[0] and out.rewards[0, Principle.COLLISION] == -1.0
    assert step == int(np.ceil((27.75 - 1.5) / 2.0))


def test_static_collision_needs_more_than_100_points():
    pts = np.stack(
        np.meshgrid(np.linspace(20.2, 21.8, 11), np.linspace(-0.6, 0.6, 10), np.linspace(0.2, 1.2, 2)), -1
    ).reshape(-1, 3)
    eng = Engine(straight_scene(obstacles=pts))  # 220 points in a block ahead
    st = eng.reset(1)
    for _ in range(20):
        st, out = eng.step(st, np.zeros((1, 2)))
        if out.terminated[0]:
            break
    assert out.collision_static[0]
    eng2 = Engine(straight_scene(obstacles=pts[:90]))
    st = eng2.reset(1)
    for _ in range(20):
        st, out = eng2.step(st, np.zeros((1, 2)))
    assert not out.collision_static.any()


def test_off_route_and_route_completion_and_step_limit():
    eng = Engine(straight_scene())
    st = eng.reset(1)
    st = st.replace(ego=st.ego + [0, 11.0, 0, 0, 0])
    st, out = eng.step(st, np.zeros((1, 2)))
    assert out.off_route[0] and out.terminated[0] and out.off_road[0]
    st = eng.reset(1).replace(ego=np.array([[175.0, 0, 0, 8.0, 0]]))
    st, out = eng.step(st, np.zeros((1, 2)))
    assert out.route_complete[0] and out.terminated[0]
    short = Engine(straight_scene(), SimConfig(max_steps=3))
    st = short.reset(1)
    for _ in range(3):
        st, out = short.step(st, np.zeros((1, 2)))
    assert out.truncated[0] and not out.terminated[0] and st.done[0]


def test_reward_signs():
    eng = Engine(straight_scene())
    st = eng.reset(2).replace(
        ego=np.array([[10.0, 0, 0, 8.0, 0], [10.0, 2.0, 0, 20.0, 0]]), progress=np.array([10.0, 10.0])
    )
    st, out = eng.step(st, np.zeros((2, 2)))
    r = out.rewards
    assert r[0, Principle.ROUTE] == pytest.approx(2.0) and r[1, Principle.ROUTE] == pytest.approx(5.0)
    assert r[0, Principle.DIST] == pytest.approx(0.0, abs=1e-9) and r[1, Principle.DIST] == pytest.approx(-2.0)
    assert r[0, Principle.SPEED] == 0.0 and r[1, Principle.SPEED] == pytest.approx(-(20.0 - 13.9))
    assert (r[:, Principle.COLLISION] == 0).all()


def test_batched_engine_equals_single_runs():
    rows = np.zeros((2, 80, 4))
    rows[0, :, 0], rows[0, :, 3] = 25.0, 0.0
    rows[1, 0] = [60.0, 0.0, np.pi, 5.0]
    scene = straight_scene([car("idm", "idm", lanes=["l0"], v0=4.0), car("cv", "constant_velocity")], rows)
    eng = Engine(scene)
    rng = np.random.default_rng(3)
    plans = straight_plans(5) * rng.uniform(0.5, 1.5, (5, 1, 1)) + rng.normal(0, 0.2, (5, 6, 2)) * [0, 1]
    batch = eng.reset(5, seed=7)
    outs = []
    for _ in range(12):
        batch, out = eng.step_plans(batch, plans)
        outs.append(out.rewards)
    for i in range(5):
        single = eng.reset(1, seed=7)
        for k in range(12):
            single, out = eng.step_plans(single, plans[i : i + 1])
            np.testing.assert_allclose(out.rewards[0], outs[k][i], atol=1e-9)
        np.testing.assert_allclose(single.ego[0], batch.ego[i], atol=1e-9)
        np.testing.assert_allclose(single.agents[0], batch.agents[i], atol=1e-9)


def test_fork_rolls_candidates_out_of_one_state():
    eng = Engine(straight_scene())
    st = eng.reset(1)
    for _ in range(4):
        st, _ = eng.step_plans(st, straight_plans(1))
    forks = st.fork(0, 3)
    speeds = np.array([4.0, 8.0, 12.0])
    plans = np.stack([straight_plans(1, v)[0] for v in speeds])
    end, rewards = eng.rollout_plans(forks, plans, steps=5)
    assert rewards.shape == (5, 3, 4)
    progress = rewards[..., Principle.ROUTE].sum(0)
    assert progress[0] < progress[1] < progress[2]
    np.testing.assert_array_equal(st.ego, forks.ego[:1])  # the original is untouched


def test_idm_follows_leader_without_collision():
    rows = np.zeros((1, 200, 4))
    rows[0, 0] = [30.0, 0.0, 0.0, 2.0]
    scene = straight_scene([car("lead", "idm", lanes=["l0"], v0=3.0)], rows, steps=200)
    rec = run_episode(scene, make_agent("route-follower"), seed=0, config=SimConfig(max_steps=120))
    assert not rec.arrays.collision.any()
    gaps = rec.arrays.agent_boxes[:, 0, 0] - rec.arrays.ego_box[:, 0]
    assert gaps.min() > 3.75  # half lengths 2.25 + 1.5 plus some room


def test_same_seed_same_numbers_and_seed_matters():
    from mpa.scene.catalog import resolve_scene
    from mpa.scene.io import load_scene

    scene = load_scene(resolve_scene("straight_lead"))
    cfg = SimConfig(max_steps=40)
    a = run_episode(scene, make_agent("route-follower"), seed=5, config=cfg)
    b = run_episode(scene, make_agent("route-follower"), seed=5, config=cfg)
    c = run_episode(scene, make_agent("route-follower"), seed=6, config=cfg)
    for f in dataclasses.fields(a.arrays):
        np.testing.assert_array_equal(getattr(a.arrays, f.name), getattr(b.arrays, f.name), err_msg=f.name)
    assert not np.array_equal(a.arrays.agent_boxes, c.arrays.agent_boxes)


def test_attacker_closes_in_on_the_ego():
    rows = np.zeros((1, 80, 4))
    rows[0, 0] = [40.0, 3.0, np.pi, 6.0]
    scene = straight_scene([car("att", "attacker", v_max=12.0)], rows)
    eng = Engine(scene)
    st = eng.reset(1)
    d0 = np.hypot(*(st.agents[0, 0, :2] - st.ego[0, :2]))
    for _ in range(8):
        st, out = eng.step(st, np.zeros((1, 2)))
        if out.terminated[0]:
            break
    d1 = np.hypot(*(st.agents[0, 0, :2] - st.ego[0, :2]))
    assert d1 < d0 - 10.0


def test_the_attacker_search_runs_for_attackers_only_with_the_same_result():
    """attacker_step over the attacker columns alone gives exactly the rows the search over
    every agent gives them (the other agents still count as obstacles)."""
    from mpa.sim.agents import ATTACKER, attacker_step

    rows = np.zeros((5, 80, 4))
    rows[:, 0] = [
        [40.0, 3.0, np.pi, 6.0],
        [20.0, 0.0, 0.0, 5.0],
        [60.0, -3.0, np.pi, 8.0],
        [30.0, 3.0, 0.0, 4.0],
        [80.0, 0.0, np.pi, 9.0],
    ]
    agents = [car("a0", "attacker", v_max=12.0), car("i1", "idm", lanes=["l0"]), car("a2", "attacker", v_max=10.0)]
    agents += [car("i3", "idm", lanes=["l0"]), car("i4", "idm", lanes=["l0"])]
    eng = Engine(straight_scene(agents, rows))
    st = eng.reset(3)
    for _ in range(3):
        st, _ = eng.step(st, np.array([[1.0, 0.0], [0.0, 0.05], [-1.0, 0.0]]))
    cols = np.flatnonzero(eng.ctx.agents.controller == ATTACKER)
    assert list(cols) == [0, 2]
    args = (eng.ctx.agents, st.agents, st.agent_valid, st.ego, 0.25, 0.75)
    np.testing.assert_array_equal(attacker_step(*args, cols), attacker_step(*args)[:, cols])


def test_pedestrian_waits_then_walks():
    from mpa.scene.model import AgentSpec

    rows = np.zeros((1, 80, 4))
    rows[0, 0] = [50.0, 5.0, -np.pi / 2, 0.0]
    ped = AgentSpec(
        "p", "pedestrian", 0.6, 0.6, 1.8, "pedestrian", {"path": [[50, 5], [50, -5]], "speed": 1.0, "start_time": 1.0}
    )
    eng = Engine(straight_scene([ped], rows))
    st = eng.reset(1)
    ys = []
    for _ in range(8):
        st, _ = eng.step(st, np.zeros((1, 2)))
        ys.append(st.agents[0, 0, 1])
    assert ys[2] == pytest.approx(5.0) and ys[-1] == pytest.approx(5.0 - 1.0 * 1.0)


def test_bad_controls_and_plans_raise():
    eng = Engine(straight_scene())
    st = eng.reset(2)
    with pytest.raises(InputError):
        eng.step(st, np.zeros((3, 2)))
    with pytest.raises(InputError):
        eng.step(st, np.full((2, 2), np.nan))
    with pytest.raises(InputError):
        eng.step_plans(st, np.zeros((2, 5, 2)))


def test_compiled_leader_search_matches_numpy_reference():
    from mpa.sim import agents as ag
    from tests.conftest import straight_scene as mk

    rng = np.random.default_rng(0)
    n = 12
    rows = np.zeros((n, 80, 4))
    rows[:, 0, 0] = rng.uniform(0, 150, n)
    rows[:, 0, 1] = rng.normal(0, 1.0, n)
    scene = mk([car(f"c{i}", "idm", lanes=["l0"]) for i in range(n)], rows)
    eng = Engine(scene)
    st = eng.reset(6)
    agents = st.agents + rng.normal(0, 2.0, st.agents.shape) * [1, 0.5, 0.05, 0]
    c = eng.ctx.agents
    others = np.concatenate([agents[..., :2], st.ego[:, None, :2]], 1)
    lens = np.concatenate([np.broadcast_to(c.length, (6, n)), np.full((6, 1), 3.0)], 1)
    widths = np.concatenate([np.broadcast_to(c.width, (6, n)), np.full((6, 1), 1.6)], 1)
    ok = np.ones((6, n + 1), bool)
    follower = rng.uniform(size=(6, n)) < 0.8
    from mpa.sim._leader_kernel import find_leaders

    g1, l1 = find_leaders(
        np.ascontiguousarray(agents[..., :2]),
        np.ascontiguousarray(agents[..., 2]),
        st.agent_s,
        follower,
        others,
        lens,
        widths,
        ok,
        c.path,
        c.path_total,
        ag.PATH_SPACING,
        c.lane_half_width,
        c.length,
        ag.LOOKAHEAD,
        ag.LOOKAHEAD_SAMPLES,
    )
    g2, l2 = ag.find_leaders_numpy(c, agents, st.agent_s, follower, others, lens, widths, ok)
    np.testing.assert_allclose(g1, g2)
    np.testing.assert_array_equal(l1, l2)
    assert np.isfinite(g1).sum() > 10  # the case actually has leaders
