"""Batched episodes: several episodes of one scene (seeds, and agents) as the B worlds of one
engine, each agent deciding for its own worlds in one batched call.

A world's record is the record of the same episode run alone (``run_episode``), byte for byte:
the engine's worlds are independent, every agent draws each world's randomness from that
world's episode seed, and per-world neural work runs one world at a time (``mpa.agents.base``);
``tests/test_batch.py`` checks it for every kind of agent. A world that finishes leaves the
batch (its agent is told with ``keep_worlds``), so the batch shrinks as episodes end and no
decision is computed for a finished world.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mpa.agents.base import Agent
from mpa.config import SimConfig
from mpa.episodes.runner import EpisodeRecorder, SelectionConfig, episode_meta
from mpa.errors import InputError
from mpa.records.episode import EpisodeRecord
from mpa.scene.model import Scene
from mpa.sim.boxes import boxes7
from mpa.sim.engine import Engine


@dataclass(frozen=True)
class WorldGroup:
    """The worlds one agent drives in a batch: the agent's name, the agent, one episode per seed."""

    name: str
    agent: Agent
    seeds: tuple[int, ...]


def run_batch(
    scene: Scene,
    groups: list[WorldGroup],
    config: SimConfig = SimConfig(),
    progress: Callable[[int], None] | None = None,
) -> list[EpisodeRecord]:
    """The records of every (group, seed) episode, in group order then seed order.
    ``progress(n)`` after each step with the number of world-steps it advanced."""
    slots = [(g, int(s)) for g in groups for s in g.seeds]
    if not slots:
        raise InputError("a batch needs at least one episode")
    for g in groups:
        if not isinstance(g.agent, Agent):
            raise InputError(f"{type(g.agent).__name__} does not implement the agent protocol (mpa.agents.base.Agent)")
    if len({id(g.agent) for g in groups}) != len(groups):
        raise InputError("each group of a batch needs its own agent (an agent keeps per-world episode state)")
    selection = SelectionConfig()
    engine = Engine(scene, config)
    state = engine.reset_worlds([s for _, s in slots])
    owner = np.array([gi for gi, g in enumerate(groups) for _ in g.seeds])  # group of each slot
    for gi, g in enumerate(groups):
        g.agent.reset(engine, state.take(np.flatnonzero(owner == gi)), seeds=list(g.seeds))
    recorders = [EpisodeRecorder(engine) for _ in slots]
    alive = np.arange(len(slots))  # the slot of each world of ``state``
    h = config.plan_horizon
    while len(alive):
        plans = np.empty((len(alive), h, 2))
        decided = [None] * len(alive)
        for gi, g in enumerate(groups):
            rows = np.flatnonzero(owner[alive] == gi)
            if len(rows):
                d = g.agent.act(engine, state.take(rows), weights=selection.weights, enabled=selection.enabled)
                plans[rows] = d.plan
                for j, r in enumerate(rows):
                    decided[r] = (d, j)
        pre = state
        state, out = engine.step_plans(state, plans)
        boxes = boxes7(engine, pre)
        for r, slot in enumerate(alive):
            d, j = decided[r]
            q_true = np.zeros((0, 4)) if d.q_true is None else d.q_true[j]
            recorders[slot].add(
                pre, plans[r], out, d.candidates[j], d.q[j], q_true, int(d.chosen[j]), world=r, boxes=boxes
            )
        if progress is not None:
            progress(len(alive))
        if state.done.any():  # finished worlds leave the batch
            keep = ~state.done
            for gi, g in enumerate(groups):
                rows = np.flatnonzero(owner[alive] == gi)
                if len(rows):
                    g.agent.keep_worlds(np.flatnonzero(keep[rows]))
            state, alive = state.take(np.flatnonzero(keep)), alive[keep]
    records = []
    for (g, seed), rec in zip(slots, recorders):
        scale = g.agent.weight_scale
        records.append(rec.finish(episode_meta(engine, g.name, seed, rec, selection, scale)))
    return records
