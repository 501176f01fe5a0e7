"""Closed-loop episode runner: one agent, one scene, one seed -> an EpisodeRecord."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from mpa.agents.base import Agent
from mpa.config import SimConfig
from mpa.counterfactual.oracle import OracleAgent, rank
from mpa.errors import InputError
from mpa.metrics.hugsim import score_episode
from mpa.records.episode import STEP_KEYS, EpisodeRecord, RecordArrays
from mpa.scene.model import Scene
from mpa.sim.boxes import boxes7
from mpa.sim.engine import Engine
from mpa.sim.rewards import PrincipleWeights
from mpa.sim.state import WorldState


class EpisodeRecorder:
    """Collects per-step arrays of world 0 of an engine run."""

    def __init__(self, engine: Engine):
        self.engine = engine
        self.rows: dict[str, list] = {k: [] for k in STEP_KEYS}
        self.candidates: list[np.ndarray] = []
        self.candidate_q: list[np.ndarray] = []
        self.candidate_q_true: list[np.ndarray] = []
        self.chosen: list[int] = []
        self.termination = "running"

    def add(
        self,
        state: WorldState,
        plan: np.ndarray,
        out,
        candidates=None,
        q=None,
        q_true=None,
        chosen=-1,
        world=0,
        boxes=None,
    ) -> None:
        """One step of world ``world`` of a batch: its pre-step ``state``, the executed plan, the
        step's output; ``boxes``: ``boxes7`` of ``state`` when the caller has them."""
        ego_box, agent_boxes = boxes7(self.engine, state) if boxes is None else boxes
        r, i = self.rows, world
        r["timestamps"].append(float(state.step[i]) * self.engine.config.dt)
        r["ego_state"].append(state.ego[i])
        r["ego_box"].append(ego_box[i])
        r["agent_boxes"].append(agent_boxes[i])
        r["agent_valid"].append(state.agent_valid[i])
        r["plan"].append(plan)
        r["control"].append(out.control[i])
        r["rewards"].append(out.rewards[i])
        r["collision"].append(bool(out.collision[i]))
        r["rc"].append(float(out.rc[i]))
        h = self.engine.config.plan_horizon
        self.candidates.append(np.zeros((0, h, 2)) if candidates is None else candidates)
        self.candidate_q.append(np.zeros((0, 4)) if q is None else q)
        self.candidate_q_true.append(np.zeros((0, 4)) if q_true is None else q_true)
        self.chosen.append(chosen)
        if out.collision_agent[i]:
            self.termination = "collision_agent"
        elif out.collision_static[i]:
            self.termination = "collision_static"
        elif out.off_route[i]:
            self.termination = "off_route"
        elif out.route_complete[i]:
            self.termination = "route_complete"
        elif out.truncated[i]:
            self.termination = "step_limit"

    def finish(self, meta: dict) -> EpisodeRecord:
        eng = self.engine
        a = eng.scene.num_agents
        h = eng.config.plan_horizon
        rows = {k: np.asarray(v) for k, v in self.rows.items()}
        rows["agent_boxes"] = rows["agent_boxes"].reshape(-1, a, 7)
        rows["agent_valid"] = rows["agent_valid"].reshape(-1, a).astype(np.uint8)
        rows["collision"] = rows["collision"].astype(np.uint8)
        k = max((len(c) for c in self.candidates), default=0)
        t = len(self.candidates)
        cand = np.zeros((t, k, h, 2))
        q = np.zeros((t, k, 4))
        qt = np.full((t, k, 4), np.nan)
        for i in range(t):  # ragged candidate lists -> padded arrays, once per episode
            n = len(self.candidates[i])
            cand[i, :n], q[i, :n] = self.candidates[i], self.candidate_q[i]
            if len(self.candidate_q_true[i]):
                qt[i, :n] = self.candidate_q_true[i]
        arrays = RecordArrays(
            **rows,
            candidates=cand,
            candidate_q=q,
            candidate_q_true=qt,
            chosen=np.asarray(self.chosen, np.int64),
            ground_points=np.asarray(eng.scene.ground_points, float),
            obstacle_points=np.asarray(eng.scene.obstacle_points, float),
            frame_metrics=np.zeros((t, 5)),
        )
        rec = EpisodeRecord(
            {**meta, "termination": self.termination, "plan_dt": eng.config.plan_dt, "dt": eng.config.dt},
            arrays,
            list(eng.ctx.agents.names),
        )
        score = score_episode(rec.to_scoring())
        fm = np.zeros((t, 5))
        fm[score.frame_index, :4] = score.frame_metrics
        fm[score.frame_index, 4] = score.frame_score
        rec.arrays = rec.arrays.replace(frame_metrics=fm)
        rec.meta["metrics"] = score.as_dict()
        return rec


@dataclass(frozen=True)
class SelectionConfig:
    """How the executed plan is chosen each step.

    mode "base": the agent's plan is executed. mode "oracle": the agent's plan is augmented
    into the 21 counterfactual behaviours, each scored by the simulator's T-step discounted
    per-principle returns from forked states, and the argmax of the weighted total is executed.
    ``candidates`` computes and records the scored candidates in "base" mode too (the viewer)."""

    mode: str = "base"
    weights: tuple[float, float, float, float] = field(default_factory=PrincipleWeights.default_tuple)
    enabled: tuple[bool, bool, bool, bool] = (True, True, True, True)
    horizon: int = 5
    gamma: float = 0.9
    candidates: bool = False

    def __post_init__(self) -> None:
        if self.mode not in ("base", "oracle"):
            raise InputError(f"selection mode must be 'base' or 'oracle', got {self.mode!r}")
        if len(self.weights) != 4 or len(self.enabled) != 4 or not all(np.isfinite(self.weights)):
            raise InputError("selection needs 4 finite weights and 4 enabled flags (route, dist, collision, speed)")
        if self.horizon < 1 or not (0.0 < self.gamma <= 1.0):
            raise InputError("selection horizon must be >= 1 and gamma in (0, 1]")


@dataclass
class StepView:
    """What one driven step showed: the pre-step state, the base plan, the scored candidates
    (K, H, 2) with their Q (K, 4: learned for an MPA agent, else the oracle's) and weighted totals,
    the chosen index (-1: base plan)."""

    state: WorldState
    base_plan: np.ndarray
    candidates: np.ndarray
    q: np.ndarray
    totals: np.ndarray
    chosen: int
    executed: np.ndarray
    out: object
    q_true: np.ndarray | None = None  # the simulator's Q of the candidates, when computed


class EpisodeDriver:
    """Steps one episode: agent decision -> engine -> record. ``mpa sim run``, the evaluation
    and the viewer all drive episodes through this class. With ``selection.mode == "oracle"``
    or ``selection.candidates`` the agent is wrapped in the oracle (``mpa.counterfactual.oracle``), the
    same one as the ``oracle:BASE`` agent."""

    def __init__(
        self,
        scene: Scene,
        agent: Agent,
        seed: int = 0,
        config: SimConfig = SimConfig(),
        selection: SelectionConfig = SelectionConfig(),
        agent_name: str = "agent",
    ):
        self.engine = Engine(scene, config)
        self.seed, self.selection, self.agent_name = seed, selection, agent_name
        self.driven = agent  # the agent as given (``agent`` may wrap it in the oracle)
        if not isinstance(agent, Agent):
            raise InputError(f"{type(agent).__name__} does not implement the agent protocol (mpa.agents.base.Agent)")
        if (selection.mode == "oracle" or selection.candidates) and not isinstance(agent, OracleAgent):
            agent = OracleAgent(
                agent, selection.horizon, selection.gamma, seed=seed, execute=selection.mode == "oracle"
            )
        self.agent = agent
        self.state = self.engine.reset(1, seed=seed)
        self.agent.reset(self.engine, self.state)
        self.recorder = EpisodeRecorder(self.engine)
        self.last: StepView | None = None

    @property
    def done(self) -> bool:
        return bool(self.state.done[0])

    def score(self, q: np.ndarray, weights=None, enabled=None) -> np.ndarray:
        """Weighted totals of per-principle values; an agent's own disabled principles (the
        MPA ablations) stay disabled and its own weight multipliers apply."""
        return rank(q, self.effective_weights(weights, enabled))

    def effective_weights(self, weights=None, enabled=None) -> np.ndarray:
        """(4,) the weights ``score`` applies: the selection's (or the given) weights times the
        agent's multipliers, zero where the caller or the agent switches a principle off."""
        on = np.asarray(self.selection.enabled if enabled is None else enabled, bool) & self.agent.enabled
        w = np.asarray(self.selection.weights if weights is None else weights, float)
        return w * self.agent_weight_scale * on

    @property
    def agent_weight_scale(self) -> np.ndarray:
        """(4,) the agent's own multipliers of the selection weights (an MPA agent's; else ones)."""
        return np.broadcast_to(np.asarray(self.agent.weight_scale, float), 4)

    def step(self) -> StepView:
        if self.done:
            raise InputError("episode is over")
        sel = self.selection
        d = self.agent.act(self.engine, self.state, weights=sel.weights, enabled=sel.enabled)
        chosen = int(d.chosen[0])
        executed = d.plan[0]
        q_true = np.zeros((0, 4)) if d.q_true is None else d.q_true[0]
        pre = self.state
        self.state, out = self.engine.step_plans(self.state, executed[None])
        self.recorder.add(pre, executed, out, candidates=d.candidates[0], q=d.q[0], q_true=q_true, chosen=chosen)
        self.last = StepView(pre, d.base_plan[0], d.candidates[0], d.q[0], d.totals[0], chosen, executed, out, q_true)
        return self.last

    def finish(self) -> EpisodeRecord:
        return self.recorder.finish(
            episode_meta(
                self.engine, self.agent_name, self.seed, self.recorder, self.selection, self.agent_weight_scale
            )
        )


def episode_meta(engine, agent_name: str, seed: int, recorder: EpisodeRecorder, selection, weight_scale) -> dict:
    """The record's meta of an episode (before its termination and metrics)."""
    return {
        "scene": engine.scene.id,
        "agent": agent_name,
        "seed": seed,
        "steps": len(recorder.chosen),
        "selection": {
            "mode": selection.mode,
            "weights": list(selection.weights),
            "enabled": list(selection.enabled),
            "horizon": selection.horizon,
            "gamma": selection.gamma,
            # an MPA agent's own multipliers of these weights (its default drops progress)
            "agent_weight_scale": np.broadcast_to(np.asarray(weight_scale, float), 4).tolist(),
        },
    }


def run_episode(
    scene: Scene,
    agent,
    seed: int = 0,
    config: SimConfig = SimConfig(),
    agent_name: str = "agent",
    progress: Callable[[int], None] | None = None,
    selection: SelectionConfig = SelectionConfig(),
) -> EpisodeRecord:
    driver = EpisodeDriver(scene, agent, seed, config, selection, agent_name)
    while not driver.done:
        driver.step()
        if progress is not None:
            progress(1)
    return driver.finish()
