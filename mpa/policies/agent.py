"""Closed-loop adapter: a trained policy as an agent of the engine (``plan_batch``), and as an
observation-level policy for the HUGSIM bridge (``plan(obs, info)``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mpa.errors import InputError
from mpa.policies import features as F
from mpa.policies.models import BasePolicy, load_policy
from mpa.render.cameras import NUSCENES_RIG

ASSETS = Path(__file__).resolve().parents[2] / "assets" / "policies"


class PolicyAgent:
    """Feeds a policy the same features as the dataset: six cameras rendered from the splats
    and ego features from the current state and its own pose history."""

    def __init__(self, policy: BasePolicy):
        self.policy = policy
        self._renderer = None
        self._engine_id = None
        self._history: list[np.ndarray] = []

    @staticmethod
    def from_name(name: str) -> PolicyAgent:
        folder = ASSETS / name
        if not (folder / "config.json").is_file():
            raise InputError(f"no checkpoint for {name!r} in {folder}; train it with `mpa train base {name}`")
        return PolicyAgent(load_policy(folder))

    def _features(self, engine, state) -> tuple[np.ndarray, np.ndarray]:
        ego = state.ego[0]
        if int(state.step[0]) == 0 or self._engine_id != id(engine):
            self._history = []
        self._history.append(ego[:4].copy())
        hist = self._history
        past = np.stack([hist[max(len(hist) - 1 - 2 * k, 0)][:3] for k in range(F.HISTORY, 0, -1)] + [ego[:3]])
        prev = hist[-2] if len(hist) > 1 else hist[-1]
        dt = engine.config.dt
        a = (ego[3] - prev[3]) / dt
        yr = np.angle(np.exp(1j * (ego[2] - prev[2]))) / dt
        feats = F.ego_features(past, ego[3], a, yr, engine.scene.speed_limit, engine.ctx.route, engine.ctx.route_cum)
        if self.policy.uses_images:
            if self._engine_id != id(engine) or self._renderer is None:
                from mpa.render.observer import SceneRenderer

                self._renderer = SceneRenderer(engine.scene)
            outs = self._renderer.render(ego, state.agents[0], state.agent_valid[0], *self.policy.cfg.image_hw)
            images = np.stack([outs[c.name].rgb for c in NUSCENES_RIG])[None]
        else:
            images = np.zeros((1, 6, *self.policy.cfg.image_hw, 3), np.uint8)
        self._engine_id = id(engine)
        return images, feats[None]

    def plan_batch(self, engine, state) -> np.ndarray:
        if state.batch_size != 1:
            raise InputError("PolicyAgent drives one world at a time (its pose history is per episode)")
        images, feats = self._features(engine, state)
        return self.policy.predict(images, feats)
