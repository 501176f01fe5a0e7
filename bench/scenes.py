"""Benchmark scene: the straight demo road with 20 agents (IDM both ways, parked, walkers)."""

from __future__ import annotations

import numpy as np

from mpa.scene.builders import CAR, PED, drive_log, straight_lead_car
from mpa.scene.model import AgentSpec, Scene


def busy_straight(n_agents: int = 20, steps: int = 200) -> Scene:
    base = straight_lead_car(steps)
    east, west = base.lanes
    agents, logs = [], []
    for i in range(n_agents):
        kind = i % 4
        if kind in (0, 1):  # IDM cars, alternating lanes
            lane = east if kind == 0 else west
            s0 = 30.0 + 25.0 * (i // 4)
            agents.append(AgentSpec(f"car{i}", "car", *CAR, "idm", {"lanes": [lane.id], "v0": 7.0 + i % 3}))
            logs.append(drive_log(lane.centerline, np.full(len(lane.centerline), 7.0), steps, s0=s0))
        elif kind == 2:  # parked on the kerb side
            row = np.array([20.0 + 12.0 * i, -5.2, 0.0, 0.0])
            agents.append(AgentSpec(f"parked{i}", "car", *CAR, "constant_velocity", {}))
            logs.append(np.tile(row, (steps, 1)))
        else:
            path = np.array([[10.0 * i, 5.0], [10.0 * i + 80.0, 5.0]])
            agents.append(
                AgentSpec(f"walker{i}", "pedestrian", *PED, "pedestrian", {"path": path.tolist(), "speed": 1.3})
            )
            logs.append(drive_log(path, np.full(2, 1.3), steps))
    return Scene(
        id="bench_busy_straight",
        lanes=base.lanes,
        drivable_area=base.drivable_area,
        route=base.route,
        ego_log=base.ego_log,
        agents=tuple(agents),
        agent_log=np.stack(logs),
        agent_log_valid=np.ones((n_agents, steps), bool),
        ground_points=base.ground_points,
        obstacle_points=base.obstacle_points,
    )
