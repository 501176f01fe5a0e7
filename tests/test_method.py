"""The MPA method: multi-mode diffusion, Q model, agent selection, checkpoints, training CLIs."""

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from mpa.errors import FormatError, InputError
from mpa.method.adapter import AdapterConfig, ResidualAdapter
from mpa.method.agent import MPAAgent
from mpa.method.checkpoint import load_model, save_model
from mpa.method.diffusion import DiffusionConfig, MultiModeDenoiser, min_over_modes_loss
from mpa.method.options import MPAConfig
from mpa.method.qmodel import QConfig, QModel
from mpa.training import TrainConfig, fit

TINY = DiffusionConfig(modes=2, widths=(16, 32), train_steps=50, inference_steps=10, relax=0.0)


def test_min_over_modes_loss_trains_only_the_closest_mode():
    target = torch.zeros(3, 6, 2)
    pred = torch.stack([torch.full((6, 2), 0.1), torch.full((6, 2), 2.0), torch.full((6, 2), -1.0)])  # 3 modes
    pred = pred[None].repeat(3, 1, 1, 1).requires_grad_(True)
    loss, idx = min_over_modes_loss(pred, target)
    loss.backward()
    assert idx.tolist() == [0, 0, 0]
    assert np.isclose(float(loss.detach()), 0.01)  # the closest mode's mean squared error
    g = pred.grad.abs().sum((2, 3))
    assert (g[:, 0] > 0).all() and (g[:, 1:] == 0).all()
    loss_r, _ = min_over_modes_loss(pred, target, relax=0.1)
    assert float(loss_r.detach()) > float(loss.detach())  # relaxation adds the (small) mean term


def _toy_fit(cfg: DiffusionConfig, steps_epochs=150):
    """Plans that are all +1 or all -1 (two modes), no condition."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    sign = np.where(rng.random(512) < 0.5, 1.0, -1.0)
    x0 = torch.as_tensor((sign[:, None, None] * np.ones((512, 6, 2))).astype(np.float32))
    model = MultiModeDenoiser(cfg, 4)

    class Wrap(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.m = model

        def losses(self, b):
            loss, _ = self.m.loss(b["x0"], torch.zeros(len(b["x0"]), 4))
            return {"loss": loss}

    fit(Wrap(), 512, lambda idx: {"x0": x0[idx]}, TrainConfig(epochs=steps_epochs, batch_size=64, lr=3e-3))
    return model


def test_ddim_recovers_both_modes_of_a_toy_distribution():
    model = _toy_fit(DiffusionConfig(modes=1, widths=(16, 32), train_steps=50, inference_steps=10, relax=0.0))
    s = model.sample(torch.zeros(1, 4), 64, torch.Generator().manual_seed(1))[0].mean((1, 2)).numpy()
    assert np.all(np.minimum(np.abs(s - 1), np.abs(s + 1)) < 0.35)  # every sample lands on a mode
    assert 0.2 < (s > 0).mean() < 0.8  # both modes are drawn


def test_two_mode_heads_split_the_two_modes():
    model = _toy_fit(TINY)
    s = model.sample(torch.zeros(1, 4), 16, torch.Generator().manual_seed(2))[0].mean((1, 2)).numpy()
    heads = s.reshape(16, 2)  # draws x modes
    majority = np.sign(np.median(heads, 0))
    assert sorted(majority.tolist()) == [-1.0, 1.0], heads  # each head took one mode
    assert np.all((np.sign(heads) == majority).mean(0) >= 0.75), heads  # ... and mostly keeps to it
    assert (np.abs(np.abs(heads) - 1) < 0.5).mean() >= 0.8, heads


def test_ddpm_and_ddim_swap_by_config():
    model = MultiModeDenoiser(TINY, 4)
    g = torch.Generator().manual_seed(0)
    a = model.sample(torch.zeros(2, 4), 3, g)
    model.cfg = DiffusionConfig(**{**TINY.__dict__, "scheduler": "ddpm"})
    b = model.sample(torch.zeros(2, 4), 3, g)
    assert a.shape == b.shape == (2, 6, 6, 2)
    with pytest.raises(InputError):
        DiffusionConfig(scheduler="euler")


def test_q_model_fits_synthetic_returns():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    cfg = QConfig(token_dim=16, bev_grid=2, hidden=32)
    model = QModel(cfg)
    n = 1024
    plans = rng.normal(0, 1, (n, 6, 2)).astype(np.float32) * [4.0, 1.0]
    plans[..., 0] += np.arange(1, 7) * 3.0
    ego = rng.normal(0, 1, (n, cfg.ego_dim)).astype(np.float32)
    tokens = rng.normal(0, 1, (n, 4, 16)).astype(np.float32)
    returns = np.stack(
        [
            plans[:, -1, 0],
            -np.abs(plans[:, :, 1]).mean(1),
            -(np.abs(plans[:, -1, 1]) > 1.5).astype(np.float32),
            ego[:, 0],
        ],
        -1,
    ).astype(np.float32)
    model.set_normalizer(ego, plans, returns)
    bev = np.zeros((n, 6, 32, 32), np.float32)
    arrays = {"tokens": tokens, "bev": bev, "ego": ego, "plan": plans, "returns": returns}
    fit(
        model,
        n,
        lambda i: {k: torch.as_tensor(v[i]) for k, v in arrays.items()},
        TrainConfig(epochs=100, batch_size=128, lr=2e-3),
    )
    with torch.no_grad():
        t, b, e, p = (torch.as_tensor(x) for x in (tokens, bev, ego, plans))
        pred = model(t, b, e, p[:, None])[:, 0].numpy()
    r2 = 1 - ((pred - returns) ** 2).mean(0) / returns.var(0)
    assert np.all(r2[[0, 1, 3]] > 0.9), r2
    assert r2[2] > 0.5, r2  # the step-like collision-style target


def _grouped_case(seed=0):
    """A small Q model and a batch of 3 states x up to 4 candidates (the last state has 2),
    with a colliding candidate in each of the first two states."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    cfg = QConfig(token_dim=16, bev_grid=2, hidden=16)
    model = QModel(cfg)
    s, k = 3, 4
    plans = (rng.normal(0, 1, (s, k, 6, 2)) * [4.0, 1.0] + np.arange(1, 7)[:, None] * [3.0, 0.0]).astype(np.float32)
    returns = rng.normal(0, 1, (s, k, 4)).astype(np.float32)
    returns[..., 2] = 0.0
    returns[0, 1, 2] = returns[1, 3, 2] = -1.0
    mask = np.ones((s, k), bool)
    mask[2, 2:] = False
    ego = rng.normal(0, 1, (s, cfg.ego_dim)).astype(np.float32)
    model.set_normalizer(ego, plans.reshape(-1, 6, 2), returns.reshape(-1, 4))
    batch = {
        "tokens": torch.as_tensor(rng.normal(0, 1, (s, 4, 16)).astype(np.float32)),
        "bev": torch.as_tensor(rng.uniform(0, 1, (s, 6, 32, 32)).astype(np.float32)),
        "ego": torch.as_tensor(ego),
        "plan": torch.as_tensor(plans),
        "returns": torch.as_tensor(returns),
        "mask": torch.as_tensor(mask),
        "collision_weight": torch.tensor(10.0),
    }
    return model, batch


def test_grouped_q_losses_equal_the_pointwise_ones_transition_by_transition():
    model, batch = _grouped_case()
    grouped = model.losses(batch)
    rows, cols = np.nonzero(batch["mask"].numpy())
    flat = {
        "tokens": batch["tokens"][rows],
        "bev": batch["bev"][rows],
        "ego": batch["ego"][rows],
        "plan": batch["plan"][rows, cols],
        "returns": batch["returns"][rows, cols],
        "collision_weight": batch["collision_weight"],
    }
    pointwise = model.losses(flat)
    for key in ("loss", "q_route", "q_dist", "q_collision", "q_speed"):  # weight 0: no within-state term
        assert torch.allclose(grouped[key], pointwise[key], rtol=1e-5, atol=1e-6), key
    # the padding is not read: other values there change nothing
    padded = dict(batch, plan=batch["plan"].clone(), returns=batch["returns"].clone())
    padded["plan"][2, 2:] += 50.0
    padded["returns"][2, 2:] = -7.0
    assert torch.equal(model.losses(padded)["loss"], grouped["loss"])


def test_the_within_state_loss_sees_only_differences_within_a_state():
    """Targets equal to the model's own prediction plus a different constant per state: the
    within-state term is zero while the pointwise term is not; adding a constant per state to
    any targets leaves the within-state term as it was."""
    model, batch = _grouped_case(1)
    with torch.no_grad():
        pred = model._normalized(batch["tokens"], batch["bev"], batch["ego"], batch["plan"])
    offset = torch.tensor([3.0, -2.0, 0.5])[:, None, None]
    exact = dict(batch, returns=(pred + offset) * model.ret_std + model.ret_mean, within_state_weight=torch.tensor(1.0))
    exact.pop("collision_weight")
    out = model.losses(exact)
    assert float(out["within_state"]) < 1e-10 and float(out["loss"].detach()) > 1.0
    weighted = dict(batch, within_state_weight=torch.tensor(2.0))
    base = model.losses(weighted)
    assert float(base["within_state"]) > 0.01
    assert torch.allclose(base["loss"], model.losses(batch)["loss"] + 2.0 * base["within_state"], rtol=1e-6)
    shifted = dict(weighted, returns=batch["returns"] + offset * model.ret_std)
    moved = model.losses(shifted)
    assert torch.allclose(moved["within_state"], base["within_state"], rtol=1e-5)
    assert not torch.allclose(moved["q_route"], base["q_route"], rtol=1e-3)


def test_state_table_lists_each_states_transitions_in_order():
    from mpa.method.data import state_table

    state = np.array([2, 0, 2, 5, 0, 2])
    table = state_table(state)
    assert table.tolist() == [[1, 4, -1], [0, 2, 5], [3, -1, -1]]
    rng = np.random.default_rng(0)
    state = rng.integers(0, 40, 500)
    table = state_table(state)
    for row, sid in zip(table, np.unique(state)):
        assert row[row >= 0].tolist() == np.flatnonzero(state == sid).tolist()


def test_q_lookup_reads_the_raster_where_the_plan_goes(engine_state):
    """The cost-map read-out against the BEV observer's own pixel geometry: a car 12 m ahead
    lights the vehicles channel for a plan through it, not for one 6 m to the side."""
    from mpa.sim.observers import BEVRasterObserver

    eng, st = engine_state
    ego = st.ego[0]
    ahead = ego[:2] + 12.0 * np.array([np.cos(ego[2]), np.sin(ego[2])])
    agents = st.agents.copy()
    agents[0, 0, :3] = [ahead[0], ahead[1], ego[2]]
    valid = st.agent_valid.copy()
    valid[0, 0] = True
    raster = BEVRasterObserver(32, 1.5).observe(eng, st.replace(agents=agents, agent_valid=valid))
    bev = torch.as_tensor(raster[None].astype(np.float32))
    q = QModel(QConfig())
    through = np.stack([np.arange(1, 7) * 2.0, np.zeros(6)], -1)  # reaches 12 m at waypoint 6
    beside = through + [0.0, 6.0]
    look = q.lookup(bev, torch.as_tensor(np.stack([through, beside])[None])).view(1, 2, 12, 3, 6)
    vehicles = look[0, :, :, 1, 3]  # centre offset, vehicles channel, per point along the path
    assert vehicles[0, -1] > 0.9 and vehicles[0, 0] == 0  # the last waypoint is in the car
    assert vehicles[1].max() == 0
    assert look[0, 0, :, 1, 5][0] > 0.5  # the first midpoint (1 m ahead) lies on the ego itself


class _FixedQ(QModel):
    """A real Q model whose heads are replaced by a fixed table for the selection test."""

    def __init__(self, table):
        super().__init__(QConfig(token_dim=16, bev_grid=2, hidden=16))
        self.table = torch.as_tensor(table)

    def forward(self, tokens, bev, ego, plans):
        return self.table[None, : plans.shape[1]]


def test_parse_agent_names():
    c = MPAConfig.parse("mpa:vad+no-adapter+no-collision+k=8+steps=5+ddpm", seed=3)
    assert (c.base, c.adapter, c.samples, c.inference_steps, c.scheduler, c.seed) == ("vad", False, 8, 5, "ddpm", 3)
    assert c.enabled == (True, True, False, True)
    assert MPAConfig.parse("mpa:ltf+value=value-sc").value_name == "value-sc"
    # the paper's configuration: every principle at the caller's weights, argmax over 20 samples
    paper = MPAConfig.parse("mpa:ltf+paper")
    assert (paper.weights, paper.margin, paper.samples, paper.enabled) == ((1.0,) * 4, None, 20, (True,) * 4)
    assert paper == MPAConfig.parse("mpa:ltf+no-base+route=1+k=20")
    assert MPAConfig.parse("mpa:ltf+paper+k=40").samples == 40  # later options still apply
    assert MPAConfig.parse("mpa:ltf").weights[0] == 0.0 and MPAConfig.parse("mpa:ltf").margin == 1.0
    for bad in ("mpa:uniad", "mpa:ltf+fast", "ltf", "mpa:ltf+no-adapter+no-q", "mpa:ltf+value=../q"):
        with pytest.raises(InputError):
            MPAConfig.parse(bad)


def test_every_listed_option_parses_and_changes_the_config():
    """The options the error message lists are the ones the parser reads: each, written as the
    list says (N, NAME, X, W filled in), parses and changes the default configuration, and the
    field it sets is the one named; a misspelt one is refused with the list."""
    from mpa.method.options import known_options

    default = MPAConfig.parse("mpa:ltf")
    fill = {"=N": "=2", "=NAME": "=value-x", "=X": "=0.5", "=W": "=0.5"}
    for option in known_options():
        written = next((option[: -len(k)] + v for k, v in fill.items() if option.endswith(k)), option)
        # pessimism needs an ensemble to rank by; that alone changes the config too
        prefix = "ensemble=2+" if written.startswith("pessimism=") else ""
        cfg = MPAConfig.parse(f"mpa:ltf+{prefix}{written}")
        assert cfg != (MPAConfig.parse("mpa:ltf+ensemble=2") if prefix else default), written
    assert MPAConfig.parse("mpa:ltf+steps=7").inference_steps == 7
    assert MPAConfig.parse("mpa:ltf+value2=value-x").value2_name == "value-x"
    assert MPAConfig.parse("mpa:ltf+ensemble=2+pessimism=0.5").pessimism == 0.5
    assert MPAConfig.parse("mpa:ltf+speed=0.5").weights == (0.0, 1.0, 1.0, 0.5)
    assert MPAConfig.parse("mpa:ltf+ddim").scheduler == "ddim"
    with pytest.raises(InputError, match="known: paper, no-adapter") as err:
        MPAConfig.parse("mpa:ltf+ensembel=3")
    assert all(o in str(err.value) for o in known_options())
    for bad in ("mpa:ltf+k=", "mpa:ltf+k=1.5", "mpa:ltf+adapter=a/b", "mpa:ltf+route="):
        with pytest.raises(InputError, match="unknown MPA option"):
            MPAConfig.parse(bad)
    with pytest.raises(InputError, match="margin= needs a number"):
        MPAConfig.parse("mpa:ltf+margin=wide")


def test_train_seed_picks_the_checkpoints_of_that_seed():
    zero = MPAConfig.parse("mpa:vad+paper")
    assert (zero.adapter_folder, zero.value_folders) == ("adapter-vad", ["value"])
    two = MPAConfig.parse("mpa:vad+paper+value=value-dagger+train_seed=2")
    assert (two.adapter_folder, two.value_folders) == ("adapter-vad-e2", ["value-dagger-e2"])
    named = MPAConfig.parse("mpa:ltf+adapter=adapter-ltf-k2+train_seed=1")
    assert named.adapter_folder == "adapter-ltf-k2-e1"
    # an ensemble's members are the Q model's seeds: train_seed then picks the adapter only
    ens = MPAConfig.parse("mpa:ltf+ensemble=3+pessimism=1+train_seed=1")
    assert (ens.adapter_folder, ens.value_folders) == ("adapter-ltf-e1", ["value", "value-e1", "value-e2"])
    for bad in ("mpa:ltf+train_seed=-1", "mpa:ltf+train_seed=x", "mpa:ltf+train_seed=100"):
        with pytest.raises(InputError):
            MPAConfig.parse(bad)


def test_a_second_q_family_joins_the_ensemble_member_by_member():
    both = MPAConfig.parse("mpa:ltf+ensemble=3+pessimism=1+value=value-final+value2=value-bev-final")
    assert both.members == 6
    assert both.value_folders == [
        "value-final",
        "value-final-e1",
        "value-final-e2",
        "value-bev-final",
        "value-bev-final-e1",
        "value-bev-final-e2",
    ]
    pair = MPAConfig.parse("mpa:vad+paper+value=value-final+value2=value-bev-final+pessimism=1+train_seed=2")
    assert (pair.members, pair.value_folders) == (2, ["value-final-e2", "value-bev-final-e2"])  # a pessimistic pair
    for bad, why in (
        ("mpa:ltf+value2=value-bev-final+guide=1", "guidance"),
        ("mpa:ltf+value2=value-bev-final+no-q", "not with no-q"),
        ("mpa:ltf+value2=../x", "unknown MPA option"),
    ):
        with pytest.raises(InputError, match=why):
            MPAConfig.parse(bad)


def test_a_missing_training_seed_is_a_clear_error(tmp_path):
    from mpa.method.agent import MPAAgent

    with pytest.raises(InputError, match="adapter-ltf-e7"):
        MPAAgent.from_name("mpa:ltf+train_seed=7", models=(tmp_path,))


@pytest.fixture(scope="module")
def engine_state():
    from mpa.scene.catalog import resolve_scene
    from mpa.scene.io import load_scene
    from mpa.sim.engine import Engine

    eng = Engine(load_scene(resolve_scene("straight_lead")))
    return eng, eng.reset(1, seed=0)


def _agent(q_table=None, enabled=(True, True, True, True), seed=0, adapter=True, **cfg_kw):
    from mpa.policies.agent import PolicyAgent

    torch.manual_seed(0)
    ad = ResidualAdapter(AdapterConfig(base="ad-mlp", diffusion=TINY)) if adapter else None
    if ad is not None:
        ad.eval()
    q = _FixedQ(q_table) if q_table is not None else QModel(QConfig()).eval()
    cfg_kw = {"weights": (1.0, 1.0, 1.0, 1.0), "margin": None, **cfg_kw}  # plain argmax unless asked
    cfg = MPAConfig(base="ad-mlp", samples=6, adapter=adapter, enabled=enabled, seed=seed, **cfg_kw)
    return MPAAgent(PolicyAgent.from_name("ad-mlp"), ad, q, cfg)


def _decide(agent, eng, st, **kw):
    """One world's decision of a freshly reset agent, unbatched."""
    agent.reset(eng, st)
    d = agent.act(eng, st, **kw)
    return SimpleNamespace(
        plan=d.plan[0],
        base_plan=d.base_plan[0],
        candidates=d.candidates[0],
        q=d.q[0],
        totals=d.totals[0],
        chosen=int(d.chosen[0]),
    )


def test_selection_honours_weights_and_disabled_principles(engine_state):
    eng, st = engine_state
    table = np.array([[5, 0, 0, 0], [0, 5, 0, 0], [0, 0, 5, 0], [0, 0, 0, 5], [1, 1, 1, 1], [2, 2, -9, 2]], float)
    agent = _agent(table)
    d = _decide(agent, eng, st)
    np.testing.assert_allclose(d.totals, table.sum(1))
    assert d.chosen == 0 and np.allclose(d.plan, d.candidates[0])  # first of the tied best
    for p in range(4):
        w = np.zeros(4)
        w[p] = 1.0
        assert _decide(agent, eng, st, weights=w).chosen == p
    off = _agent(table, enabled=(True, True, False, True))  # no collision principle: row 5 wins (6)
    assert _decide(off, eng, st).chosen == 5
    assert _decide(agent, eng, st, enabled=(True, True, False, True)).chosen == 5  # the caller's switches too
    assert _decide(off, eng, st, enabled=(True, True, True, True)).chosen == 5  # the agent's own stay off


def test_margin_keeps_the_base_plan_unless_a_sample_beats_it(engine_state):
    eng, st = engine_state
    # candidate 0 is the base plan (total 4); the best sample (row 5) totals 6, others less
    table = np.array([[1, 1, 1, 1], [0, 0, 0, 0], [1, 0, 0, 0], [0, 0, 0, 3], [0, 2, 0, 0], [1, 2, 1, 2], [0, 0, 1, 0]])
    table = table.astype(float)
    for margin, chosen in ((0.0, 5), (1.9, 5), (2.0, 0), (5.0, 0)):  # 6 > 4 + margin?
        d = _decide(_agent(table, margin=margin), eng, st)
        assert d.candidates.shape == (7, 6, 2) and d.chosen == chosen, margin
        np.testing.assert_array_equal(d.candidates[0], d.base_plan)
    d = _decide(_agent(table, margin=1.0, weights=(1.0, 0.0, 1.0, 1.0)), eng, st)  # route=W options scale weights
    np.testing.assert_allclose(d.totals, table @ [1, 0, 1, 1])
    assert d.chosen == 0  # 4 vs base 3: not better by more than the margin of 1
    c = MPAConfig.parse("mpa:ltf+no-route+margin=1.5+collision=2")
    assert (c.margin, c.weights, c.enabled[0]) == (1.5, (0.0, 1.0, 2.0, 1.0), False)
    default = MPAConfig.parse("mpa:ltf")  # the validated selection: no progress term, margin 1
    assert (default.weights, default.margin) == ((0.0, 1.0, 1.0, 1.0), 1.0)
    assert MPAConfig.parse("mpa:ltf+no-base+route=1").margin is None
    assert MPAConfig.parse("mpa:ltf+no-base+route=1").weights == (1.0, 1.0, 1.0, 1.0)
    for bad in ("mpa:ltf+margin=-1", "mpa:ltf+margin=x", "mpa:ltf+route=-2", "mpa:ltf+speed=nan", "mpa:ltf+route="):
        with pytest.raises(InputError):
            MPAConfig.parse(bad)


def test_comfort_ranks_only_the_comfortable_candidates(engine_state):
    """With ``comfort``, the argmax (and the margin's comparison) runs over the candidates that
    pass HUGSIM's comfort checks; a world with none ranks all of them."""
    from mpa.metrics.hugsim import plan_comfort

    eng, st = engine_state
    # the base plan competes (margin 0): candidate 0; the same samples come for every table below
    cands = _decide(_agent(np.zeros((7, 4)), margin=0.0), eng, st).candidates
    ok = plan_comfort(cands, eng.config.plan_dt).all(-1)
    assert ok[0] and not ok[1:].any(), ok  # ad-mlp's plan is comfortable, the untrained adapter's samples are not
    table = np.zeros((7, 4))
    table[3, 2], table[0, 2] = 9.0, 4.0  # a sample has the best Q, the base plan the second best
    assert _decide(_agent(table, margin=0.0), eng, st).chosen == 3
    d = _decide(_agent(table, margin=0.0, comfort=True), eng, st)
    assert d.chosen == 0 and np.allclose(d.totals, table.sum(1))  # the totals shown stay the learned ones
    assert _decide(_agent(table[1:], comfort=True), eng, st).chosen == 2  # samples only, none comfortable: all rank
    # two worlds of three plans: a steady one and two that brake at 12 m/s^2; the second world has none steady
    steady = np.stack([np.arange(1, 7) * 4.0, np.zeros(6)], -1)
    harsh = steady.copy()
    harsh[2:, 0] = harsh[1, 0] + np.arange(1, 5) * 1.0  # 8 m/s, then 2 m/s
    plans = np.stack([[harsh, steady, harsh], [harsh, harsh, harsh]])
    totals = np.array([[3.0, 1.0, 2.0], [3.0, 1.0, 2.0]])
    ranked = _agent(table, comfort=True)._comfortable_only(totals, plans, 0.5)
    np.testing.assert_array_equal(ranked, [[-np.inf, 1.0, -np.inf], [3.0, 1.0, 2.0]])
    np.testing.assert_array_equal(_agent(table)._comfortable_only(totals, plans, 0.5), totals)
    assert MPAConfig.parse("mpa:ltf+paper+comfort").comfort and not MPAConfig.parse("mpa:ltf+paper").comfort
    with pytest.raises(InputError, match="comfort"):
        MPAConfig.parse("mpa:ltf+comfortable")


def test_augment_ranks_the_base_plans_augmentations_beside_the_samples(engine_state):
    """With ``augment`` the candidates are the base plan (with the margin), the K samples (the
    same as without it), then the 21 augmentations of the base plan, which are exactly what
    ``+no-adapter`` ranks; the Q model's argmax may pick any of them."""
    from mpa.counterfactual.augment import AugmentConfig, augment
    from mpa.method.options import UNSAFE_COLLISION_Q

    eng, st = engine_state
    n_aug = AugmentConfig().count
    plain = _decide(_agent(np.zeros((7, 4)), margin=0.0), eng, st)
    table = np.zeros((1 + 6 + n_aug, 4))
    near_stop = 1 + 6 + 1 * 7 + 0  # rotation 0 deg, scale 0.1: the plan that nearly stops
    table[near_stop, 2] = 5.0
    d = _decide(_agent(table, margin=0.0, augment="always"), eng, st)
    assert d.candidates.shape == (1 + 6 + n_aug, 6, 2) and d.chosen == near_stop
    np.testing.assert_array_equal(d.candidates[:7], plain.candidates)  # the base plan and the same samples
    aug = d.candidates[7:]
    alone = _decide(_agent(np.zeros((n_aug, 4)), adapter=False), eng, st).candidates
    np.testing.assert_array_equal(aug, alone)  # the augmentations +no-adapter ranks, same noise
    noiseless = augment(d.base_plan).plans
    assert np.abs(aug - noiseless).max() < 0.5  # each is its behaviour plus centimetres of noise
    np.testing.assert_allclose(np.linalg.norm(noiseless[near_stop - 7, -1]), 0.1 * np.linalg.norm(d.base_plan[-1]))
    # augment=unsafe: the augmentations rank only where no own candidate's collision Q is safe
    unsafe = UNSAFE_COLLISION_Q - 0.01
    table[:7, 2] = unsafe  # the base plan and every sample predicted to collide
    assert _decide(_agent(table, margin=0.0, augment="unsafe"), eng, st).chosen == near_stop
    table[4, 2] = UNSAFE_COLLISION_Q + 0.01  # one sample is safe enough: the augmentations do not rank
    gated = _decide(_agent(table, margin=0.0, augment="unsafe"), eng, st)
    assert gated.chosen == 4 and np.allclose(gated.totals, table.sum(1))  # the totals shown stay the learned ones
    assert _decide(_agent(table, margin=0.0, augment="always"), eng, st).chosen == near_stop
    assert MPAConfig.parse("mpa:ltf+paper+augment").augment == "always" and not MPAConfig.parse("mpa:ltf+paper").augment
    assert MPAConfig.parse("mpa:ltf+augment=unsafe").augment == "unsafe"
    for bad in ("mpa:ltf+augment+no-adapter", "mpa:ltf+augment+no-q", "mpa:ltf+augment=sometimes"):
        with pytest.raises(InputError, match="augment"):
            MPAConfig.parse(bad)


def test_fallback_ranks_the_braking_checks_own_stop_after_the_samples(engine_state):
    """With ``fallback`` the candidates are the base plan (with the margin), the same K samples,
    then the braking check's fallback (a stop on the route at the vehicle's limit), before any
    augmentations; a Q table that favours it picks it."""
    from mpa.counterfactual.augment import AugmentConfig
    from mpa.counterfactual.returns import braking_plans
    from mpa.method.options import candidate_names

    eng, st = engine_state
    plain = _decide(_agent(np.zeros((7, 4)), margin=0.0), eng, st)
    table = np.zeros((8, 4))
    table[7, 2] = 5.0
    d = _decide(_agent(table, margin=0.0, fallback=True), eng, st)
    assert d.candidates.shape == (8, 6, 2) and d.chosen == 7
    np.testing.assert_array_equal(d.candidates[:7], plain.candidates)
    stop = braking_plans(eng, st)[0]
    np.testing.assert_array_equal(d.candidates[7], stop)
    # hand-computed: 8 m/s on a straight route at 2 m/s^2: 8 t - t^2 metres ahead
    t = np.arange(1, 7) * 0.5
    np.testing.assert_allclose(stop[:, 0], np.where(t < 4, 8 * t - t**2, 16.0), atol=1e-6)
    both = _decide(
        _agent(np.zeros((8 + AugmentConfig().count, 4)), margin=0.0, fallback=True, augment="always"), eng, st
    )
    np.testing.assert_array_equal(both.candidates[7], stop)  # the augmentations come after it
    names = candidate_names("mpa:ad-mlp+k=6+margin=0+fallback+augment", len(both.candidates))
    assert names[7] == "fallback: braking on the route" and names[8].startswith("augmentation")
    assert MPAConfig.parse("mpa:ltf+paper+fallback").fallback and not MPAConfig.parse("mpa:ltf+paper").fallback
    with pytest.raises(InputError, match="fallback"):
        MPAConfig.parse("mpa:ltf+fallback+no-q")


def test_candidate_names_follow_the_layout_of_the_decisions(engine_state):
    """``candidate_names``: the base plan (with the margin), the samples, the augmentations, in
    the order ``act`` stacks them, checked against a real decision's candidates."""
    from mpa.counterfactual.augment import augment
    from mpa.method.options import candidate_names

    eng, st = engine_state
    d = _decide(_agent(np.zeros((28, 4)), margin=0.0, augment="always"), eng, st)
    names = candidate_names("mpa:ad-mlp+k=6+margin=0+augment", len(d.candidates))
    assert names[:2] == ["base plan", "sample 1"] and names[6] == "sample 6" and len(names) == 28
    np.testing.assert_array_equal(d.candidates[0], d.base_plan)
    stop = names.index("augmentation x0.1 +0 deg")
    want = augment(d.base_plan).plans[stop - 7]  # the noiseless near stop
    assert np.abs(d.candidates[stop] - want).max() < 0.5 and np.linalg.norm(want[-1]) < 0.2 * np.linalg.norm(
        d.base_plan[-1]
    )
    assert candidate_names("mpa:ltf+paper", 20) == [f"sample {i}" for i in range(1, 21)]
    assert candidate_names("oracle:mpa:ltf+route=0.25", 21)[0] == "base plan"  # the oracle ranks MPA's own
    assert candidate_names("oracle-ahead:mpa:ltf+route=0.25", 21) == candidate_names("oracle:mpa:ltf+route=0.25", 21)
    assert candidate_names("mpa:ltf+paper", 21) is None and candidate_names("ltf", 21) is None
    assert candidate_names("mpa:ltf+warp", 21) is None


def test_ensemble_members_with_the_first_ones_encoder_reuse_its_scene_encoding(engine_state):
    """A member whose frozen encoder has an earlier member's weights reads that member's scene
    encoding (encoded once per encoder: two families of two), one with a new encoder encodes for
    itself; the decision is the same to the last bit as when every member encodes the scene."""
    from mpa.method.agent import _same_encoder
    from mpa.policies.agent import PolicyAgent

    eng, st = engine_state
    small = QConfig(token_dim=16, bev_grid=2, hidden=16)
    torch.manual_seed(0)
    first, same, other, other2 = (QModel(small).eval() for _ in range(4))
    same.encoder.load_state_dict(first.encoder.state_dict())  # the same encoder, its own heads
    other2.encoder.load_state_dict(other.encoder.state_dict())  # the second family's encoder
    calls = []
    for name, q in (("first", first), ("same", same), ("other", other), ("other2", other2)):
        encode = q.scene
        q.scene = lambda images, name=name, encode=encode: calls.append(name) or encode(images)
    assert _same_encoder(first, same) and not _same_encoder(first, other) and not _same_encoder(first, None)
    ad = ResidualAdapter(AdapterConfig(base="ad-mlp", diffusion=TINY)).eval()
    cfg = MPAConfig(base="ad-mlp", samples=6, weights=(1.0,) * 4, margin=None, ensemble=4, pessimism=1.0)
    agent = MPAAgent(PolicyAgent.from_name("ad-mlp"), ad, first, cfg, ensemble=[same, other, other2])
    shared = _decide(agent, eng, st)
    assert calls == ["first", "other"]
    assert agent._scene_source == [0, None, 2]
    agent._scene_source = [None, None, None]  # every member encodes for itself
    alone = _decide(agent, eng, st)
    assert calls[2:] == ["first", "same", "other", "other2"]
    np.testing.assert_array_equal(shared.q, alone.q)
    np.testing.assert_array_equal(shared.totals, alone.totals)
    assert shared.chosen == alone.chosen


def test_an_ensemble_ranks_by_its_mean_or_pessimistically(engine_state):
    """Two Q members agree on candidate 1 (total 4 each) and disagree on candidate 0 (8 and 2):
    the mean prefers 0 (5 > 4), pessimism = 1 (mean - std: 5 - 3 = 2 < 4) prefers 1."""
    from mpa.policies.agent import PolicyAgent

    eng, st = engine_state
    a = np.zeros((6, 4))
    b = np.zeros((6, 4))
    a[0, 0], b[0, 0] = 8.0, 2.0
    a[1, 1] = b[1, 1] = 4.0

    def agent(pessimism):
        torch.manual_seed(0)
        ad = ResidualAdapter(AdapterConfig(base="ad-mlp", diffusion=TINY)).eval()
        cfg = MPAConfig(base="ad-mlp", samples=6, weights=(1.0,) * 4, margin=None, ensemble=2, pessimism=pessimism)
        return MPAAgent(PolicyAgent.from_name("ad-mlp"), ad, _FixedQ(a), cfg, ensemble=[_FixedQ(b)])

    mean = _decide(agent(0.0), eng, st)
    np.testing.assert_allclose(mean.q, (a + b) / 2)  # the members' mean per principle
    np.testing.assert_allclose(mean.totals, (a + b).sum(1) / 2)
    assert mean.chosen == 0
    careful = _decide(agent(1.0), eng, st)
    np.testing.assert_allclose(careful.totals[:2], [5.0 - 3.0, 4.0])
    assert careful.chosen == 1
    c = MPAConfig.parse("mpa:ltf+ensemble=3+pessimism=0.5")
    assert (c.ensemble, c.pessimism) == (3, 0.5)
    for bad in ("mpa:ltf+pessimism=1", "mpa:ltf+ensemble=0", "mpa:ltf+ensemble=3+guide=1", "mpa:ltf+ensemble=99"):
        with pytest.raises(InputError):
            MPAConfig.parse(bad)
    with pytest.raises(InputError, match="needs 2 Q models"):
        MPAAgent(PolicyAgent.from_name("ad-mlp"), None, _FixedQ(a), MPAConfig(base="ad-mlp", ensemble=2, adapter=False))


def test_driver_scores_with_the_agents_own_weight_multipliers(engine_state):
    from mpa.episodes.runner import EpisodeDriver, SelectionConfig

    eng, _ = engine_state
    table = np.array([[9, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]], float)
    agent = _agent(table, weights=(0.0, 1.0, 1.0, 1.0))  # no progress term: row 1 wins, not row 0
    driver = EpisodeDriver(eng.scene, agent, seed=0, selection=SelectionConfig(candidates=False))
    view = driver.step()
    assert view.chosen == 1
    np.testing.assert_allclose(driver.score(table), table @ (np.array([1, 1, 20, 1]) * [0, 1, 1, 1]))
    np.testing.assert_allclose(view.totals, driver.score(table))  # the viewer re-ranks as the agent ranked


@pytest.mark.parametrize(
    "weights", [(1.0, 1.0, 20.0, 1.0), (0.25, 1.0, 20.0, 1.0), (1.0, 3.0, 1.0 / 3.0, 0.7), (0.0, 1.0, 30.0, 2.0)]
)
def test_paper_weights_make_the_paper_configuration_select_with_those_weights(weights):
    """``paper_weights`` round trip: the runner's default selection weights times the agent's
    multipliers parsed back from the name are exactly the weights asked for."""
    from mpa.method.options import paper_weights
    from mpa.sim.rewards import PrincipleWeights

    name = paper_weights("mpa:ltf+paper+no-dist+value=value-dagger", weights)
    cfg = MPAConfig.parse(name)
    assert np.array_equal(np.asarray(cfg.weights) * PrincipleWeights().as_array(), np.asarray(weights))
    assert not cfg.enabled[1] and cfg.value_name == "value-dagger" and cfg.margin is None  # the rest stays
    assert paper_weights("mpa:ltf+paper", PrincipleWeights.default_tuple()) == "mpa:ltf+paper"
    assert paper_weights("mpa:ltf+margin=3", weights) == "mpa:ltf+margin=3"  # not the paper's: its own weighting
    with pytest.raises(InputError, match="not all 0"):
        paper_weights("mpa:ltf+paper", (0, 0, 0, 0))


def test_decisions_are_deterministic_for_a_seed(engine_state):
    eng, st = engine_state
    a, b, c = _agent(seed=0), _agent(seed=0), _agent(seed=1)
    da, db, dc = _decide(a, eng, st), _decide(b, eng, st), _decide(c, eng, st)
    np.testing.assert_array_equal(da.candidates, db.candidates)
    np.testing.assert_array_equal(da.q, db.q)
    assert da.candidates.shape == (6, 6, 2) and da.q.shape == (6, 4)
    assert not np.allclose(da.candidates, dc.candidates)
    no_ad = _decide(_agent(adapter=False), eng, st)  # ablation: the 21 augmentations of the base plan
    assert no_ad.candidates.shape == (21, 6, 2)
    np.testing.assert_allclose(np.median(no_ad.candidates, 0), no_ad.base_plan, atol=1.5)


def test_checkpoints_round_trip_and_refuse_the_wrong_kind(tmp_path):
    torch.manual_seed(0)
    ad = ResidualAdapter(AdapterConfig(base="ltf", diffusion=TINY)).eval()
    ad.res_std.fill_(0.3)
    save_model(ad, tmp_path / "ad", {"note": "test"})
    back = load_model(tmp_path / "ad", "adapter", device="cpu")
    assert back.cfg == ad.cfg
    lat, ego, base = torch.randn(2, 128), torch.randn(2, 29), torch.randn(2, 6, 2)
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    torch.testing.assert_close(ad.sample(lat, ego, base, 4, g1), back.sample(lat, ego, base, 4, g2))
    q = QModel(QConfig(token_dim=16, bev_grid=2, hidden=16)).eval()
    save_model(q, tmp_path / "q")
    q2 = load_model(tmp_path / "q", "value", device="cpu")
    for k, v in q.state_dict().items():
        torch.testing.assert_close(v, q2.state_dict()[k])
    with pytest.raises(FormatError, match="expected 'value'"):
        load_model(tmp_path / "ad", "value")
    meta = json.loads((tmp_path / "q" / "config.json").read_text())
    meta["config"]["hidden"] = 32
    (tmp_path / "q" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(FormatError, match="does not match the config"):
        load_model(tmp_path / "q", "value")
    meta["config"]["bogus"] = 1
    (tmp_path / "q" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(FormatError, match="bogus"):
        load_model(tmp_path / "q", "value")
    with pytest.raises(FormatError, match="missing"):
        load_model(tmp_path / "nothing", "value")


def test_best_candidate_follows_the_weights_and_skips_collisions():
    from mpa.method.data import per_state

    plans = np.arange(6)[:, None, None] * np.ones((6, 6, 2), np.float32)
    data = {
        "state": np.array([0, 0, 0, 1, 1, 0]),
        "state_ego": np.zeros((3, 5)),
        "plan": plans,
        "base_plan": np.zeros((6, 6, 2), np.float32),
        "best": plans[[0, 0, 0, 3, 3, 0]],
        "returns": np.array(
            [[10, -6, 0, 0], [5, 0, 0, 0], [1, 0, 0, 0], [3, 0, 0, 0], [9, 0, 0, 0], [50, 0, -0.5, 0]], float
        ),
        "collided": np.array([False, False, False, False, True, False]),
    }
    t = per_state(data, weights=[1, 1, 20, 1])
    # state 0: 10 - 6 < 5; plan 5 collides within the T steps of its return (never a*, whatever
    # the weights); state 1: plan 4 collided in its first step
    assert t["best"][0, 0, 0] == 1 and t["best"][1, 0, 0] == 3
    assert t["best_safe"].tolist() == [True, True, False] and t["has_transitions"].tolist() == [True, True, False]
    assert t["base_safe"].tolist() == [True, False, False]  # state 1 has no transition of its base plan
    t = per_state(data, weights=[1, 0.1, 0, 1])
    assert t["best"][0, 0, 0] == 0  # 10 - 0.6 > 5
    data["collided"][0] = True  # state 0's base plan (plan 0) collides: not a safe target
    assert per_state(data, weights=[1, 1, 20, 1])["base_safe"].tolist() == [False, False, False]


def test_gradient_guidance_moves_samples_up_the_score():
    model = MultiModeDenoiser(TINY, 4).eval()
    target = torch.full((6, 2), 2.0)

    def score(x0):
        return -((x0 - target) ** 2).sum((1, 2))

    g = torch.Generator
    plain = model.sample(torch.zeros(1, 4), 8, g().manual_seed(0))[0]
    guided = model.sample(torch.zeros(1, 4), 8, g().manual_seed(0), guidance=score, guidance_scale=0.5)[0]
    assert score(guided).mean() > score(plain).mean() + 1.0
    c = MPAConfig.parse("mpa:ltf+guide=0.3")
    assert c.guidance == 0.3


def test_a_training_runs_its_epochs_unless_given_a_time_budget():
    """No wall-clock cap by default (where it stops would depend on the machine's load); an
    explicit budget stops after the epoch that passes it."""
    model = torch.nn.Linear(2, 1)
    x = torch.randn(8, 2)

    def batch(idx):
        return {"x": x[idx]}

    def loss(m, b):
        return {"loss": m(b["x"]).pow(2).mean()}

    assert TrainConfig().max_minutes is None
    assert len(fit(model, 8, batch, TrainConfig(epochs=3, batch_size=4), loss_fn=loss)) == 3
    assert len(fit(model, 8, batch, TrainConfig(epochs=3, batch_size=4, max_minutes=1e-9), loss_fn=loss)) == 1
