"""Batched world state: frozen dataclasses of arrays with a leading batch dimension B."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class WorldState:
    """B worlds of one scene.

    ego: (B, 5) (x, y, yaw, v, steer). agents: (B, A, 4) (x, y, yaw, v).
    agent_s: (B, A) arc length along each agent's path. agent_valid: (B, A) bool.
    idm_v0, idm_headway: (B, A) per-world traffic parameters (seeded jitter).
    step: (B,) int. progress: (B,) arc length along the route. rc: (B,) best route completion.
    done: (B,) bool. last_control: (B, 2) (acceleration, steering rate).
    """

    ego: np.ndarray
    agents: np.ndarray
    agent_s: np.ndarray
    agent_valid: np.ndarray
    idm_v0: np.ndarray
    idm_headway: np.ndarray
    step: np.ndarray
    progress: np.ndarray
    rc: np.ndarray
    done: np.ndarray
    last_control: np.ndarray

    @property
    def batch_size(self) -> int:
        return self.ego.shape[0]

    @property
    def ego_pose(self) -> np.ndarray:
        return self.ego[:, :3]

    def replace(self, **changes) -> WorldState:
        return dataclasses.replace(self, **changes)

    def take(self, index) -> WorldState:
        """Select / repeat worlds: ``state.take([0, 0, 0])`` forks world 0 three times."""
        index = np.asarray(index)
        return WorldState(**{f.name: np.array(getattr(self, f.name)[index]) for f in dataclasses.fields(self)})

    def fork(self, world: int, copies: int) -> WorldState:
        return self.take(np.full(copies, world))

    @staticmethod
    def concat(states: list[WorldState]) -> WorldState:
        return WorldState(
            **{f.name: np.concatenate([getattr(s, f.name) for s in states]) for f in dataclasses.fields(WorldState)}
        )


@dataclass(frozen=True)
class StepOutput:
    """What one engine step produced, per world.

    rewards: (B, 4) principle rewards indexed by Principle. collision_agent,
    collision_static, off_road, off_route, route_complete, terminated, truncated: (B,) bool.
    rc: (B,) route completion at the new pose. control: (B, 2) applied control.
    """

    rewards: np.ndarray
    collision_agent: np.ndarray
    collision_static: np.ndarray
    off_road: np.ndarray
    off_route: np.ndarray
    route_complete: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    rc: np.ndarray
    control: np.ndarray

    @property
    def collision(self) -> np.ndarray:
        return self.collision_agent | self.collision_static
