"""The privileged oracle: candidate plans scored by the simulator itself (``oracle_q``: the
T-step discounted per-principle returns, rolled out batched from forked copies of the current
world state) and the oracle agent that selects by them (``OracleAgent``).

One oracle serves three uses, with the same candidates from the same random stream:

- the agent ``oracle:BASE`` (the tables' privileged reference): the base policy's plan
  augmented into the 21 counterfactual behaviours, argmax of the weighted simulator values;
- ``mpa sim run --select oracle`` (and the viewer's Execute = oracle): the same, wrapped around
  any agent; an agent that selects (MPA) keeps its own candidates, which the simulator re-ranks;
- ``--candidates`` (the viewer): the same candidates and values, recorded and shown, while the
  wrapped agent's own plan is driven (``execute=False``).

The augmentation noise of step t in scene S with seed s is drawn from
``default_rng([s, t, crc32(S)])``: stable across processes and independent of the caller."""

from __future__ import annotations

import zlib

import numpy as np

from mpa.agents.base import Agent, Decision, episode_seeds
from mpa.counterfactual.augment import augment
from mpa.counterfactual.returns import TAIL_COUNTS, candidate_returns, check_tail_counts
from mpa.sim.engine import Engine
from mpa.sim.rewards import PrincipleWeights
from mpa.sim.state import WorldState


def oracle_q(
    engine: Engine,
    state: WorldState,
    plans: np.ndarray,
    horizon: int = 5,
    gamma: float = 0.9,
    world: int = 0,
    tail: int = 0,
) -> np.ndarray:
    """(K, 4) discounted sums of the four principle rewards for each plan (K, H, 2), each
    executed open loop for ``horizon`` steps from world ``world`` of ``state`` (then braking on
    the route for ``tail`` steps: ``mpa.counterfactual.returns``)."""
    return candidate_returns(engine, state.fork(world, len(plans)), plans, horizon, gamma, tail).returns


def rank(q: np.ndarray, weights: np.ndarray, enabled: np.ndarray | None = None) -> np.ndarray:
    """Weighted totals (K,) of per-principle values; disabled principles count zero."""
    w = np.asarray(weights, float) * (np.ones(q.shape[-1]) if enabled is None else np.asarray(enabled, float))
    return q @ w


class OracleAgent(Agent):
    selects = True

    def __init__(
        self,
        inner: Agent,
        horizon: int = 5,
        gamma: float = 0.9,
        seed: int = 0,
        execute: bool = True,
        tail: int = 0,
        tail_counts: str = TAIL_COUNTS[0],
    ):
        """``tail``: braking-tail steps after the ``horizon`` plan steps; ``tail_counts``: what
        makes the braking fallback count as doomed (both: ``mpa.counterfactual.returns``)."""
        self.inner, self.horizon, self.gamma, self.seed, self.execute = inner, horizon, gamma, seed, execute
        self.tail, self.tail_counts = tail, check_tail_counts(tail_counts)
        self._seeds: np.ndarray | None = None  # the worlds' episode seeds, set by reset (None: ``seed``)

    @property
    def enabled(self) -> np.ndarray:
        return self.inner.enabled

    @property
    def weight_scale(self) -> np.ndarray:
        return self.inner.weight_scale

    def reset(self, engine, state, history=None, seeds=None) -> None:
        self.inner.reset(engine, state, history, seeds)
        self._seeds = episode_seeds(seeds, self.seed, state.batch_size)

    def keep_worlds(self, index: np.ndarray) -> None:
        self.inner.keep_worlds(index)
        self._seeds = self._seeds[np.asarray(index)]

    def rng(self, engine, state, world: int = 0) -> np.random.Generator:
        """The augmentation stream of this step in one world (see the module doc)."""
        seed = self._seeds[world] if self._seeds is not None else self.seed
        return np.random.default_rng([int(seed), int(state.step[world]), zlib.crc32(engine.scene.id.encode())])

    def act(self, engine, state, weights=None, enabled=None) -> Decision:
        """The B worlds' candidates are rolled out as one batch of forks."""
        b = state.batch_size
        d = self.inner.act(engine, state, weights, enabled)
        own = d.num_candidates > 0  # a selecting agent's own candidates (MPA, or an oracle)
        cands = (
            d.candidates
            if own
            else np.stack([augment(d.plan[i], rng=self.rng(engine, state, i)).plans for i in range(b)])
        )
        k = cands.shape[1]
        forks = state.take(np.repeat(np.arange(b), k))
        plans = cands.reshape(b * k, *cands.shape[2:])
        q_true = candidate_returns(
            engine, forks, plans, self.horizon, self.gamma, self.tail, tail_counts=self.tail_counts
        ).returns.reshape(b, k, 4)
        w = PrincipleWeights().as_array() if weights is None else np.asarray(weights, float)
        on = np.ones(4, bool) if enabled is None else np.asarray(enabled, bool)
        totals = np.stack([rank(q_true[i], w * self.weight_scale, on & self.enabled) for i in range(b)])
        if own and not self.execute:  # the agent's own ranking and choice, the simulator's values beside them
            return Decision(d.plan, d.base_plan, d.candidates, d.q, d.totals, d.chosen, q_true)
        rows = np.arange(b)
        chosen = np.argmax(totals, 1).astype(np.int64) if self.execute else np.full(b, -1, np.int64)
        q = d.q if own else q_true
        plan = cands[rows, chosen] if self.execute else d.plan
        return Decision(plan, d.base_plan, cands, q, totals, chosen, q_true)
