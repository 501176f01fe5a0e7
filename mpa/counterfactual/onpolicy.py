"""On-policy counterfactual states (DAgger-style): the agent drives the scene in closed loop, and
every ``frame_stride`` steps the candidates it ranks there (an MPA agent's K adapter samples and
the base plan) are rolled out from that state by the simulator for their T-step returns.

Why: teacher-forced data (``states="expert"``) holds expert states and augmentations of the base
plan, while at inference the Q model ranks adapter samples in the states its own choices lead to;
measured offline, that mismatch is where it picks unsafe candidates (docs/results.md). This data
is on that distribution. It has the teacher-forced data's format, so one training reads both.

Each stored state is what the agent saw: its cameras, BEV and the ego features of its own pose
history (``features.history_features``, the policies' closed-loop formula). Labels of the
``mode`` column: (AGENT_MODE, k) for the agent's candidate k; the base plan, added when the agent
does not rank it itself, is (1, 3), the identity of the augmentations. ``collided``: the
candidate collides or leaves the drivable area within its T steps; ``done``: that, or the episode
ends in them."""

from __future__ import annotations

import numpy as np

from mpa.counterfactual.returns import candidate_returns
from mpa.policies import features as F
from mpa.sim.rewards import Principle, PrincipleWeights

AGENT_MODE = 100  # the ``mode`` rotation label of an agent's own candidate
BASE_MODE = (1, 3)  # the augmentations' identity (unrotated, unscaled): the base plan


def candidates_with_base(candidates: np.ndarray, base_plan: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K', H, 2) plans and (K', 2) mode labels: the agent's candidates, and the base plan when
    none of them is it."""
    k = len(candidates)
    modes = np.stack([np.full(k, AGENT_MODE), np.arange(k)], 1)
    if k and np.any(np.abs(candidates - base_plan).max((1, 2)) < 1e-9):
        return candidates, modes
    return np.concatenate([candidates, base_plan[None]]), np.concatenate([modes, [BASE_MODE]])


def agent_states(scene, engine, agent, renderer, bev_obs, cfg, states: dict, trans: dict, counts: dict) -> None:
    """One closed-loop episode of ``agent`` (seed ``cfg.seed``, the evaluation's default weights);
    appends its states and scored candidates to the shard tables."""
    w = np.asarray(cfg.weights, float)
    state = engine.reset(1, seed=cfg.seed)
    agent.reset(engine, state, seeds=np.array([cfg.seed]))
    weights = np.asarray(PrincipleWeights.default_tuple(), float)  # what the runner passes
    hist: list[np.ndarray] = []
    step = 0
    while not state.done[0]:
        hist.append(state.ego[0, :4].copy())
        d = agent.act(engine, state, weights=weights)
        if step % cfg.frame_stride == 0:
            plans, modes = candidates_with_base(d.candidates[0], d.base_plan[0])
            _store_state(scene, engine, state, hist, renderer, bev_obs, cfg, states)
            forks = state.take(np.zeros(len(plans), np.int64))
            labels = candidate_returns(
                engine, forks, plans, cfg.horizon, cfg.gamma, cfg.tail, tail_counts=cfg.tail_counts
            )
            rewards, returns, final = labels.rewards, labels.returns, labels.final  # rewards (T, K, 4)
            collided = (rewards[:, :, int(Principle.COLLISION)] < 0).any(0)
            best = int(np.argmax(returns @ w))
            n = len(plans)
            trans["state"].append(np.full(n, len(states["ego"]) - 1, np.int64))
            trans["plan"].append(plans.astype(np.float32))
            trans["base_plan"].append(np.repeat(d.base_plan[:1], n, 0).astype(np.float32))
            trans["mode"].append(modes.astype(np.int16))
            trans["rewards"].append(np.transpose(rewards, (1, 0, 2)).astype(np.float32))
            trans["returns"].append(returns.astype(np.float32))
            trans["best"].append(np.repeat(plans[best][None], n, 0).astype(np.float32))
            trans["collided"].append(collided)
            trans["done"].append(collided | final.done)
            trans["depth"].append(np.zeros(n, np.int16))
            trans["frame"].append(np.full(n, step, np.int32))
            counts["collided"] += int(collided.sum())
            for m in modes:
                key = f"{m[0]}_{m[1]}"
                counts["per_mode"][key] = counts["per_mode"].get(key, 0) + 1
        state, _ = engine.step_plans(state, d.plan)
        step += 1


def _store_state(scene, engine, state, hist, renderer, bev_obs, cfg, states: dict) -> None:
    states["bev"].append(bev_obs.observe(engine, state))
    states["ego"].append(state.ego[0].astype(np.float32))
    states["features"].append(
        F.history_features(hist, scene.dt, scene.speed_limit, engine.ctx.route, engine.ctx.route_cum)
    )
    if renderer is not None:
        outs = renderer.render(state.ego[0], state.agents[0], state.agent_valid[0], *cfg.image_hw)
        states["images"].append(np.stack([o.rgb for o in outs.values()]))
    else:
        states["images"].append(np.zeros((6, *cfg.image_hw, 3), np.uint8))
