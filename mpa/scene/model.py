"""In-memory scene model.

Frames: world x east, y north, z up; yaw counter-clockwise from +x. Logs are sampled at
``dt`` (0.25 s): rows (x, y, yaw, v).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

CONTROLLERS = ("log", "constant_velocity", "idm", "pedestrian", "attacker", "log_idm")
AGENT_KINDS = ("car", "truck", "bus", "cyclist", "pedestrian")


@dataclass(frozen=True)
class Lane:
    """A lane centreline (P, 2) with its width, successors and speed limit."""

    id: str
    centerline: np.ndarray
    width: float = 3.5
    successors: tuple[str, ...] = ()
    speed_limit: float = 13.9


@dataclass(frozen=True)
class AgentSpec:
    """One agent: its class, box size and the controller that drives it.

    controller params by controller:
      log: none (replays the agent's log rows).
      constant_velocity: none (starts from the log's first row).
      idm: lanes (list of lane ids forming its path), v0, time_headway, min_gap, a_max, b_comf.
      pedestrian: path ([[x, y], ...]), speed, start_time.
      attacker: v_max, attack_until (s; afterwards it drives off).
      log_idm: replays its first ``log_steps`` log rows, then IDM along ``lanes`` (imported
        recordings that end before the episode does).
    """

    id: str
    kind: str
    length: float
    width: float
    height: float
    controller: str
    params: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Scene:
    """A benchmark scene.

    route: (R, 2) dense reference route. ego_log: (T, 4). agent_log: (A, T, 4) with
    agent_log_valid (A, T). ground_points: (G, 3), obstacle_points: (S, 3).
    drivable_area: polygons, each (K, 2).
    """

    id: str
    lanes: tuple[Lane, ...]
    drivable_area: tuple[np.ndarray, ...]
    route: np.ndarray
    ego_log: np.ndarray
    agents: tuple[AgentSpec, ...]
    agent_log: np.ndarray
    agent_log_valid: np.ndarray
    ground_points: np.ndarray
    obstacle_points: np.ndarray
    dt: float = 0.25
    speed_limit: float = 13.9
    town: str = "handmade"
    split: str = "demo"
    description: str = ""
    splats: object = None  # GaussianCloud of the static world, when the scene has one
    meta: dict = field(default_factory=dict)  # layout, seed, safety-critical kind, ...

    @property
    def num_agents(self) -> int:
        return len(self.agents)

    def lane(self, lane_id: str) -> Lane:
        for lane in self.lanes:
            if lane.id == lane_id:
                return lane
        raise KeyError(lane_id)

    def lane_path(self, lane_ids: list[str] | tuple[str, ...]) -> np.ndarray:
        """Concatenated centrelines of consecutive lanes (duplicate joints dropped)."""
        parts = []
        for i, lid in enumerate(lane_ids):
            pts = self.lane(lid).centerline
            if parts and np.allclose(parts[-1][-1], pts[0]):
                pts = pts[1:]
            parts.append(pts)
            if i + 1 < len(lane_ids) and lane_ids[i + 1] not in self.lane(lid).successors:
                raise ValueError(f"lane {lane_ids[i + 1]!r} does not succeed {lid!r}")
        return np.concatenate(parts, 0)
