"""The returns a candidate plan is labelled with: its plan executed open loop for T steps from a
forked world, then, optionally, a braking tail that tells whether the state it reached is doomed.

Why a tail: HUGSIM's ego brakes at most 2 m/s^2, so stopping from the towns' 13.9 m/s takes 7 s
and 48 m, while the paper's T = 5 steps look 1.25 s ahead. A plan that speeds towards a queue is
collision-free for those 1.25 s and doomed after them, and its T-step return ranks it first
(route progress pays for speed). Measured on the states ``mpa:ltf+paper`` visits, that is how it
fails (docs/method.md). The tail continues each world after its T plan steps with a fixed
fallback: brake as hard as the vehicle can along the reference route, for ``tail`` more steps.
If the fallback collides, no braking saves the state the plan reached, and the plan's
collision return gets one colliding step at T: ``-gamma^T``. What counts as the fallback
colliding (``TAIL_COUNTS``): "collision_or_off_road", any step the collision principle
penalises (the first version of the check); "obstacles_ahead", only what braking cannot avoid,
an agent ahead of the ego or a static obstacle. Measured on ltf's data, 28 % of the first
version's marks were the fallback leaving the drivable area on its way back to the route and
6 % followers running into the braking ego (``bench/bench_tail_collisions.py``): neither says
that the state the plan reached is doomed. Nothing
else of the tail is added (its progress is the fallback's, not the plan's), so the other
principles keep the paper's T-step returns, and a doomed plan costs ``w_collision * gamma^T``:
with T = 5 and the default weight 20, 11.8, more than a 1.25 s plan can gain in progress up to
11.5 m/s (``mpa.sim.rewards.progress_bound``: 1.02 per m/s).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mpa.errors import InputError
from mpa.sim.engine import Engine
from mpa.sim.rewards import Principle
from mpa.sim.state import StepOutput, WorldState

MAX_TAIL = 200  # steps: an episode's length
BRAKING_TAIL = 28  # steps (7 s): braking at 2 m/s^2 stops the ego from the towns' 13.9 m/s
# what makes the braking fallback count as colliding (the module's docstring)
TAIL_COUNTS = ("collision_or_off_road", "obstacles_ahead")


def check_tail_counts(value: str, what: str = "what the braking tail counts") -> str:
    """``value`` if it is one of ``TAIL_COUNTS``, else an InputError naming ``what``."""
    if value not in TAIL_COUNTS:
        raise InputError(f"{what} must be one of {', '.join(TAIL_COUNTS)}, not {value!r}")
    return value


@dataclass(frozen=True)
class CandidateReturns:
    """final: the worlds after the T plan steps (before the tail); rewards (T, N, 4): the plan's
    steps; tail_rewards (tail, N, 4): the fallback's; doomed (N,): the fallback collided;
    returns (N, 4): the T-step discounted returns, the collision column with ``-gamma^T`` where
    doomed."""

    final: WorldState
    rewards: np.ndarray
    tail_rewards: np.ndarray
    doomed: np.ndarray
    returns: np.ndarray


def braking_plans(engine: Engine, state: WorldState) -> np.ndarray:
    """(B, H, 2) ego-frame plans that stop each world as fast as its vehicle can, on the
    reference route: waypoint k at the distance braking at ``min_accel`` covers in k plan
    steps from the current speed, along the route from the ego's projection on it."""
    from mpa.geometry import polyline_interp, polyline_project, world_to_ego

    cfg = engine.config
    decel = -cfg.vehicle.min_accel
    v = np.maximum(state.ego[:, 3], 0.0)[:, None]
    t = np.arange(1, cfg.plan_horizon + 1) * cfg.plan_dt
    stop = v / decel
    travelled = np.where(t < stop, v * t - 0.5 * decel * t**2, v**2 / (2 * decel))  # (B, H)
    s0, _, _ = polyline_project(state.ego[:, :2], engine.ctx.route, engine.ctx.route_cum)
    points, _ = polyline_interp(engine.ctx.route, engine.ctx.route_cum, s0[:, None] + travelled)
    return world_to_ego(points, state.ego_pose)


def unavoidable_hits(engine: Engine, state: WorldState, out: StepOutput) -> np.ndarray:
    """(B,) the step that led to ``state`` put the ego into a static obstacle or into an agent
    whose centre is ahead of the ego's (ego frame x >= 0): what braking cannot avoid. An agent
    behind that runs into the braking ego does not count, nor does leaving the drivable area."""
    from mpa.geometry import boxes_overlap, world_to_ego

    hit = out.collision_static.copy()
    if state.agents.shape[1] and out.collision_agent.any():
        overlap = boxes_overlap(engine.ego_box5(state.ego)[:, None], engine.agent_box5(state.agents))
        ahead = world_to_ego(state.agents[..., :2], state.ego_pose)[..., 0] >= 0.0  # (B, A)
        hit |= out.collision_agent & (overlap & state.agent_valid & ahead).any(1)
    return hit


def candidate_returns(
    engine: Engine,
    forks: WorldState,
    plans: np.ndarray,
    horizon: int,
    gamma: float,
    tail: int = 0,
    observe: Callable[[Engine, int, WorldState, StepOutput], None] | None = None,
    tail_counts: str = TAIL_COUNTS[0],
) -> CandidateReturns:
    """Each world of ``forks`` follows its plan (N, H, 2) for ``horizon`` steps, then brakes on
    the route for ``tail`` steps (0: the paper's T-step return alone); ``tail_counts`` says
    which of the fallback's steps make the plan doomed (``TAIL_COUNTS``). ``observe(engine, k,
    state, out)``, if given, sees each fallback step k it runs and its ``StepOutput`` (diagnostics:
    what the fallback hits)."""
    if not 0 <= int(tail) <= MAX_TAIL:
        raise InputError(f"the braking tail must be 0..{MAX_TAIL} steps, not {tail}")
    check_tail_counts(tail_counts)
    final, rewards = engine.rollout_plans(forks, plans, steps=horizon)  # (T, N, 4)
    state, tail_rewards = final, []
    doomed = np.zeros(len(plans), bool)
    for _ in range(int(tail)):  # a loop over time; the worlds step as one batch
        if state.done.all():  # finished worlds earn nothing more
            tail_rewards.append(np.zeros_like(rewards[0]))
            continue
        state, out = engine.step_plans(state, braking_plans(engine, state))
        tail_rewards.append(out.rewards)
        if tail_counts == "collision_or_off_road":
            doomed |= out.rewards[:, Principle.COLLISION] < 0
        else:
            doomed |= unavoidable_hits(engine, state, out)
        if observe is not None:
            observe(engine, len(tail_rewards) - 1, state, out)
    tail_rewards = np.stack(tail_rewards) if tail_rewards else np.zeros((0, *rewards.shape[1:]))
    returns = np.einsum("t,tkp->kp", gamma ** np.arange(len(rewards)), rewards)
    returns[:, Principle.COLLISION] -= gamma ** len(rewards) * doomed
    return CandidateReturns(final, rewards, tail_rewards, doomed, returns)
