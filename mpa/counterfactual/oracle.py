"""Oracle Q: the simulator's own T-step discounted per-principle returns of candidate plans,
rolled out from forked copies of the current world state (batched)."""

from __future__ import annotations

import numpy as np

from mpa.sim.engine import Engine
from mpa.sim.state import WorldState


def oracle_q(
    engine: Engine, state: WorldState, plans: np.ndarray, horizon: int = 5, gamma: float = 0.9, world: int = 0
) -> np.ndarray:
    """(K, 4) discounted sums of the four principle rewards for each plan (K, H, 2), each
    executed open loop for ``horizon`` steps from world ``world`` of ``state``."""
    forks = state.fork(world, len(plans))
    _, rewards = engine.rollout_plans(forks, plans, steps=horizon)  # (T, K, 4)
    discount = gamma ** np.arange(horizon)
    return np.einsum("t,tkp->kp", discount, rewards)


def rank(q: np.ndarray, weights: np.ndarray, enabled: np.ndarray | None = None) -> np.ndarray:
    """Weighted totals (K,) of per-principle values; disabled principles count zero."""
    w = np.asarray(weights, float) * (np.ones(q.shape[-1]) if enabled is None else np.asarray(enabled, float))
    return q @ w
