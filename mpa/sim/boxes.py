"""World boxes in the HUGSIM layout, read from an engine state."""

from __future__ import annotations

import numpy as np

from mpa.geometry import hugsim_boxes
from mpa.sim.engine import Engine
from mpa.sim.state import WorldState


def boxes7(engine: Engine, state: WorldState) -> tuple[np.ndarray, np.ndarray]:
    """Ego (B, 7) and agent (B, A, 7) boxes in HUGSIM's layout (``mpa.geometry.Box``)."""
    vp = engine.config.vehicle
    e = state.ego
    ego = hugsim_boxes(e[:, 0], e[:, 1], 0.0, vp.width, vp.length, vp.height, e[:, 2])
    c = engine.ctx.agents
    ag = state.agents
    agents = hugsim_boxes(ag[..., 0], ag[..., 1], 0.0, c.width, c.length, c.height, ag[..., 2])
    return ego, agents
