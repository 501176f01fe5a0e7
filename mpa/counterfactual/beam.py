"""Beam search over counterfactual branches (the core of the paper's Algorithm 1).

From a state, the base agent plans; each beam's plan is augmented into the rotation x scale
behaviours; all branches step together in the batched engine; branches that stray more than
``lateral_limit`` from the reference route or whose weighted step reward falls below
``min_step_reward`` are rejected; colliding branches are kept as transitions (for the Q data)
but marked and not expanded; the K best by cumulative weighted reward continue.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mpa.agents.base import Agent
from mpa.counterfactual.augment import AugmentConfig, augment
from mpa.errors import InputError
from mpa.sim.engine import Engine
from mpa.sim.state import WorldState


@dataclass(frozen=True)
class BeamConfig:
    horizon: int = 5
    beams: int = 4
    lateral_limit: float = 0.6  # [m] delta: the rendering-faithful corridor around the reference
    min_step_reward: float = -np.inf  # r_c on the weighted step reward
    weights: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    augment: AugmentConfig = field(default_factory=AugmentConfig)

    def __post_init__(self) -> None:
        if self.horizon < 1 or self.beams < 1:
            raise InputError("beam search needs horizon >= 1 and beams >= 1")
        if self.lateral_limit <= 0:
            raise InputError("lateral_limit must be positive")


@dataclass
class BeamStep:
    """All branches tried at one depth. parent (N,) beam index; modes (N, 2); plans (N, H, 2);
    rewards (N, 4); cumulative (N,); lateral (N,); rejected_lateral / rejected_reward /
    collided (N,) bool; kept (N,) bool (continues as a beam)."""

    parent: np.ndarray
    modes: np.ndarray
    plans: np.ndarray
    rewards: np.ndarray
    cumulative: np.ndarray
    lateral: np.ndarray
    rejected_lateral: np.ndarray
    rejected_reward: np.ndarray
    collided: np.ndarray
    kept: np.ndarray


def beam_search(
    engine: Engine,
    state: WorldState,
    agent,
    cfg: BeamConfig = BeamConfig(),
    rng: np.random.Generator | None = None,
    history: np.ndarray | None = None,
) -> list[BeamStep]:
    """``history`` (P, 4): the ego's past poses [x, y, yaw, v] before ``state``, oldest first.
    The agent is reset before every beam's plan with that beam's own past (the given history,
    then the beam's path), so a policy with a pose history never plans from another beam's."""
    if state.batch_size != 1:
        raise InputError("beam search starts from one world")
    past = [] if history is None else [np.asarray(h, float) for h in history]
    hists = [past + [state.ego[0, :4].copy()]]
    from mpa.geometry import polyline_project

    w = np.asarray(cfg.weights, float)
    beams, cum = state, np.zeros(1)
    steps: list[BeamStep] = []
    n_aug = cfg.augment.count
    for _ in range(cfg.horizon):
        k = beams.batch_size
        # the base agent plans for every beam (one call per beam: policies keep per-episode history)
        base = np.concatenate([_plan(agent, engine, beams.take([i]), hists[i]) for i in range(k)])
        cands = [augment(base[i], cfg.augment, rng) for i in range(k)]
        plans = np.concatenate([c.plans for c in cands])
        modes = np.concatenate([c.modes for c in cands])
        parent = np.repeat(np.arange(k), n_aug)
        branches = beams.take(parent)
        nxt, out = engine.step_plans(branches, plans)  # every branch in one batched step
        step_r = out.rewards @ w
        total = cum[parent] + step_r
        _, lat, _ = polyline_project(nxt.ego[:, :2], engine.ctx.route, engine.ctx.route_cum)
        lat = np.abs(lat)
        rej_lat = lat > cfg.lateral_limit
        rej_rew = step_r < cfg.min_step_reward
        collided = out.collision
        alive = ~rej_lat & ~rej_rew & ~collided & ~nxt.done
        order = np.argsort(-np.where(alive, total, -np.inf), kind="stable")[: cfg.beams]
        # kept beams in index order: the generator stores beam states in this order and
        # transitions refer to them by parent index
        order = np.sort(order[alive[order]])
        kept = np.zeros(len(plans), bool)
        kept[order] = True
        steps.append(BeamStep(parent, modes, plans, out.rewards, total, lat, rej_lat, rej_rew, collided, kept))
        if not len(order):
            break
        beams, cum = nxt.take(order), total[order]
        hists = [hists[parent[j]] + [nxt.ego[j, :4].copy()] for j in order]
    return steps


def _plan(agent: Agent, engine: Engine, state: WorldState, hist: list[np.ndarray]) -> np.ndarray:
    agent.reset(engine, state, history=hist[:-1])  # this beam's own past; the agent appends the current pose
    return agent.plan_batch(engine, state)
