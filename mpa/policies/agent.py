"""Closed-loop adapter: a trained policy as an agent of the engine (the agent protocol of
``mpa.agents.base``), and as an observation-level policy for the HUGSIM bridge (``plan(obs, info)``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mpa.agents.base import Agent, Decision
from mpa.errors import InputError
from mpa.policies import features as F
from mpa.policies.models import BasePolicy, load_policy
from mpa.render.cameras import NUSCENES_RIG


def policy_assets() -> Path:
    """The shipped base-policy and baseline checkpoints (``assets/policies``)."""
    from mpa.resources import assets_dir

    return assets_dir("policies")


class PolicyAgent(Agent):
    """Feeds a policy the same features as the dataset: six cameras rendered from the splats
    and ego features from the current state and its own pose history. The histories (one per
    world) are the agent's episode state: ``reset`` starts them (empty, or the given past poses),
    every ``act`` appends each world's current pose. A policy with randomness of its own (the
    diffusion planner) gets one copy per world seeded by that world's episode seed."""

    def __init__(self, policy: BasePolicy):
        self.policy = policy
        self._engine = None
        self._renderer = None
        self._histories: list[list[np.ndarray]] = []
        self._policies: list[BasePolicy] = []

    @staticmethod
    def from_name(name: str, assets: Path | None = None) -> PolicyAgent:
        folder = (assets or policy_assets()) / name
        if not (folder / "config.json").is_file():
            raise InputError(f"no checkpoint for {name!r} in {folder}; train it with `mpa train base {name}`")
        return PolicyAgent(load_policy(folder))

    def reset(self, engine, state, history: list[np.ndarray] | None = None, seeds=None) -> None:
        if self._renderer is not None and self._renderer.scene is not engine.scene:
            self._renderer = None  # rendered from the splats of another scene
        b = state.batch_size
        if history and b != 1:
            raise InputError("PolicyAgent: a past pose history is given for a state of one world")
        self._engine = engine
        self._histories = [[np.asarray(p, float)[:4].copy() for p in history or ()] for _ in range(b)]
        # no seeds: the policy as made (its own seed and call count, as one episode after another)
        self._policies = [self.policy] * b if seeds is None else [self.policy.for_seed(int(s)) for s in seeds]

    def keep_worlds(self, index: np.ndarray) -> None:
        self._histories = [self._histories[i] for i in np.asarray(index)]
        self._policies = [self._policies[i] for i in np.asarray(index)]

    def observe(self, engine, state, images: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(B, 6, h, w, 3) camera images and (B, F) ego features of the worlds of ``state``;
        appends each world's pose to its history. The cameras are rendered when the policy uses
        them or ``images`` asks for them (an MPA agent's Q model sees them even for an ego-only
        base)."""
        if engine is not self._engine:
            raise InputError("PolicyAgent: reset(engine, state) before act() on this engine")
        if state.batch_size != len(self._histories):
            raise InputError(
                f"PolicyAgent: reset with {len(self._histories)} worlds, asked to act in {state.batch_size}"
            )
        dt = engine.config.dt
        feats = []
        for b, hist in enumerate(self._histories):  # a few vector ops per world
            hist.append(state.ego[b, :4].copy())
            feats.append(F.history_features(hist, dt, engine.scene.speed_limit, engine.ctx.route, engine.ctx.route_cum))
        h, w = self.policy.cfg.image_hw
        if self.policy.uses_images or images:
            if self._renderer is None:
                from mpa.render.observer import SceneRenderer

                self._renderer = SceneRenderer(engine.scene)
            rgb = self._renderer.render_worlds(state, h, w)
        else:
            rgb = np.zeros((state.batch_size, 6, h, w, 3), np.uint8)
        return rgb, np.stack(feats)

    def act(self, engine, state, weights=None, enabled=None) -> Decision:
        images, feats = self.observe(engine, state)
        if all(p is self.policy for p in self._policies):  # one policy for all worlds
            return Decision.of_plans(self.policy.predict_worlds(images, feats))
        # a seeded copy per world: each predicts its own world
        plans = [p.predict(images[b : b + 1], feats[b : b + 1]) for b, p in enumerate(self._policies)]
        return Decision.of_plans(np.concatenate(plans))


class HugsimObsPolicy:
    """A trained policy on HUGSIM's (obs, info): the six ``obs['rgb']`` images resized to the
    policy's resolution, ego features from ``info`` and a pose history kept across calls.

    HUGSIM gives a route *command*, not the route: the route landmarks are synthesised from it
    (straight ahead, or a 15 m-radius arc to the commanded side) - an approximation of what the
    policy saw in training, stated here rather than hidden."""

    def __init__(self, policy: BasePolicy, speed_limit: float = 13.9):
        self.policy, self.speed_limit = policy, speed_limit
        self._history: list[np.ndarray] = []
        self._last_time = None

    def _route(self, pose: np.ndarray, command: int) -> tuple[np.ndarray, np.ndarray]:
        from mpa.geometry import cumulative_length, ego_to_world

        s = np.linspace(-20.0, 60.0, 81)
        if command == 2:
            local = np.c_[s, np.zeros_like(s)]
        else:
            sign = 1.0 if command == 1 else -1.0
            r = 15.0
            ang = np.clip(s / r, -np.pi / 2, np.pi / 2)
            local = np.c_[np.where(s < 0, s, r * np.sin(ang)), np.where(s < 0, 0.0, sign * r * (1 - np.cos(ang)))]
        route = ego_to_world(local[None], pose[None])[0]
        return route, cumulative_length(route)

    def plan(self, obs: dict, info: dict) -> np.ndarray:
        import cv2

        for key in ("ego_pos", "ego_rot", "ego_velo", "timestamp", "command"):
            if key not in info:
                raise InputError(f"HUGSIM info is missing key {key!r}")
        t = float(info["timestamp"])
        if self._last_time is None or t <= self._last_time:
            self._history = []
        self._last_time = t
        pose = np.array([info["ego_pos"][0], info["ego_pos"][1], info["ego_rot"][2]], float)
        v = float(info["ego_velo"])
        self._history.append(np.r_[pose, v])
        hist = self._history
        past = np.stack([hist[max(len(hist) - 1 - 2 * k, 0)][:3] for k in range(F.HISTORY, 0, -1)] + [pose])
        prev = hist[-2] if len(hist) > 1 else hist[-1]
        yr = np.angle(np.exp(1j * (pose[2] - prev[2]))) / 0.25
        route, cum = self._route(pose, int(info["command"]))
        feats = F.ego_features(past, v, float(info.get("accelerate", 0.0)), yr, self.speed_limit, route, cum)[None]
        h, w = self.policy.cfg.image_hw
        if self.policy.uses_images:
            rgb = obs.get("rgb") if isinstance(obs, dict) else None
            if not isinstance(rgb, dict):
                raise InputError("HUGSIM obs needs an 'rgb' dict of camera images")
            missing = [c.name for c in NUSCENES_RIG if c.name not in rgb]
            if missing:
                raise InputError(f"HUGSIM obs['rgb'] is missing cameras {missing}")
            imgs = []
            for c in NUSCENES_RIG:
                im = np.asarray(rgb[c.name])
                if im.ndim != 3 or im.shape[2] != 3:
                    raise InputError(f"obs['rgb'][{c.name!r}] must be (H, W, 3), got {im.shape}")
                imgs.append(cv2.resize(im.astype(np.uint8), (w, h), interpolation=cv2.INTER_AREA))
            images = np.stack(imgs)[None]
        else:
            images = np.zeros((1, 6, h, w, 3), np.uint8)
        return self.policy.predict(images, feats)[0]
