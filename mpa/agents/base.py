"""The agent protocol: what the episode runner, the counterfactual beam search and the viewer
call, and what every driver implements (route follower, base policies, baselines, MPA, oracle).

An agent is reset at the start of an episode (``reset``) and then asked for a batched decision
over the B worlds of a state (``act``). Its per-episode state (a policy's pose history per
world, the renderer bound to the scene, each world's episode seed) is set by ``reset`` and
nowhere else: no agent guesses an episode change from the state or the engine's identity. When
some worlds of a batch finish, the runner drops them from the state and tells the agent which
worlds stay (``keep_worlds``), so world b of the next ``act`` is the world b of the kept list.

A batch of B worlds gives every world the numbers it gets alone, bit for bit (the batched-episode
tests check records): randomness is drawn per world from its own episode seed, and neural work
that is per world (a policy's or Q model's scene encoding, the small MLPs on one world's
features) runs one world at a time, because BLAS picks another kernel for one row than for
many and the last bits then differ; work over candidates (the adapter's denoising chains, Q of
the candidates) is batched across worlds. The decision is typed (:class:`Decision`): the
plan to drive and, for agents that select among candidates, the candidates, their per-principle
values and the chosen index, so the runner never probes an agent for abilities."""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np

from mpa.errors import InputError

NO_CANDIDATE = -1  # ``Decision.chosen`` of an agent that drives its plan without candidates


@dataclass(frozen=True)
class Decision:
    """One step's decision in B worlds (H plan points, K candidates, 4 principles).

    plan        (B, H, 2)     the plan the agent drives (ego frame, 0.5 s apart)
    base_plan   (B, H, 2)     the base policy's own plan (``plan`` for agents that do not select)
    candidates  (B, K, H, 2)  the plans it chose among (K = 0: none)
    q           (B, K, 4)     their per-principle values (learned for MPA, the simulator's for the oracle)
    totals      (B, K)        the weighted totals it ranked them by
    chosen      (B,)          index of the driven candidate (NO_CANDIDATE when K = 0)
    q_true      (B, K, 4)     the simulator's values of the candidates, when computed (else None)
    """

    plan: np.ndarray
    base_plan: np.ndarray
    candidates: np.ndarray
    q: np.ndarray
    totals: np.ndarray
    chosen: np.ndarray
    q_true: np.ndarray | None = None

    def __post_init__(self) -> None:
        b, h = self.plan.shape[:2]
        k = self.candidates.shape[1] if self.candidates.ndim == 4 else -1
        if (
            self.plan.shape != (b, h, 2)
            or self.base_plan.shape != (b, h, 2)
            or self.candidates.shape != (b, k, h, 2)
            or self.q.shape != (b, k, 4)
            or self.totals.shape != (b, k)
            or self.chosen.shape != (b,)
            or (self.q_true is not None and self.q_true.shape != (b, k, 4))
        ):
            raise InputError(
                "inconsistent Decision shapes: "
                f"plan {self.plan.shape}, base_plan {self.base_plan.shape}, candidates {self.candidates.shape}, "
                f"q {self.q.shape}, totals {self.totals.shape}, chosen {self.chosen.shape}"
            )

    @property
    def batch_size(self) -> int:
        return len(self.plan)

    @property
    def num_candidates(self) -> int:
        return self.candidates.shape[1]

    @staticmethod
    def of_plans(plans: np.ndarray) -> Decision:
        """The decision of an agent that drives its plans (B, H, 2) without candidates."""
        plans = np.asarray(plans, float)
        b, h = plans.shape[:2]
        return Decision(
            plans,
            plans,
            np.zeros((b, 0, h, 2)),
            np.zeros((b, 0, 4)),
            np.zeros((b, 0)),
            np.full(b, NO_CANDIDATE, np.int64),
        )

    @staticmethod
    def of_candidates(base_plan, candidates, q, totals, chosen, q_true=None) -> Decision:
        """A selecting agent's decision in one world: base plan (H, 2), candidates (K, H, 2),
        values (K, 4), totals (K,), the chosen index; batched to B = 1."""
        candidates = np.asarray(candidates, float)
        return Decision(
            candidates[chosen][None],
            np.asarray(base_plan, float)[None],
            candidates[None],
            np.asarray(q, float)[None],
            np.asarray(totals, float)[None],
            np.array([int(chosen)], np.int64),
            None if q_true is None else np.asarray(q_true, float)[None],
        )

    def with_choice(self, totals: np.ndarray, chosen: np.ndarray, q_true: np.ndarray | None = None) -> Decision:
        """The same candidates ranked by other totals (B, K), driving ``chosen`` (B,)."""
        chosen = np.asarray(chosen, np.int64)
        plan = self.candidates[np.arange(self.batch_size), chosen]
        return Decision(plan, self.base_plan, self.candidates, self.q, totals, chosen, q_true)


def episode_seeds(seeds, own_seed: int, batch_size: int) -> np.ndarray:
    """(B,) the worlds' episode seeds given to ``reset`` (``own_seed`` in every world when None)."""
    if seeds is None:
        return np.full(batch_size, int(own_seed), np.int64)
    seeds = np.asarray(seeds, np.int64).reshape(-1)
    if len(seeds) != batch_size:
        raise InputError(f"reset with {len(seeds)} seeds for {batch_size} worlds")
    return seeds


class Agent(abc.ABC):
    """A driver of the engine's worlds.

    ``reset(engine, state, history, seeds)`` starts an episode in every world of ``state`` (or
    plans from a state that is not this episode's, such as a counterfactual beam: ``history``
    then gives the ego's past poses [x, y, yaw, v] before ``state``, oldest first, for a state of
    one world). ``seeds`` (B,) are the worlds' episode seeds, which seed an agent's own
    randomness (None: the seed the agent was made with, for every world). ``act(engine, state, weights, enabled)``
    decides for every world of ``state``; ``weights`` / ``enabled`` (4,) are the caller's
    principle weights and switches, which a selecting agent multiplies with / restricts by its
    own (``weight_scale``, ``enabled``)."""

    #: the agent selects among candidates with values of its own (the runner then scores those
    #: candidates with the simulator only when asked, and never re-ranks them for the agent)
    selects: bool = False

    def reset(self, engine, state, history: list[np.ndarray] | None = None, seeds=None) -> None:  # noqa: B027
        """Start an episode in ``engine`` at ``state`` (stateless agents need nothing)."""

    def keep_worlds(self, index: np.ndarray) -> None:  # noqa: B027
        """Only the worlds ``index`` (into the last state's worlds) go on (the rest finished)."""

    @abc.abstractmethod
    def act(self, engine, state, weights=None, enabled=None) -> Decision:
        """The decision for every world of ``state``."""

    def plan_batch(self, engine, state) -> np.ndarray:
        """(B, H, 2) the plans ``act`` drives (for callers that need only the plans)."""
        return self.act(engine, state).plan

    @property
    def enabled(self) -> np.ndarray:
        """(4,) the principles the agent's own selection uses."""
        return np.ones(4, bool)

    @property
    def weight_scale(self) -> np.ndarray:
        """(4,) the agent's own multipliers of the caller's principle weights."""
        return np.ones(4)
