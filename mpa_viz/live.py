"""Live mode: the viewer steps the same EpisodeDriver as ``mpa sim run``."""

from __future__ import annotations

import threading

import numpy as np

from mpa.config import SimConfig
from mpa.episodes.runner import EpisodeDriver, SelectionConfig
from mpa.metrics.hugsim import plan_comfort
from mpa.metrics.running import RunningScore
from mpa.records.episode import EpisodeRecord, hugsim_plan
from mpa.registry import make_agent
from mpa.scene.model import Scene
from mpa.sim.boxes import boxes7
from mpa_viz.frames import Frame, world_plan


class LiveSession:
    """An episode being driven step by step, with the principle weights the user sets."""

    def __init__(
        self, scene: Scene, agent: str = "route-follower", seed: int = 0, mode: str = "base", max_steps: int = 200
    ):
        self.scene, self.agent_name, self.seed, self.mode, self.max_steps = scene, agent, seed, mode, max_steps
        from mpa.sim.rewards import PrincipleWeights

        self.weights = PrincipleWeights().as_array()
        self.enabled = np.ones(4, bool)
        self.lock = threading.RLock()
        self.reset()

    def reset(self) -> None:
        with self.lock:
            sel = SelectionConfig(
                mode=self.mode,
                weights=tuple(self.weights),
                enabled=tuple(bool(e) for e in self.enabled),
                candidates=True,
            )
            self.driver = EpisodeDriver(
                self.scene,
                make_agent(self.agent_name, seed=self.seed),
                self.seed,
                SimConfig(max_steps=self.max_steps),
                sel,
                self.agent_name,
            )
            self.frames: list[Frame] = []
            scene = self.driver.engine.scene
            # the episode's HUGSIM scores, one frame per step (what ``mpa score`` gives the record so far)
            self.scorer = RunningScore(np.asarray(scene.ground_points, float)[:, :2], scene.obstacle_points)
            self._trail = np.zeros((max(self.max_steps, 1) + 1, 2))  # past ego positions, filled step by step

    @property
    def learned(self) -> bool:
        """The agent selects with a learned Q (MPA): the oracle's Q is shown beside it."""
        return self.driver.driven.selects

    @property
    def principles_off(self) -> dict[str, str]:
        """Principle -> why its slider and switch do nothing for this agent (its own multiplier
        is 0, or the agent is an ablation without it)."""
        from mpa.sim.rewards import PRINCIPLE_NAMES

        scale, on = self.driver.agent_weight_scale, np.asarray(self.driver.agent.enabled, bool)
        out = {}
        for i, name in enumerate(PRINCIPLE_NAMES):
            if not on[i]:
                out[name] = f"{self.agent_name} is an ablation without {name}"
            elif scale[i] == 0:
                out[name] = f"{self.agent_name} multiplies the {name} weight by 0"
        return out

    @property
    def weight_note(self) -> str:
        """The agent's own multipliers of the sliders' weights, in words ("" when it has none):
        the default MPA selection drops progress, so its route slider does nothing."""
        scale = self.driver.agent_weight_scale
        if np.allclose(scale, 1.0):
            return ""
        from mpa.sim.rewards import PRINCIPLE_NAMES

        parts = [f"{n} x{float(v):g}" for n, v in zip(PRINCIPLE_NAMES, scale) if not np.isclose(v, 1.0)]
        return f"{self.agent_name} multiplies the weights: {', '.join(parts)}"

    def disagreements(self) -> list[int]:
        return [i for i, f in enumerate(self.frames) if f.disagrees]

    @property
    def done(self) -> bool:
        return self.driver.done

    def set_weights(self, weights, enabled) -> None:
        """New weights / principle switches: re-rank the current candidates and use them from
        the next step on."""
        with self.lock:
            self.weights = np.asarray(weights, float)
            self.enabled = np.asarray(enabled, bool)
            d = self.driver
            d.selection = SelectionConfig(
                mode=d.selection.mode,
                weights=tuple(self.weights),
                enabled=tuple(bool(e) for e in self.enabled),
                horizon=d.selection.horizon,
                gamma=d.selection.gamma,
                candidates=True,
            )
            weights = d.effective_weights()
            for f in self.frames:  # re-rank what was shown (and the disagreement list)
                f.weights = weights
                f.totals = d.score(f.q)
                if f.q_true is not None:
                    f.oracle_totals = d.score(f.q_true)

    def step(self) -> Frame:
        with self.lock:
            view = self.driver.step()
            eng = self.driver.engine
            ego_box, agent_boxes = boxes7(eng, view.state)
            pose = view.state.ego[0, :3]
            n = len(self.frames)
            if n >= len(self._trail):
                self._trail = np.concatenate([self._trail, np.zeros_like(self._trail)])
            self._trail[n] = ego_box[0, :2]
            trail = self._trail[: n + 1]  # a view: later steps write only past its end
            self._score_last_step()
            frame = Frame(
                step=int(view.state.step[0]),
                time=float(view.state.step[0] * eng.config.dt),
                ego_box=ego_box[0],
                agent_boxes=agent_boxes[0],
                agent_valid=view.state.agent_valid[0].copy(),
                agent_names=list(eng.ctx.agents.names),
                base_world=world_plan(view.base_plan, pose),
                candidates_world=world_plan(view.candidates, pose),
                q=view.q,
                totals=view.totals,
                chosen=view.chosen,
                trail=trail,
                metrics=self.running_metrics(),
                weights=self.driver.effective_weights(),
                comfortable=plan_comfort(view.candidates, eng.config.plan_dt).all(-1),
            )
            if self.learned and view.q_true is not None and len(view.q_true):
                frame.q_true = view.q_true
                frame.oracle_totals = self.driver.score(view.q_true)
            self.frames.append(frame)
            return frame

    def partial_record(self) -> EpisodeRecord:
        """The episode so far as a record (scored), without ending it."""
        rec = self.driver.recorder
        saved = (rec.termination,)
        out = rec.finish(
            {"scene": self.scene.id, "agent": self.agent_name, "seed": self.seed, "steps": len(rec.chosen)}
        )
        rec.termination = saved[0]
        return out

    def _score_last_step(self) -> None:
        """Feed the step just recorded to the running scorer, as ``EpisodeRecord.to_scoring``
        reads it (the stored plan turned into HUGSIM's world-frame plan the same way)."""
        rec = self.driver.recorder
        r = rec.rows
        plan = hugsim_plan(np.asarray(r["ego_state"][-1])[None], np.asarray(r["plan"][-1])[None])[0]
        names = list(self.driver.engine.ctx.agents.names)
        self.scorer.add(
            r["timestamps"][-1],
            r["ego_box"][-1],
            r["agent_boxes"][-1],
            np.asarray(r["agent_valid"][-1]).astype(bool),
            np.array([nm == "car" for nm in names], bool),
            plan,
            len(plan),
            float(self.driver.engine.config.plan_dt),
            r["rc"][-1],
        )

    def running_metrics(self) -> dict[str, float]:
        """HUGSIM's six numbers of the steps so far: equal to ``mpa score`` of the record of
        these steps ({} before the first step). Scored incrementally: a step costs the same
        at step 10 and step 1000."""
        return self.scorer.result()

    def record(self) -> EpisodeRecord:
        with self.lock:
            return self.driver.finish()
