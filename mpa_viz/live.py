"""Live mode: the viewer steps the same EpisodeDriver as ``mpa sim run``."""

from __future__ import annotations

import threading

import numpy as np

from mpa.agents import make_agent
from mpa.config import SimConfig
from mpa.records.episode import EpisodeRecord
from mpa.scene.model import Scene
from mpa.sim.runner import EpisodeDriver, SelectionConfig, boxes7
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

    @property
    def learned(self) -> bool:
        """The agent selects with a learned Q (MPA): the oracle's Q is shown beside it."""
        return hasattr(self.driver.agent, "decide")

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
            for f in self.frames:  # re-rank what was shown (and the disagreement list)
                f.totals = d.score(f.q)
                if f.q_true is not None:
                    f.oracle_totals = d.score(f.q_true)

    def step(self) -> Frame:
        with self.lock:
            view = self.driver.step()
            eng = self.driver.engine
            ego_box, agent_boxes = boxes7(eng, view.state)
            pose = view.state.ego[0, :3]
            trail = np.concatenate([np.array([fr.ego_box[:2] for fr in self.frames]).reshape(-1, 2), ego_box[:, :2]])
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

    def running_metrics(self) -> dict[str, float]:
        if not self.driver.recorder.chosen:
            return {}
        return dict(self.partial_record().meta["metrics"])

    def record(self) -> EpisodeRecord:
        with self.lock:
            return self.driver.finish()
