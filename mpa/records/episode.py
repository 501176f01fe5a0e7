"""Our episode record: ``record.json`` (metadata, per-frame metrics) + ``record.safetensors``.

Arrays (T = steps taken, A agents, K candidates, H plan points):
  timestamps (T,), ego_state (T, 5) pose before the step, ego_box (T, 7),
  agent_boxes (T, A, 7), agent_valid (T, A), plan (T, H, 2) executed ego-frame plan,
  control (T, 2), rewards (T, 4), collision (T,), rc (T,) route completion after the step,
  candidates (T, K, H, 2), candidate_q (T, K, 4), candidate_q_true (T, K, 4), chosen (T,),
  ground_points (G, 3), obstacle_points (S, 3), frame_metrics (T, 5) nc dac ttc com score.
Frame t pairs the pose at time t with the plan made there (as HUGSIM's evaluator scores it).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file, save

from mpa.errors import FormatError
from mpa.geometry import ego_to_world
from mpa.metrics.episode import ScoringEpisode
from mpa.records.atomic import write_bytes, write_text

RECORD_JSON = "record.json"
RECORD_ARRAYS = "record.safetensors"
STEP_KEYS = (
    "timestamps",
    "ego_state",
    "ego_box",
    "agent_boxes",
    "agent_valid",
    "plan",
    "control",
    "rewards",
    "collision",
    "rc",
)
ARRAY_KEYS = (
    *STEP_KEYS,
    "candidates",
    "candidate_q",
    "candidate_q_true",
    "chosen",
    "ground_points",
    "obstacle_points",
    "frame_metrics",
)


@dataclass
class EpisodeRecord:
    meta: dict
    arrays: dict[str, np.ndarray]
    agent_names: list[str] = field(default_factory=list)

    @property
    def num_steps(self) -> int:
        return len(self.arrays["timestamps"])

    def save(self, folder: str | Path) -> Path:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        arrays = {k: np.ascontiguousarray(v) for k, v in self.arrays.items()}
        write_bytes(folder / RECORD_ARRAYS, save(arrays))
        write_text(folder / RECORD_JSON, json.dumps({**self.meta, "agent_names": self.agent_names}, indent=1))
        return folder

    @staticmethod
    def load(folder: str | Path) -> EpisodeRecord:
        folder = Path(folder)
        jpath, apath = folder / RECORD_JSON, folder / RECORD_ARRAYS
        for p in (jpath, apath):
            if not p.is_file():
                raise FormatError(p, None, "missing file of the episode record")
        try:
            meta = json.loads(jpath.read_text())
        except json.JSONDecodeError as exc:
            raise FormatError(jpath, None, f"invalid JSON ({exc})") from exc
        try:
            arrays = load_file(str(apath))
        except Exception as exc:
            raise FormatError(apath, None, f"cannot read safetensors ({exc})") from exc
        for k in ARRAY_KEYS:
            if k not in arrays:
                raise FormatError(apath, k, "missing")
        names = meta.pop("agent_names", [])
        if len(names) != arrays["agent_boxes"].shape[1]:
            raise FormatError(jpath, "agent_names", f"{len(names)} names for {arrays['agent_boxes'].shape[1]} agents")
        return EpisodeRecord(meta, arrays, names)

    # ---------------------------------------------------------------- scoring
    def hugsim_plan(self) -> np.ndarray:
        """(T, H-1, 3) the stored plan as HUGSIM's runner builds it: world-frame waypoints,
        each with the heading to the next one (the last waypoint only sets a heading)."""
        pose = self.arrays["ego_state"][:, :3]
        world = ego_to_world(self.arrays["plan"], pose)
        d = np.diff(world, axis=1)
        yaw = np.arctan2(d[..., 1], d[..., 0])
        return np.concatenate([world[:, :-1], yaw[..., None]], -1)

    def to_scoring(self) -> ScoringEpisode:
        a = self.arrays
        t = self.num_steps
        plan = self.hugsim_plan()
        is_car = np.array([n == "car" for n in self.agent_names], bool)
        return ScoringEpisode(
            timestamps=a["timestamps"].astype(float),
            is_key_frame=np.ones(t, bool),
            ego_box=a["ego_box"],
            obj_boxes=a["agent_boxes"],
            obj_valid=a["agent_valid"].astype(bool),
            obj_is_car=np.broadcast_to(is_car, (t, len(is_car))).copy(),
            plan=plan,
            plan_len=np.full(t, plan.shape[1], np.int64),
            plan_dt=np.full(t, float(self.meta.get("plan_dt", 0.5))),
            rc=a["rc"],
            ground_xy=a["ground_points"][:, :2],
            scene_xyz=a["obstacle_points"],
            source=str(self.meta.get("path", "<record>")),
        )

    def hugsim_frames(self) -> list[dict]:
        """Frames in HUGSIM's data.pkl layout (plain Python floats, lists and strings)."""
        a = self.arrays
        plan = self.hugsim_plan()
        frames = []
        for i in range(self.num_steps):  # export only: builds Python objects per frame
            valid = a["agent_valid"][i].astype(bool)
            frames.append(
                {
                    "time_stamp": float(a["timestamps"][i]),
                    "is_key_frame": True,
                    "ego_box": a["ego_box"][i].tolist(),
                    "obj_boxes": a["agent_boxes"][i][valid].tolist(),
                    "obj_names": [n for n, v in zip(self.agent_names, valid) if v],
                    "planned_traj": {
                        "traj": [tuple(p) for p in plan[i].tolist()],
                        "timestep": float(self.meta.get("plan_dt", 0.5)),
                    },
                    "collision": bool(a["collision"][i]),
                    "rc": float(a["rc"][i]),
                }
            )
        return frames
