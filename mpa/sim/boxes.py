"""World boxes in the HUGSIM layout, read from an engine state."""

from __future__ import annotations

import numpy as np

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
