"""Closed-loop episode runner: one agent, one scene, one seed -> an EpisodeRecord."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from mpa.config import SimConfig
from mpa.metrics.hugsim import score_episode
from mpa.records.episode import EpisodeRecord
from mpa.scene.model import Scene
from mpa.sim.engine import Engine
from mpa.sim.state import WorldState


def boxes7(engine: Engine, state: WorldState) -> tuple[np.ndarray, np.ndarray]:
    """Ego (B, 7) and agent (B, A, 7) boxes as [x, y, z, w, l, h, yaw] (HUGSIM layout)."""
    vp = engine.config.vehicle
    e = state.ego
    ego = np.stack(
        [
            e[:, 0],
            e[:, 1],
            np.zeros(len(e)),
            np.full(len(e), vp.width),
            np.full(len(e), vp.length),
            np.full(len(e), vp.height),
            e[:, 2],
        ],
        -1,
    )
    c = engine.ctx.agents
    ag = state.agents
    b, a = ag.shape[:2]
    agents = np.stack(
        [
            ag[..., 0],
            ag[..., 1],
            np.zeros((b, a)),
            np.broadcast_to(c.width, (b, a)),
            np.broadcast_to(c.length, (b, a)),
            np.broadcast_to(c.height, (b, a)),
            ag[..., 2],
        ],
        -1,
    )
    return ego, agents


class EpisodeRecorder:
    """Collects per-step arrays of world 0 of an engine run."""

    def __init__(self, engine: Engine):
        self.engine = engine
        self.rows: dict[str, list] = {
            k: []
            for k in (
                "timestamps",
                "ego_state",
                "ego_box",
                "agent_boxes",
                "agent_valid",
                "plan",
                "control",
                "rewards",
                "collision",
                "rc",
            )
        }
        self.candidates: list[np.ndarray] = []
        self.candidate_q: list[np.ndarray] = []
        self.candidate_q_true: list[np.ndarray] = []
        self.chosen: list[int] = []
        self.termination = "running"

    def add(self, state: WorldState, plan: np.ndarray, out, candidates=None, q=None, q_true=None, chosen=-1) -> None:
        ego_box, agent_boxes = boxes7(self.engine, state)
        r = self.rows
        r["timestamps"].append(float(state.step[0]) * self.engine.config.dt)
        r["ego_state"].append(state.ego[0])
        r["ego_box"].append(ego_box[0])
        r["agent_boxes"].append(agent_boxes[0])
        r["agent_valid"].append(state.agent_valid[0])
        r["plan"].append(plan)
        r["control"].append(out.control[0])
        r["rewards"].append(out.rewards[0])
        r["collision"].append(bool(out.collision[0]))
        r["rc"].append(float(out.rc[0]))
        h = self.engine.config.plan_horizon
        self.candidates.append(np.zeros((0, h, 2)) if candidates is None else candidates)
        self.candidate_q.append(np.zeros((0, 4)) if q is None else q)
        self.candidate_q_true.append(np.zeros((0, 4)) if q_true is None else q_true)
        self.chosen.append(chosen)
        if out.collision_agent[0]:
            self.termination = "collision_agent"
        elif out.collision_static[0]:
            self.termination = "collision_static"
        elif out.off_route[0]:
            self.termination = "off_route"
        elif out.route_complete[0]:
            self.termination = "route_complete"
        elif out.truncated[0]:
            self.termination = "step_limit"

    def finish(self, meta: dict) -> EpisodeRecord:
        eng = self.engine
        a = eng.scene.num_agents
        h = eng.config.plan_horizon
        arrays = {k: np.asarray(v) for k, v in self.rows.items()}
        arrays["agent_boxes"] = arrays["agent_boxes"].reshape(-1, a, 7)
        arrays["agent_valid"] = arrays["agent_valid"].reshape(-1, a).astype(np.uint8)
        arrays["collision"] = arrays["collision"].astype(np.uint8)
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
        arrays.update(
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
        rec.arrays["frame_metrics"] = fm
        rec.meta["metrics"] = score.as_dict()
        return rec


def run_episode(
    scene: Scene,
    agent,
    seed: int = 0,
    config: SimConfig = SimConfig(),
    agent_name: str = "agent",
    progress: Callable[[int], None] | None = None,
) -> EpisodeRecord:
    engine = Engine(scene, config)
    state = engine.reset(1, seed=seed)
    rec = EpisodeRecorder(engine)
    while not state.done[0]:
        plan = agent.plan_batch(engine, state)
        new_state, out = engine.step_plans(state, plan)
        rec.add(state, plan[0], out)
        state = new_state
        if progress is not None:
            progress(1)
    return rec.finish({"scene": scene.id, "agent": agent_name, "seed": seed, "steps": len(rec.chosen)})
