"""The scorer's input: an episode as HUGSIM's evaluator sees it, held as arrays."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpa.errors import FormatError


@dataclass(frozen=True)
class ScoringEpisode:
    """F frames, at most N objects per frame, at most P planned points per frame.

    timestamps: (F,) seconds, strictly increasing.
    is_key_frame: (F,) bool.
    ego_box: (F, 7) = (x, y, z, w, l, h, yaw) in the x-forward, y-left, z-up frame.
    obj_boxes: (F, N, 7) same layout; padded rows have obj_valid False.
    obj_valid: (F, N) bool. obj_is_car: (F, N) bool (only cars count for NC / TTC, as in HUGSIM).
    plan: (F, P, 3) stored planned trajectory (x, y, yaw), world frame, without the current pose.
    plan_len: (F,) number of valid points in ``plan``.
    plan_dt: (F,) spacing of the planned points [s].
    rc: (F,) route completion stored with each frame.
    ground_xy: (G, 2) ground points. scene_xyz: (S, 3) static obstacle points.
    source: where the episode came from, for error messages.
    """

    timestamps: np.ndarray
    is_key_frame: np.ndarray
    ego_box: np.ndarray
    obj_boxes: np.ndarray
    obj_valid: np.ndarray
    obj_is_car: np.ndarray
    plan: np.ndarray
    plan_len: np.ndarray
    plan_dt: np.ndarray
    rc: np.ndarray
    ground_xy: np.ndarray
    scene_xyz: np.ndarray
    source: str = "<memory>"

    def __post_init__(self) -> None:
        for name, dtype in (("is_key_frame", bool), ("obj_valid", bool), ("obj_is_car", bool), ("plan_len", np.int64)):
            object.__setattr__(self, name, np.asarray(getattr(self, name)).astype(dtype))
        for name in ("timestamps", "ego_box", "obj_boxes", "plan", "plan_dt", "rc", "ground_xy", "scene_xyz"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=np.float64))
        f = len(self.timestamps)
        checks = {
            "time_stamp": (self.timestamps, (f,)),
            "is_key_frame": (self.is_key_frame, (f,)),
            "ego_box": (self.ego_box, (f, 7)),
            "planned_traj.timestep": (self.plan_dt, (f,)),
            "rc": (self.rc, (f,)),
            "planned_traj.traj (length)": (self.plan_len, (f,)),
        }
        for name, (arr, shape) in checks.items():
            if np.shape(arr) != shape:
                raise FormatError(self.source, name, f"expected shape {shape}, got {np.shape(arr)}")
        if f == 0:
            raise FormatError(self.source, "frames", "episode has no frames")
        if self.obj_boxes.shape[:2] != self.obj_valid.shape or self.obj_boxes.shape[0] != f:
            raise FormatError(self.source, "obj_boxes", f"inconsistent shape {self.obj_boxes.shape}")
        if self.plan.ndim != 3 or self.plan.shape[0] != f or self.plan.shape[2] != 3:
            raise FormatError(self.source, "planned_traj.traj", f"expected (F, P, 3), got {self.plan.shape}")
        for name, arr in (
            ("time_stamp", self.timestamps),
            ("ego_box", self.ego_box),
            ("rc", self.rc),
            ("planned_traj.timestep", self.plan_dt),
        ):
            if not np.all(np.isfinite(arr)):
                raise FormatError(self.source, name, "holds NaN or inf")
        valid_plan = np.arange(self.plan.shape[1])[None] < self.plan_len[:, None]
        if not np.all(np.isfinite(self.plan[valid_plan])):
            frame = int(np.argwhere(~np.isfinite(self.plan).any(-1) & valid_plan)[0, 0])
            raise FormatError(self.source, f"frames[{frame}].planned_traj.traj", "holds NaN or inf")
        if not np.all(np.isfinite(self.obj_boxes[self.obj_valid])):
            raise FormatError(self.source, "obj_boxes", "holds NaN or inf")
        if np.any(np.diff(self.timestamps) <= 0):
            frame = int(np.argwhere(np.diff(self.timestamps) <= 0)[0, 0]) + 1
            raise FormatError(self.source, f"frames[{frame}].time_stamp", "timestamps must strictly increase")
        if np.any(self.plan_dt <= 0):
            raise FormatError(self.source, "planned_traj.timestep", "must be positive")
        if self.ground_xy.ndim != 2 or self.ground_xy.shape[1] != 2:
            raise FormatError(self.source, "ground points", f"expected (G, 2), got {self.ground_xy.shape}")
        if self.scene_xyz.ndim != 2 or self.scene_xyz.shape[1] != 3:
            raise FormatError(self.source, "scene points", f"expected (S, 3), got {self.scene_xyz.shape}")

    @property
    def num_frames(self) -> int:
        return len(self.timestamps)
