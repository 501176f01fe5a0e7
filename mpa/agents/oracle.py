"""The privileged reference planner (an upper bound for the tables): the base policy's plan
augmented into the 21 behaviours, each scored by the simulator itself (T-step discounted
per-principle returns from forked world states), argmax of the weighted sum."""

from __future__ import annotations

import zlib

import numpy as np

from mpa.sim.rewards import PrincipleWeights


class OracleSelector:
    """Agent name ``oracle:BASE``. The same decision interface as the MPA agent."""

    def __init__(self, base_agent, horizon: int = 5, gamma: float = 0.9, seed: int = 0):
        self.base, self.horizon, self.gamma, self.seed = base_agent, horizon, gamma, seed
        self.enabled = np.ones(4, bool)

    def decide(self, engine, state, weights=None, enabled=None):
        from mpa.counterfactual.augment import augment
        from mpa.counterfactual.oracle import oracle_q, rank
        from mpa.method.agent import Decision

        base = self.base.plan_batch(engine, state)[0]
        rng = np.random.default_rng([self.seed, int(state.step[0]), zlib.crc32(engine.scene.id.encode())])
        cands = augment(base, rng=rng).plans
        q = oracle_q(engine, state, cands, self.horizon, self.gamma)
        w = PrincipleWeights().as_array() if weights is None else np.asarray(weights, float)
        totals = rank(q, w, np.ones(4, bool) if enabled is None else enabled)
        return Decision(base, cands, q, totals, int(np.argmax(totals)))

    def plan_batch(self, engine, state) -> np.ndarray:
        return self.decide(engine, state).plan[None]
