"""The offline selection check against hand-made returns: a Q that equals the true returns has
no regret and never picks an unsafe candidate; its negation picks the worst."""

import numpy as np
import pytest
import torch

from mpa.method.diagnostics import selection_quality


class ReturnsAsQ(torch.nn.Module):
    """Q = the stored returns of the plan (looked up by its first waypoint's x), times ``sign``."""

    def __init__(self, table, sign=1.0):
        super().__init__()
        self.table, self.sign = table, sign

    def scene(self, images):
        return torch.zeros(len(images), 1), torch.zeros(len(images), 1)

    def forward(self, tokens, bev, ego, plans):
        idx = plans[..., 0, 0].round().long().clamp(min=0)
        return self.sign * torch.as_tensor(self.table)[idx]


def test_selection_quality_of_a_perfect_and_an_inverted_q(monkeypatch):
    n = 6
    returns = np.array(
        [[5, 0, 0, 0], [9, 0, -1, 0], [1, 0, 0, 0], [2, 0, 0, 0], [3, 0, 0, 0], [0, 0, 0, 0]], np.float32
    )
    plans = np.zeros((n, 6, 2), np.float32)
    plans[:, 0, 0] = np.arange(n)
    data = {
        "state": np.array([0, 0, 0, 1, 1, 1]),
        "plan": plans,
        "returns": returns,
        "collided": np.zeros(n, bool),
        "state_images": np.zeros((2, 6, 4, 4, 3), np.uint8),
        "state_features": np.zeros((2, 29), np.float32),
    }
    monkeypatch.setattr("mpa.method.diagnostics.load_counterfactual", lambda dirs: data)
    good = selection_quality(ReturnsAsQ(returns), ["x"])
    # weights 1/1/20/1: plan 1 (9 - 20) is worse than plan 0 (5); a perfect Q has no regret
    assert good["mean_regret"] == 0 and good["unsafe_pick_rate"] == 0 and good["rank_correlation"] > 0.99
    bad = selection_quality(ReturnsAsQ(returns, -1.0), ["x"])
    # inverted: picks plan 1 (unsafe; regret 5 - (9 - 20) = 16) and plan 5 (regret 3)
    assert bad["unsafe_pick_rate"] == 0.5 and bad["mean_regret"] == (16 + 3) / 2
    assert bad["states_with_unsafe_candidates"] == 1 and bad["unsafe_pick_rate_where_both"] == 1.0
    # state 0's collision values: safe plans 0 and 2 at 0, unsafe plan 1 at -1 (inverted: +1)
    assert good["collision_head_auc_where_both"] == 1.0 and bad["collision_head_auc_where_both"] == 0.0
    # an ensemble of the perfect and the inverted Q: their mean ranks every plan alike (ties: the
    # first candidate); pessimism then prefers the plan the two disagree on least
    mixed = selection_quality([ReturnsAsQ(returns), ReturnsAsQ(returns, -1.0)], ["x"])
    assert mixed["mean_regret"] == (0 + 1) / 2  # state 0: plan 0 (best); state 1: plan 3 (3 - 2)
    careful = selection_quality([ReturnsAsQ(returns), ReturnsAsQ(2 * returns)], ["x"], pessimism=1.0)
    # members 1x and 2x: mean 1.5 t, std 0.5 |t|; pessimism 1 ranks by 1.5 t - 0.5 |t|
    # state 0 totals (5, -11, 1): 5, -22, 1 -> plan 0; state 1 (2, 3, 0): 2, 3, 0 -> plan 4
    assert careful["mean_regret"] == 0 and careful["unsafe_pick_rate"] == 0


def _noisy_collision_head(monkeypatch):
    """One state, four safe candidates with true route returns 1..4; the predicted returns are
    right but for a collision head that falls by 0.1 per candidate. Returns (predicted, data)."""
    true = np.array([[1, 0, 0, 0], [2, 0, 0, 0], [3, 0, 0, 0], [4, 0, 0, 0]], np.float32)
    predicted = true.copy()
    predicted[:, 2] = [0.0, -0.1, -0.2, -0.3]
    plans = np.zeros((4, 6, 2), np.float32)
    plans[:, 0, 0] = np.arange(4)
    data = {
        "state": np.zeros(4, int),
        "plan": plans,
        "returns": true,
        "collided": np.zeros(4, bool),
        "state_images": np.zeros((1, 6, 4, 4, 3), np.uint8),
        "state_features": np.zeros((1, 29), np.float32),
    }
    monkeypatch.setattr("mpa.method.diagnostics.load_counterfactual", lambda dirs: data)
    return predicted, data


def test_among_safe_candidates_a_noisy_collision_head_decides_the_ranking(monkeypatch):
    """Four safe candidates whose true route returns are 1..4: a Q right about the route but
    whose collision head falls by 0.1 per candidate (no candidate collides) ranks them exactly
    backwards at collision weight 20 (totals 1, 0, -1, -2); without that term its ranking is
    exact. The spreads say why: 20 x std(0, .1, .2, .3) = 2.236 against the route's 1.118."""
    predicted, data = _noisy_collision_head(monkeypatch)
    out = selection_quality(ReturnsAsQ(predicted), ["x"], weights=(1, 1, 20, 1))
    safe = out["among_safe"]
    assert safe["states"] == 1 and out["mean_regret"] == 3.0  # picks route 1 where 4 was there
    assert safe["rank_correlation_per_principle"]["route"] > 0.99
    assert safe["states_per_principle"]["collision"] == 0  # the true collision return does not vary
    assert abs(safe["rank_correlation_of_the_total"] + 1) < 1e-9
    assert abs(safe["rank_correlation_of_the_total_without_collision"] - 1) < 1e-9
    assert abs(safe["weighted_spread_predicted"]["collision"] - 20 * np.std([0, 0.1, 0.2, 0.3])) < 1e-5
    assert safe["weighted_spread_true"]["collision"] == 0
    assert abs(safe["weighted_spread_predicted"]["route"] - safe["weighted_spread_true"]["route"]) < 1e-6


def test_a_collision_tolerance_ranks_the_safe_candidates_by_progress_and_can_pick_an_unsafe_one(monkeypatch):
    """The noisy-head case above with tolerances (collision values 0, -.1, -.2, -.3, best 0):
    D = 0.35 counts all four as safe (totals = route: exact ranking, no regret); D = 0.15
    counts the first two as safe and the others 0.05 and 0.15 beyond (totals 1, 2, 2, 1: the
    first best is route 2, regret 2). And the price: in the first test's state 0, plan 1
    (route 9, collision -1) against plan 0 (route 5, safe): at D = 0.9 it pays 20 x 0.1 = 2 and
    wins (7 > 5); at D = 0.7 it pays 6 and loses (3 < 5)."""
    predicted, data = _noisy_collision_head(monkeypatch)
    w = (1, 1, 20, 1)
    wide = selection_quality(ReturnsAsQ(predicted), ["x"], weights=w, collision_tolerance=0.35)
    assert wide["mean_regret"] == 0
    assert abs(wide["among_safe"]["rank_correlation_of_the_ranking"] - 1) < 1e-9
    assert abs(wide["among_safe"]["rank_correlation_of_the_total"] + 1) < 1e-9  # the plain sum, unchanged
    narrow = selection_quality(ReturnsAsQ(predicted), ["x"], weights=w, collision_tolerance=0.15)
    assert abs(narrow["mean_regret"] - 2.0) < 1e-6

    returns = np.array([[5, 0, 0, 0], [9, 0, -1, 0]], np.float32)
    plans = np.zeros((2, 6, 2), np.float32)
    plans[:, 0, 0] = np.arange(2)
    data.update(state=np.zeros(2, int), plan=plans, returns=returns, collided=np.zeros(2, bool))
    risky = selection_quality(ReturnsAsQ(returns), ["x"], weights=w, collision_tolerance=0.9)
    assert risky["unsafe_pick_rate"] == 1.0 and risky["mean_regret"] == 5 - (9 - 20)
    assert selection_quality(ReturnsAsQ(returns), ["x"], weights=w, collision_tolerance=0.7)["unsafe_pick_rate"] == 0


def test_tolerant_totals_against_a_loop():
    """The vectorized rule against its definition, candidate by candidate."""
    from mpa.method.diagnostics import tolerant_totals

    rng = np.random.default_rng(0)
    q = rng.normal(size=(3, 5, 7, 4))
    w = np.array([0.25, 1, 20, 1])
    got = tolerant_totals(q, w, 0.3)
    for idx in np.ndindex(3, 5):
        best = q[idx][:, 2].max()
        for k in range(7):
            row = q[idx][k].copy()
            row[2] = min(0.0, row[2] - best + 0.3)
            assert abs(got[idx][k] - row @ w) < 1e-12
    plain = tolerant_totals(q, w, 0.0)
    assert np.array_equal(plain, q @ w)


def test_the_collision_heads_auc_counts_ties_half():
    from mpa.method.diagnostics import _auc

    # pairs (safe, unsafe): (0, 0) tie, (0, -1) right, twice over
    assert _auc(np.array([0.0, 0.0]), np.array([0.0, -1.0])) == 0.75
    assert _auc(np.array([-2.0]), np.array([-1.0, 0.0])) == 0.0


def test_the_offline_check_names_a_missing_checkpoint_and_exits_2(tmp_path):
    import typer
    from typer.testing import CliRunner

    from bench.bench_q_selection import main

    app = typer.Typer()
    app.command()(main)
    missing = tmp_path / "value-x"
    r = CliRunner().invoke(app, ["--data", str(tmp_path), "--value", str(missing), "--out", str(tmp_path / "o.json")])
    assert r.exit_code == 2 and str(missing / "config.json") in r.output and "Traceback" not in r.output, r.output
    assert not (tmp_path / "o.json").exists()


def test_a_points_lateral_offset_from_the_route_by_hand():
    """bench.bc_target_report: the route is the ego (origin) then its landmarks, linear in x."""
    from bench.bc_target_report import lateral_from_route

    straight = np.array([[[8.0 * k, 1.0] for k in range(1, 6)]])  # y = 1 from x = 8 on
    bend = np.array([[[8.0, 0.0], [16.0, 8.0], [24.0, 16.0], [32.0, 24.0], [40.0, 32.0]]])  # y = x - 8 beyond 8
    marks = np.concatenate([straight, bend, bend[:, ::-1]])  # the last: landmarks out of order
    points = np.array([[4.0, 3.0], [12.0, 4.0], [50.0, 30.0]])
    got = lateral_from_route(points, marks)
    # y at x=4: halfway between the origin's 0 and the first landmark's 1 -> 3 - 0.5; at x=12 on
    # the bend: 4 -> 0; beyond the last landmark (x=40, y=32) the route's y holds -> 30 - 32
    np.testing.assert_allclose(got, [2.5, 0.0, -2.0])


def test_principle_influence_on_hand_made_decisions():
    """Three ranked steps and one without a ranking (NaN): in the first the collision value
    flips the pick to the longer plan, in the second it agrees with route, in the third only
    route decides; the head calls longer plans safer where its values differ (rank
    correlation +1); the zero-valued terms decide nothing."""
    from mpa.method.diagnostics import principle_influence

    q = np.zeros((4, 3, 4))
    q[0, :, 0] = [3.0, 2.0, 1.0]  # route prefers candidate 0 ...
    q[0, :, 2] = [-0.3, -0.2, -0.1]  # ... the collision head candidate 2 (x 20 outbids it)
    q[1, :, 0] = [1.0, 2.0, 3.0]
    q[1, :, 2] = [-0.3, -0.2, -0.1]
    q[2, :, 0] = [0.0, 5.0, 0.0]  # collision values all equal: route alone picks 1
    q[3] = np.nan
    candidates = np.zeros((4, 3, 6, 2))
    candidates[:, :, -1, 0] = [10.0, 20.0, 30.0]  # plan lengths 10, 20, 30 m
    out = principle_influence(q, np.array([2, 2, 1, 0]), candidates, (1.0, 1.0, 20.0, 1.0))
    assert out["steps"] == 3
    # without collision: 0, 2, 1 (step 0 changes); without route: 2, 2, 0 (step 2 changes)
    assert out["pick_changes_without"] == {"route": 1 / 3, "dist": 0.0, "collision": 1 / 3, "speed": 0.0}
    assert np.isclose(out["plan_length_chosen"], 80 / 3)  # 30, 30, 20
    assert out["plan_length_without_collision"] == 20.0  # 10, 30, 20
    assert out["plan_length_all_candidates"] == 20.0
    assert np.isclose(out["collision_length_rank_corr"], 1.0)  # step 2 (no spread) left out


def test_the_principle_influence_script_reads_records_by_agent_and_split(tmp_path):
    """bench.bench_principle_influence over record folders laid out as a benchmark's: the
    numbers are ``principle_influence`` of the record's own arrays, an episode that two parts
    both hold counts once, other agents are left out, and an agent without records is an error
    naming it."""
    import json

    import typer

    from bench.bench_principle_influence import main
    from mpa.config import SimConfig
    from mpa.episodes.runner import SelectionConfig, run_episode
    from mpa.method.diagnostics import principle_influence
    from mpa.registry import make_agent
    from mpa.scene.catalog import resolve_scene
    from mpa.scene.io import load_scene

    scene = load_scene(resolve_scene("straight_lead"))
    rec = run_episode(
        scene,
        make_agent("route-follower"),
        0,
        SimConfig(max_steps=6),
        "rf",
        selection=SelectionConfig(candidates=True, horizon=2),
    )
    a = rec.arrays
    rng = np.random.default_rng(0)
    q = rng.normal(size=a.candidate_q.shape)
    rec.arrays = a.replace(candidate_q=q, chosen=(q @ np.array([0.25, 1, 20, 1])).argmax(1))
    agent = "mpa:ltf+paper"
    for part in ("ablations", "main"):  # the same episode in two parts
        folder = rec.save(tmp_path / part / "episodes" / "mpa_ltf_paper" / "S0" / "seed0")
        (folder / "metrics.json").write_text(json.dumps({"agent": agent, "scene": "S0", "seed": 0, "split": "unseen"}))
    other = rec.save(tmp_path / "main" / "episodes" / "ltf" / "S0" / "seed0")
    (other / "metrics.json").write_text(json.dumps({"agent": "ltf", "scene": "S0", "seed": 0, "split": "unseen"}))
    out = tmp_path / "out.json"
    parts = [tmp_path / "ablations" / "episodes", tmp_path / "main" / "episodes"]
    main(episodes=parts, agent=[agent], weights="0.25,1,20,1", seed=0, out=out)
    got = json.loads(out.read_text())["results"]
    assert list(got) == [agent] and list(got[agent]) == ["unseen"]
    want = principle_influence(q, rec.arrays.chosen, a.candidates, (0.25, 1, 20, 1))
    assert got[agent]["unseen"] == {"episodes": 1, **want}  # counted once, from its own arrays
    assert got[agent]["unseen"]["pick_changes_without"]["collision"] > 0  # the random values do decide
    with pytest.raises(typer.BadParameter, match="mpa:vad"):
        main(episodes=parts, agent=["mpa:vad"], weights="0.25,1,20,1", seed=0, out=out)


def test_raster_agreement_by_hand():
    """bench.bench_bev_transfer.raster_agreement on a two-frame, one-channel raster: the AUC is
    the share of (true, false) cell pairs ordered right (ties half), the means and the
    frame-to-frame spread and the BCEs as computed here by hand; a channel without true cells
    gives NaN."""
    from bench.bench_bev_transfer import raster_agreement

    true = np.zeros((2, 2, 2, 2), np.uint8)
    true[0, 0, 0, 0] = true[1, 0, 1, 1] = 1  # channel 0: one true cell per frame; channel 1: none
    pred = np.zeros((2, 2, 2, 2))
    pred[0, 0] = [[0.9, 0.1], [0.2, 0.9]]  # frame 0: the true cell 0.9, a false one ties it
    pred[1, 0] = [[0.5, 0.3], [0.3, 0.4]]  # frame 1: the true cell 0.4 below one false cell
    out = raster_agreement(pred, true, ("a", "b"))
    # true cells 0.9, 0.4 against the false 0.1, 0.2, 0.9, 0.5, 0.3, 0.3:
    # 0.9 beats 5 and ties 1 (5.5), 0.4 beats 4 (4): (5.5 + 4) / 12
    assert np.isclose(out["a"]["auc"], 9.5 / 12)
    assert np.isclose(out["a"]["probability_on_true"], 0.65)
    assert np.isclose(out["a"]["probability_on_false"], (0.1 + 0.2 + 0.9 + 0.5 + 0.3 + 0.3) / 6)
    assert out["a"]["true_share"] == 0.25
    assert np.isclose(out["a"]["frame_std_predicted"], np.mean(np.abs(pred[0, 0] - pred[1, 0]) / 2))
    assert np.isclose(out["a"]["frame_std_true"], 0.5 * 2 / 4)  # two cells differ (std 0.5), two do not
    assert np.isnan(out["b"]["auc"]) and np.isnan(out["b"]["probability_on_true"])
    # BCE: frame 0 -ln(.9 .9 .8 .1), frame 1 -ln(.5 .7 .7 .4), over 8 cells
    assert np.isclose(out["a"]["bce"], (2.73653 + 2.32279) / 8, atol=1e-4)
    # the prior: the two true cells 0.5 in both frames (-ln 0.5 four times), the rest ~0
    assert np.isclose(out["a"]["prior_bce"], 4 * np.log(2) / 8, atol=1e-4)


def test_town_separation_by_hand():
    """bench.bench_bev_probe.town_separation: two splits of two scenes each on a line. Split a's
    frames sit at 0 and 2, b's at 10 and 12 (one frame per scene): the means 11 - 1 = 10 apart,
    every frame 1 from its own split's mean, and with a frame's scene left out the nearer mean
    is still its own split's."""
    from bench.bench_bev_probe import town_separation

    xa, xb = np.array([[0.0], [2.0]]), np.array([[10.0], [12.0]])
    out = town_separation(xa, np.array([0, 1]), xb, np.array([0, 1]))
    assert out == {"mean_distance": 10.0, "within_distance": 1.0, "held_out_scene_accuracy": 1.0}
    # a scene of b that lies among a's: left out, b's mean is the other b frame (12), a's is 1
    out = town_separation(xa, np.array([0, 1]), np.array([[1.5], [12.0]]), np.array([0, 1]))
    assert out["held_out_scene_accuracy"] == 0.75


def test_adapter_braking_distance_ratio_by_hand():
    """bench.bench_adapter_braking.distance_ratio: the distance to a plan's last waypoint over
    its state's base plan's, the base floored at 0.5 m; summary's share below one half."""
    from bench.bench_adapter_braking import distance_ratio, summary

    base = np.zeros((2, 6, 2))
    base[0, -1] = [30.0, 40.0]  # 50 m in 3 s
    base[1, -1] = [0.1, 0.0]  # standing: the floor, 0.5 m
    plans = np.zeros((2, 3, 6, 2))
    plans[0, :, -1] = [[3.0, 4.0], [15.0, 20.0], [60.0, 80.0]]  # 5, 25, 100 m
    plans[1, :, -1] = [[0.0, 0.25], [0.5, 0.0], [0.0, 1.0]]
    ratio = distance_ratio(plans, base)
    np.testing.assert_allclose(ratio, [[0.1, 0.5, 2.0], [0.5, 1.0, 2.0]])
    np.testing.assert_allclose(distance_ratio(plans[:, 0], base), [0.1, 0.5])  # one plan per state
    assert summary(ratio)["share_below_half"] == 1 / 6  # 0.5 is not below one half


def test_sc_candidates_hazard_steps_and_speed_ratio_by_hand():
    """bench.bench_sc_candidates: the first step with an unsafe candidate and the first with no
    safe one (NaN rows: not computed), and a plan's 3 s distance over the speed held for 3 s."""
    from bench.bench_sc_candidates import episode_summary, hazard_steps, speed_ratio, step_table

    nan = np.nan
    q = np.array([[0.0, 0.0], [nan, nan], [0.0, -0.5], [-0.2, -0.5], [-1.0, 0.0]])
    assert hazard_steps(q) == (2, 3)
    assert hazard_steps(np.zeros((3, 2))) == (None, None)
    cand = np.zeros((2, 2, 6, 2))
    cand[0, :, -1] = [[30.0, 0.0], [0.0, 15.0]]  # at 10 m/s: hold (1.0) and half (0.5)
    cand[1, :, -1] = [[1.5, 0.0], [6.0, 0.0]]  # standing: the 1 m/s floor, 3 m
    np.testing.assert_allclose(speed_ratio(cand, np.array([10.0, 0.0])), [[1.0, 0.5], [0.5, 2.0]])
    ego = np.zeros((2, 5))
    ego[:, 3] = [10.0, 0.0]
    q_true = np.zeros((2, 2, 4))
    q_true[0, 0, 2] = -0.3  # step 0: one unsafe; step 1: none safe
    q_true[1, :, 2] = -1.0
    arrays = {"candidates": cand, "ego_state": ego, "chosen": np.array([1, -1]), "candidate_q_true": q_true}
    out = episode_summary(arrays)
    assert (out["first_unsafe_step"], out["no_safe_step"]) == (0, 1)
    assert out["at_first_unsafe"] == {"min_ratio": 0.5, "chosen_ratio": 0.5}
    assert out["before_no_safe"] == out["at_first_unsafe"]
    rows = step_table(arrays)
    assert [(r["speed"], r["unsafe"], r["candidates"]) for r in rows] == [(10.0, 1, 2), (0.0, 2, 2)]
    assert (rows[0]["chosen_collision"], rows[0]["chosen_ratio"], rows[0]["min_ratio"]) == (0.0, 0.5, 0.5)
    assert rows[1]["chosen_collision"] is None and rows[1]["min_ratio"] == 0.5  # the base plan was driven


def test_the_fallback_choice_counts_the_steps_that_drive_the_stop():
    """bench.bench_fallback_choice: the stop is found by name among an MPA agent's candidates
    (after the 20 samples of the paper's configuration, after the base plan and the samples with
    the margin), and the speeds are those of the steps that chose it (hand-picked)."""
    import numpy as np

    from bench.bench_fallback_choice import FALLBACK, stop_speeds
    from mpa.method.options import candidate_names

    assert candidate_names("mpa:ltf+paper+fallback", 21).index(FALLBACK) == 20
    assert candidate_names("mpa:ltf+ensemble=3+pessimism=1+fallback", 22).index(FALLBACK) == 21
    assert candidate_names("mpa:ltf+paper", 20).count(FALLBACK) == 0
    speeds = stop_speeds(np.array([20, 3, 20, 20, 0]), np.array([5.0, 4.0, 1.0, 0.5, 0.2]), 20)
    np.testing.assert_array_equal(speeds, [5.0, 1.0, 0.5])
    assert stop_speeds(np.array([1, 2]), np.array([1.0, 2.0]), 20).size == 0


def test_scene_kind_breakdown_pairs_scenes_within_each_town_and_kind():
    """Hand-made episodes: the agent loses 30 on the two cut-in scenes and gains 10 elsewhere;
    each group's difference is the mean of its scenes' differences (training seeds pooled), and
    the collision shares count that group's episodes."""
    from bench.scene_kind_breakdown import breakdown, kind_of

    scenes = ["A_straight_sc_cut_in_1", "B_straight_sc_cut_in_2", "A_curve_sc_sudden_brake_3", "B_merge_sc_brake_4"]
    rows = []

    def episode(agent, scene, score, term):
        return {"agent": agent, "scene": scene, "split": "safety_critical", "hdscore": score, "termination": term}

    for s in scenes:
        cut = kind_of(s) == "cut_in"
        rows.append(episode("ltf", s, 50.0, "route_complete"))
        for train_seed, delta in ((0, -25.0), (1, -35.0)) if cut else ((0, 10.0), (1, 10.0)):
            agent = "mpa:ltf+paper" + (f"+train_seed={train_seed}" if train_seed else "")
            rows.append(episode(agent, s, 50.0 + delta, "collision_agent" if cut else "route_complete"))
    table = breakdown(rows, "mpa:ltf+paper", "ltf", "safety_critical")
    assert kind_of("A_curve_0013") == "nominal"
    assert table["cut_in"]["difference"]["mean"] == pytest.approx(-30.0)
    assert table["all but cut_in"]["difference"]["mean"] == pytest.approx(10.0)
    assert table["all"]["difference"]["mean"] == pytest.approx(-10.0)
    town_a = table["town A"]["difference"]
    assert town_a["scenes"] == 2 and town_a["mean"] == pytest.approx(-10.0)
    assert table["cut_in"]["collisions"] == {"mpa:ltf+paper": 1.0, "ltf": 0.0}
    assert table["all"]["collisions"]["mpa:ltf+paper"] == pytest.approx(0.5)
    only_a = breakdown([r for r in rows if r["scene"].startswith("A_")], "mpa:ltf+paper", "ltf", "safety_critical")
    assert "town B" not in only_a and only_a["town A"]["difference"]["mean"] == pytest.approx(-10.0)
