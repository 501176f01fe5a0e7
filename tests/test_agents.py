"""The agent protocol, the registry and the one oracle."""

import json
import subprocess
import sys

import numpy as np
import pytest

from mpa.agents.base import NO_CANDIDATE, Agent, Decision
from mpa.config import SimConfig
from mpa.counterfactual.oracle import OracleAgent
from mpa.episodes.runner import SelectionConfig, run_episode
from mpa.errors import InputError, UnknownName
from mpa.registry import BASE_POLICIES, entry, installed_agents, known_agents, make_agent
from mpa.scene.catalog import resolve_scene
from mpa.scene.io import load_scene
from mpa.sim.engine import Engine
from tests.conftest import REPO


@pytest.fixture(scope="module")
def scene():
    return load_scene(resolve_scene("straight_lead"))


@pytest.mark.parametrize("name", installed_agents() + ["oracle:ltf", "oracle:route-follower", "mpa:ad-mlp+no-q"])
def test_every_agent_implements_the_protocol(name, scene):
    engine = Engine(scene)
    state = engine.reset(1, seed=0)
    agent = make_agent(name, seed=0)
    assert isinstance(agent, Agent)
    agent.reset(engine, state)
    d = agent.act(engine, state)
    assert isinstance(d, Decision) and d.batch_size == 1 and d.plan.shape == (1, 6, 2)
    assert np.all(np.isfinite(d.plan)) and np.all(np.isfinite(d.base_plan))
    if agent.selects:  # the driven plan is the chosen candidate
        assert d.num_candidates > 0 and 0 <= d.chosen[0] < d.num_candidates
        np.testing.assert_array_equal(d.plan[0], d.candidates[0, d.chosen[0]])
    else:
        assert d.num_candidates == 0 and d.chosen[0] == NO_CANDIDATE
        np.testing.assert_array_equal(d.plan, d.base_plan)


def test_a_policy_agent_must_be_reset_on_the_engine_it_acts_on(scene):
    engine = Engine(scene)
    state = engine.reset(1, seed=0)
    agent = make_agent("ad-mlp")
    with pytest.raises(InputError, match="reset"):
        agent.act(engine, state)
    agent.reset(engine, state)
    agent.act(engine, state)
    with pytest.raises(InputError, match="reset"):
        agent.act(Engine(scene), state)  # another engine: the history is not its episode


def test_reset_starts_the_history_a_policy_plans_from(scene):
    """Two resets at the same state give the same plan; planning after a step without a reset
    uses the pose history (so the plan may differ), and a reset with that history reproduces it."""
    engine = Engine(scene)
    s0 = engine.reset(1, seed=0)
    agent = make_agent("ltf")
    agent.reset(engine, s0)
    p0 = agent.plan_batch(engine, s0)
    s1, _ = engine.step_plans(s0, p0)
    p1 = agent.plan_batch(engine, s1)
    agent.reset(engine, s1, history=[s0.ego[0]])
    np.testing.assert_array_equal(agent.plan_batch(engine, s1), p1)
    agent.reset(engine, s0)
    np.testing.assert_array_equal(agent.plan_batch(engine, s0), p0)


def test_decision_shapes_are_checked():
    d = Decision.of_plans(np.zeros((2, 6, 2)))
    assert d.candidates.shape == (2, 0, 6, 2) and list(d.chosen) == [NO_CANDIDATE] * 2
    with pytest.raises(InputError, match="inconsistent Decision"):
        Decision(
            np.zeros((1, 6, 2)),
            np.zeros((1, 6, 2)),
            np.zeros((1, 3, 6, 2)),
            np.zeros((1, 2, 4)),
            np.zeros((1, 3)),
            np.zeros(1, np.int64),
        )


def test_select_oracle_is_the_oracle_agent(scene):
    """``--select oracle`` around an agent and the agent ``oracle:AGENT`` are one oracle: the
    same candidates from the same random stream, the same choices, the same record."""
    cfg = SimConfig(max_steps=12)
    for base in ("route-follower", "ad-mlp"):
        selected = run_episode(scene, make_agent(base), 3, cfg, base, selection=SelectionConfig(mode="oracle"))
        named = run_episode(scene, make_agent(f"oracle:{base}", seed=3), 3, cfg, f"oracle:{base}")
        theirs = named.arrays.as_dict()
        for k, v in selected.arrays.as_dict().items():
            np.testing.assert_array_equal(v, theirs[k], err_msg=k)
        assert (selected.arrays.chosen >= 0).all() and selected.arrays.candidates.shape[1] == 21


def test_candidates_are_recorded_without_changing_the_drive(scene):
    cfg = SimConfig(max_steps=10)
    plain = run_episode(scene, make_agent("ad-mlp"), 0, cfg)
    shown = run_episode(scene, make_agent("ad-mlp"), 0, cfg, selection=SelectionConfig(candidates=True))
    np.testing.assert_array_equal(plain.arrays.ego_state, shown.arrays.ego_state)
    assert shown.arrays.candidates.shape[1] == 21 and (shown.arrays.chosen == NO_CANDIDATE).all()
    assert np.isfinite(shown.arrays.candidate_q_true).all()


def test_the_oracle_reranks_an_mpa_agents_own_candidates(scene):
    engine = Engine(scene)
    state = engine.reset(1, seed=0)
    mpa = make_agent("mpa:ad-mlp", seed=0)
    oracle = OracleAgent(make_agent("mpa:ad-mlp", seed=0), seed=0)
    mpa.reset(engine, state)
    oracle.reset(engine, state)
    own, ranked = mpa.act(engine, state), oracle.act(engine, state)
    np.testing.assert_array_equal(own.candidates, ranked.candidates)  # its samples, not augmentations
    np.testing.assert_array_equal(own.q, ranked.q)  # the learned Q is kept; the simulator's beside it
    assert ranked.q_true is not None and ranked.chosen[0] == int(np.argmax(ranked.totals[0]))


def test_registry_names(scene):
    assert set(BASE_POLICIES) == {"ad-mlp", "ltf", "vad"}
    assert {"route-follower", "mpa:BASE[+OPTION...]", "oracle:AGENT"} <= set(known_agents())
    assert entry("mpa:ltf+k=3").kind == "mpa" and entry("oracle:ltf").kind == "oracle"
    with pytest.raises(UnknownName, match="unknown agent 'nope'"):
        make_agent("nope")
    with pytest.raises(KeyError):  # also a KeyError, for callers that look names up like keys
        make_agent("nope")
    from mpa.evaluation.presets import PRESETS

    for p in PRESETS.values():
        for name in p["agents"]():
            assert entry(name)  # every preset agent is a registered one


def test_mpa_options_do_not_edit_the_shipped_collaborators(scene):
    """``steps=`` / ``ddpm`` are passed to each sampling call; the adapter keeps its config."""
    plain = make_agent("mpa:ltf")
    tuned = make_agent("mpa:ltf+steps=2+ddpm")
    assert tuned.adapter.cfg == plain.adapter.cfg and tuned.adapter.denoiser.cfg == plain.adapter.denoiser.cfg
    engine = Engine(scene)
    state = engine.reset(1, seed=0)
    for agent in (plain, tuned):
        agent.reset(engine, state)
    assert not np.allclose(plain.act(engine, state).candidates, tuned.act(engine, state).candidates)


def test_assets_can_be_moved_with_mpa_assets(tmp_path, monkeypatch):
    import shutil

    shutil.copytree(REPO / "assets" / "policies" / "ad-mlp", tmp_path / "policies" / "ad-mlp")
    monkeypatch.setenv("MPA_ASSETS", str(tmp_path))
    assert installed_agents() == ["route-follower", "ad-mlp"]
    make_agent("ad-mlp")
    with pytest.raises(InputError, match=str(tmp_path)):
        make_agent("ltf")


@pytest.mark.slow
def test_a_non_editable_install_finds_its_assets_from_any_folder(tmp_path):
    """The wheel carries assets/ and the demo scenes as package data (mpa.resources)."""
    wheel = tmp_path / "wheel"
    cmd = [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", str(REPO), "-w", str(wheel)]
    subprocess.run(cmd, check=True, capture_output=True)
    target = tmp_path / "site"
    pip = [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target)]
    subprocess.run([*pip, *map(str, wheel.glob("*.whl"))], check=True, capture_output=True)
    code = (
        "import mpa.resources as r, mpa.scene.catalog as c; from mpa.registry import installed_agents, make_agent;"
        f"assert str(r.assets_root()).startswith({str(target)!r}), r.assets_root();"
        f"assert str(c.resolve_scene('straight_lead')).startswith({str(target)!r});"
        "assert 'mpa:ltf' in installed_agents(); make_agent('mpa:ltf'); print('ok')"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=tmp_path,
        env={"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin"},
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


def test_the_selection_oracle_ranks_mpas_samples_and_base_plan_with_the_papers_weights(scene):
    """The main table's upper bound of selection: MPA's K samples and its base plan, scored by
    the simulator, ranked with every principle at the caller's weights (progress included)."""
    from mpa.counterfactual.oracle import oracle_q
    from mpa.evaluation.presets import selection_oracle
    from mpa.sim.rewards import PrincipleWeights

    engine = Engine(scene)
    state = engine.reset(1, seed=0)
    oracle = make_agent(selection_oracle("ad-mlp"), seed=0)
    oracle.reset(engine, state)
    w = PrincipleWeights().as_array()
    d = oracle.act(engine, state, weights=w)
    assert d.num_candidates == 21 and np.array_equal(d.candidates[0, 0], d.base_plan[0])  # 20 samples + base
    q = oracle_q(engine, state, d.candidates[0])
    np.testing.assert_allclose(d.q_true[0], q)
    np.testing.assert_allclose(d.totals[0], q @ w)  # the route weight is on
    assert d.chosen[0] == int(np.argmax(q @ w))


def test_the_trainer_and_the_registry_know_the_same_baselines():
    from mpa.method import baselines
    from mpa.method.train import BC_TARGETS, POLICY_BASELINE_SPECS
    from mpa.registry import BASE_POLICIES, BASELINES, POLICY_BASELINES

    assert baselines.BASELINES == BASELINES
    assert tuple(POLICY_BASELINE_SPECS) == POLICY_BASELINES
    for spec in POLICY_BASELINE_SPECS.values():
        assert spec.fine_tuned_from in BASE_POLICIES and spec.states in ("safe", "all") and spec.target in BC_TARGETS


def test_the_shipped_runs_validated_variants_are_installed_agents(tmp_path, monkeypatch):
    """bench.ship_models ships the run's choice (assets/mpa/selection.json); the registry then
    lists mpa:BASE + the validated and the paper variant, for each base whose checkpoints are
    all there; a selection that is not one is refused naming its file and field."""
    from bench.ship_models import ship_selection
    from mpa.errors import FormatError
    from mpa.registry import shipped_variants

    monkeypatch.setenv("MPA_ASSETS", str(tmp_path / "assets"))
    for name in ("adapter-ltf", "adapter-vad", "value", "value-final", "value-final-e1"):
        (tmp_path / "assets" / "mpa" / name).mkdir(parents=True)
        (tmp_path / "assets" / "mpa" / name / "config.json").write_text("{}")
    run = tmp_path / "run"
    run.mkdir()
    assert not ship_selection(run) and shipped_variants() == {}  # a run without a choice ships none
    assert installed_agents() == ["route-follower", "mpa:ltf", "mpa:vad"]
    validated, paper = "+ensemble=2+pessimism=1+value=value-final", "+paper+route=0.25+value=value-final"
    choice = {"chosen": validated, "paper_chosen": paper, "split": "validation", "candidates": {"": {"mean": 1.0}}}
    (run / "selection.json").write_text(json.dumps(choice))
    assert ship_selection(run)
    shipped = json.loads((tmp_path / "assets" / "mpa" / "selection.json").read_text())
    assert shipped == {"chosen": validated, "paper_chosen": paper, "split": "validation"}  # no evidence copied
    assert shipped_variants() == {"validated": validated, "paper": paper}
    mpa = [a for a in installed_agents() if a.startswith("mpa:")]
    assert mpa == [
        "mpa:ltf",
        "mpa:vad",
        f"mpa:ltf{validated}",
        f"mpa:vad{validated}",
        f"mpa:ltf{paper}",
        f"mpa:vad{paper}",
        f"mpa:ltf{validated}+augment=unsafe",
        f"mpa:vad{validated}+augment=unsafe",
        f"mpa:ltf{paper}+comfort",
        f"mpa:vad{paper}+comfort",
    ]  # not the paper's ensemble row: it needs a third member, value-final-e2
    (tmp_path / "assets" / "mpa" / "value-final-e2").mkdir()
    (tmp_path / "assets" / "mpa" / "value-final-e2" / "config.json").write_text("{}")
    assert [a for a in installed_agents() if a.startswith("mpa:")][-2:] == [
        f"mpa:ltf{paper}+ensemble=3+pessimism=1",
        f"mpa:vad{paper}+ensemble=3+pessimism=1",
    ]
    (tmp_path / "assets" / "mpa" / "value-final-e1" / "config.json").unlink()  # the ensemble's second member
    assert f"mpa:ltf{validated}" not in installed_agents() and f"mpa:ltf{paper}" in installed_agents()
    for bad, field in (({**choice, "chosen": 3}, "chosen"), ({**choice, "paper_chosen": "+warp=9"}, "paper_chosen")):
        (run / "selection.json").write_text(json.dumps(bad))
        with pytest.raises(FormatError, match=field):
            ship_selection(run)
    (tmp_path / "assets" / "mpa" / "selection.json").write_text(json.dumps({"chosen": "../x", "paper_chosen": ""}))
    with pytest.raises(FormatError, match="selection.json.*chosen"):
        shipped_variants()
    (run / "selection.json").unlink()
    assert not ship_selection(run) and not (tmp_path / "assets" / "mpa" / "selection.json").exists()


def test_the_oracle_families_score_with_their_braking_check():
    """``oracle:`` scores T-step returns, ``oracle-tail:`` adds the braking check counting any
    collision or off-road step, ``oracle-ahead:`` the check counting only what braking cannot
    avoid (the Q targets of ``--tail-counts obstacles_ahead``). A follower 20 m behind at
    12 m/s runs into the braking fallback: only the second family calls the plans doomed."""
    from mpa.counterfactual.returns import BRAKING_TAIL, candidate_returns
    from tests.conftest import car, straight_scene

    rows = np.zeros((1, 80, 4))
    rows[0, :, 0] = -20.0 + 3.0 * np.arange(80)
    rows[0, :, 3] = 12.0
    engine = Engine(straight_scene([car("f")], rows))
    state = engine.reset(1, seed=0)
    q = {}
    for family, tail, counts in (
        ("oracle", 0, "collision_or_off_road"),
        ("oracle-tail", BRAKING_TAIL, "collision_or_off_road"),
        ("oracle-ahead", BRAKING_TAIL, "obstacles_ahead"),
    ):
        oracle = make_agent(f"{family}:route-follower", seed=0)
        assert entry(f"{family}:route-follower").kind == "oracle"
        oracle.reset(engine, state)
        d = oracle.act(engine, state)
        k = d.num_candidates
        expected = candidate_returns(
            engine, state.take(np.zeros(k, int)), d.candidates[0], 5, 0.9, tail, tail_counts=counts
        )
        np.testing.assert_allclose(d.q_true[0], expected.returns)
        q[family] = d.q_true[0]
    collision = {f: v[:, 2] for f, v in q.items()}
    assert (collision["oracle-tail"] < collision["oracle"]).any()  # the follower hits the braking ego
    np.testing.assert_allclose(collision["oracle-ahead"], collision["oracle"])  # which braking cannot avoid
    with pytest.raises(InputError, match="obstacles_ahead"):
        OracleAgent(make_agent("route-follower"), tail=BRAKING_TAIL, tail_counts="any")
