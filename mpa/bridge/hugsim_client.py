"""Both directions of the HUGSIM bridge.

``serve_hugsim``: our agent as a HUGSIM AD client (HUGSIM's simulator writes observations,
we answer with plans). ``ExternalHugsimPolicy``: our simulator drives an external HUGSIM AD
client process through the same pipes.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from mpa.bridge.pipes import (
    DEFAULT_MAX_MESSAGE_BYTES,
    DONE,
    PeerClosed,
    PipeTimeout,
    ego_plan_to_hugsim,
    hugsim_plan_to_ego,
    make_pipes,
    receive,
    send,
)
from mpa.errors import InputError
from mpa.sim.tracker import validate_plans

log = logging.getLogger("mpa.bridge")
INFO_KEYS = ("ego_pos", "ego_rot", "ego_velo", "timestamp", "obj_boxes")


class InfoCruisePolicy:
    """A policy that needs only HUGSIM's ``info``: keeps its heading and follows the nearest
    box ahead with IDM (the fallback agent of the bridge until learned policies exist)."""

    name = "info-cruise"

    def __init__(self, v_des: float = 8.0, horizon: int = 6, dt: float = 0.5):
        self.v_des, self.horizon, self.dt = v_des, horizon, dt

    def plan(self, obs, info: dict) -> np.ndarray:
        from mpa.sim.agents import idm_accel

        for k in INFO_KEYS:
            if k not in info:
                raise InputError(f"HUGSIM info is missing key {k!r}")
        try:
            v = float(np.asarray(info["ego_velo"], float).reshape(-1)[0])
            ego = np.asarray(info.get("ego_box", [*info["ego_pos"][:2], 0, 1.6, 3.0, 1.5, info["ego_rot"][2]]), float)
            boxes = np.asarray(info["obj_boxes"], float).reshape(-1, 7)
            if ego.shape != (7,):
                raise ValueError(f"ego_box has shape {ego.shape}, expected (7,)")
        except (TypeError, ValueError, IndexError) as exc:
            raise InputError(
                f"HUGSIM info: ego_velo, ego_box / ego_pos, ego_rot and obj_boxes must be numeric ({exc})"
            ) from exc
        if not (np.isfinite(v) and np.all(np.isfinite(ego)) and np.all(np.isfinite(boxes))):
            raise InputError("HUGSIM info: ego_velo, ego_box or obj_boxes holds NaN or inf")
        gap = 1e6
        for b in boxes:
            dx, dy = b[0] - ego[0], b[1] - ego[1]
            c, s = np.cos(ego[6]), np.sin(ego[6])
            lon, lat = c * dx + s * dy, -s * dx + c * dy
            if lon > 0 and abs(lat) < 1.8:
                gap = min(gap, lon - 0.5 * (b[4] + ego[4]))
        xs, vk = [], v
        x = 0.0
        for _ in range(self.horizon):
            a = float(np.clip(idm_accel(vk, self.v_des, max(gap - x, 0.1), 0.0, 1.5, 3.0, 1.5, 2.0), -4.0, 1.5))
            v_next = max(vk + a * self.dt, 0.0)
            x += 0.5 * (vk + v_next) * self.dt
            vk = v_next
            xs.append(x)
        return np.stack([np.asarray(xs), np.zeros(self.horizon)], -1)


def serve_hugsim(
    policy,
    output: str | Path,
    timeout: float = 60.0,
    max_messages: int | None = None,
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
) -> int:
    """Answer HUGSIM's simulator until it sends 'Done'. Returns the number of plans sent.

    The pipes are created (0600) or verified before the first read (``make_pipes``) and again
    at every open; one message may hold at most ``max_message_bytes``."""
    obs_pipe, plan_pipe = make_pipes(output)
    sent = 0
    while max_messages is None or sent < max_messages:
        message = receive(obs_pipe, timeout, max_message_bytes)
        if isinstance(message, str) and message == DONE:
            log.info("HUGSIM sent Done after %d plans", sent)
            return sent
        if not (isinstance(message, tuple) and len(message) == 2 and isinstance(message[1], dict)):
            raise PeerClosed(f"{obs_pipe}: expected (obs, info), got {type(message).__name__}")
        obs, info = message
        plan = validate_plans(policy.plan(obs, info))[0]
        send(plan_pipe, ego_plan_to_hugsim(plan), timeout, max_message_bytes)
        sent += 1
    return sent


class ExternalHugsimPolicy:
    """Our simulator's side: send (obs, info) in HUGSIM's format to an external AD client and
    use its plan. Works with ``ClosedLoopEnv`` observations and info."""

    def __init__(self, output: str | Path, timeout: float = 30.0, max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES):
        self.obs_pipe, self.plan_pipe = make_pipes(output)
        self.timeout = timeout
        self.max_message_bytes = max_message_bytes

    def plan(self, obs, info: dict) -> np.ndarray:
        send(self.obs_pipe, (obs, info), self.timeout, self.max_message_bytes)
        reply = receive(self.plan_pipe, self.timeout, self.max_message_bytes)
        if reply is None:
            raise PeerClosed(f"{self.plan_pipe}: the AD client reported a crash (None plan)")
        try:
            plan = hugsim_plan_to_ego(np.asarray(reply, float))
        except (TypeError, ValueError) as exc:
            raise PeerClosed(f"{self.plan_pipe}: plan is not a numeric (N, 2) array ({exc})") from exc
        return validate_plans(plan)[0]

    def close(self) -> None:
        try:
            send(self.obs_pipe, DONE, self.timeout)
        except (PipeTimeout, PeerClosed):
            log.warning("the AD client did not take 'Done'")


__all__ = ["ExternalHugsimPolicy", "InfoCruisePolicy", "PipeTimeout", "serve_hugsim"]
