"""gymnasium environment over the batched engine (B = 1), with HUGSIM's info keys."""

from __future__ import annotations

import enum

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from mpa.config import SimConfig
from mpa.errors import InputError
from mpa.geometry import polyline_project, world_to_ego
from mpa.scene.model import Scene
from mpa.sim.boxes import boxes7
from mpa.sim.engine import Engine
from mpa.sim.observers import GroundTruthObserver


class Command(enum.IntEnum):
    """Route command, nuScenes / UniAD convention."""

    TURN_RIGHT = 0
    TURN_LEFT = 1
    KEEP_FORWARD = 2


class ClosedLoopEnv(gym.Env):
    """reset() -> (obs, info); step(action) -> (obs, reward, terminated, truncated, info).

    action_mode "plan": the action is an ego-frame plan (H, 2) that the iLQR tracker turns
    into a control (the plan-level step); "control": {"acc", "steer_rate"} as in HUGSIM.
    The scalar reward is the weighted sum of the principle rewards; ``info["rewards"]``
    holds each principle.
    """

    metadata = {"render_modes": []}

    def __init__(
        self, scene: Scene, config: SimConfig = SimConfig(), observer=None, action_mode: str = "plan", weights=None
    ):
        if action_mode not in ("plan", "control"):
            raise InputError(f"action_mode must be 'plan' or 'control', got {action_mode!r}")
        self.engine = Engine(scene, config)
        self.observer = observer or GroundTruthObserver()
        self.action_mode = action_mode
        from mpa.sim.rewards import PrincipleWeights as W

        self.weights = (weights or W()).as_array()
        vp = config.vehicle
        if action_mode == "plan":
            self.action_space = spaces.Box(-200.0, 200.0, (config.plan_horizon, 2), np.float64)
        else:
            self.action_space = spaces.Dict(
                {
                    "acc": spaces.Box(vp.min_accel, vp.max_accel, (), np.float64),
                    "steer_rate": spaces.Box(-vp.max_steer_rate, vp.max_steer_rate, (), np.float64),
                }
            )
        self.observation_space = self.observer.space(self.engine)
        self.state = None
        self._last = None

    def command(self) -> int:
        eng, ego = self.engine, self.state.ego[0]
        s, _, _ = polyline_project(ego[None, :2], eng.ctx.route, eng.ctx.route_cum)
        pt, _ = eng.route_point(s + 20.0)
        lat = world_to_ego(pt[None], ego[None, :3])[0, 0, 1]
        return int(Command.TURN_LEFT if lat > 2.0 else Command.TURN_RIGHT if lat < -2.0 else Command.KEEP_FORWARD)

    def _info(self, out=None) -> dict:
        st, eng = self.state, self.engine
        ego = st.ego[0]
        ego_box, agent_boxes = boxes7(eng, st)
        valid = st.agent_valid[0]
        info = {
            "ego_pos": [float(ego[0]), float(ego[1]), 0.0],
            "ego_rot": [0.0, 0.0, float(ego[2])],
            "ego_velo": float(ego[3]),
            "ego_steer": float(ego[4]),
            "accelerate": float(st.last_control[0, 0]),
            "steer_rate": float(st.last_control[0, 1]),
            "timestamp": float(st.step[0] * eng.config.dt),
            "command": self.command(),
            "ego_box": ego_box[0].tolist(),
            "obj_boxes": agent_boxes[0][valid].tolist(),
            "obj_names": [n for n, v in zip(eng.ctx.agents.names, valid) if v],
            "rc": float(st.rc[0]),
            "collision": bool(out.collision[0]) if out is not None else False,
        }
        if out is not None:
            info["rewards"] = out.rewards[0].copy()
            info["termination"] = {
                "collision_agent": bool(out.collision_agent[0]),
                "collision_static": bool(out.collision_static[0]),
                "off_route": bool(out.off_route[0]),
                "route_complete": bool(out.route_complete[0]),
            }
        return info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.state = self.engine.reset(1, seed=0 if seed is None else int(seed))
        return self.observer.observe(self.engine, self.state), self._info()

    def step(self, action):
        if self.state is None:
            raise InputError("call reset() before step()")
        if self.state.done[0]:
            raise InputError("episode is over; call reset()")
        if self.action_mode == "plan":
            self.state, out = self.engine.step_plans(self.state, np.asarray(action, float)[None])
        else:
            if not isinstance(action, dict) or not {"acc", "steer_rate"} <= set(action):
                raise InputError("control actions are dicts with 'acc' and 'steer_rate'")
            ctrl = np.array([[float(action["acc"]), float(action["steer_rate"])]])
            self.state, out = self.engine.step(self.state, ctrl)
        reward = float(out.rewards[0] @ self.weights)
        return (
            self.observer.observe(self.engine, self.state),
            reward,
            bool(out.terminated[0]),
            bool(out.truncated[0]),
            self._info(out),
        )
