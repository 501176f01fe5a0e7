"""Our episode record: ``record.json`` (metadata, per-frame metrics) + ``record.safetensors``
(the arrays: one safetensors tensor per field of ``mpa.records.arrays.RecordArrays``, whose
docstring lists their shapes and meaning). Frame t pairs the pose at time t with the plan made
there (as HUGSIM's evaluator scores it).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file, save

from mpa.errors import FormatError
from mpa.geometry import ego_to_world
from mpa.metrics.episode import ScoringEpisode
from mpa.records.arrays import ARRAY_KEYS, STEP_KEYS, RecordArrays
from mpa.storage.atomic import write_bytes, write_text
from mpa.storage.jsonfile import read_json

__all__ = ["ARRAY_KEYS", "RECORD_ARRAYS", "RECORD_JSON", "STEP_KEYS", "EpisodeRecord", "RecordArrays", "hugsim_plan"]

RECORD_JSON = "record.json"
RECORD_ARRAYS = "record.safetensors"


@dataclass
class EpisodeRecord:
    meta: dict
    arrays: RecordArrays
    agent_names: list[str] = field(default_factory=list)
    source: str | None = None  # the arrays file a loaded record came from (named in scoring errors)

    @property
    def num_steps(self) -> int:
        return self.arrays.num_steps

    def save(self, folder: str | Path) -> Path:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        arrays = {k: np.ascontiguousarray(v) for k, v in self.arrays.as_dict().items()}
        write_bytes(folder / RECORD_ARRAYS, save(arrays))
        write_text(folder / RECORD_JSON, json.dumps({**self.meta, "agent_names": self.agent_names}, indent=1))
        return folder

    @staticmethod
    def load(folder: str | Path) -> EpisodeRecord:
        """Read and validate a record folder: every field of record.json of its type, every
        array present, numeric, of its shape (the step count T, the agents A, the candidates K
        and the plan points H agreeing across arrays and with the JSON) and finite where NaN has
        no meaning; a FormatError naming the file and field otherwise."""
        folder = Path(folder)
        jpath, apath = folder / RECORD_JSON, folder / RECORD_ARRAYS
        for p in (jpath, apath):
            if not p.is_file():
                raise FormatError(p, None, "missing file of the episode record")
        meta = _read_meta(jpath)
        try:
            loaded = load_file(str(apath))
        except Exception as exc:
            raise FormatError(apath, None, f"cannot read safetensors ({exc})") from exc
        names = meta.pop("agent_names", [])
        arrays = RecordArrays.from_dict(loaded, apath)
        t, a = arrays.num_steps, arrays.num_agents
        if len(names) != a:
            raise FormatError(jpath, "agent_names", f"{len(names)} names for {a} agents")
        if "steps" in meta and meta["steps"] != t:
            raise FormatError(jpath, "steps", f"{meta['steps']} steps, but {apath.name} holds {t}")
        return EpisodeRecord(meta, arrays, names, source=str(apath))

    # ---------------------------------------------------------------- scoring
    def hugsim_plan(self) -> np.ndarray:
        """(T, H-1, 3) the stored plan as HUGSIM's runner builds it (see :func:`hugsim_plan`)."""
        return hugsim_plan(self.arrays.ego_state, self.arrays.plan)

    def to_scoring(self) -> ScoringEpisode:
        a = self.arrays
        t = self.num_steps
        plan = self.hugsim_plan()
        is_car = np.array([n == "car" for n in self.agent_names], bool)
        return ScoringEpisode(
            timestamps=a.timestamps.astype(float),
            is_key_frame=np.ones(t, bool),
            ego_box=a.ego_box,
            obj_boxes=a.agent_boxes,
            obj_valid=a.agent_valid.astype(bool),
            obj_is_car=np.broadcast_to(is_car, (t, len(is_car))).copy(),
            plan=plan,
            plan_len=np.full(t, plan.shape[1], np.int64),
            plan_dt=np.full(t, float(self.meta.get("plan_dt", 0.5))),
            rc=a.rc,
            ground_xy=a.ground_points[:, :2],
            scene_xyz=a.obstacle_points,
            source=self.source or str(self.meta.get("path", "<record>")),
        )

    def hugsim_frames(self) -> list[dict]:
        """Frames in HUGSIM's data.pkl layout (plain Python floats, lists and strings)."""
        a = self.arrays
        plan = self.hugsim_plan()
        frames = []
        for i in range(self.num_steps):  # export only: builds Python objects per frame
            valid = a.agent_valid[i].astype(bool)
            frames.append(
                {
                    "time_stamp": float(a.timestamps[i]),
                    "is_key_frame": True,
                    "ego_box": a.ego_box[i].tolist(),
                    "obj_boxes": a.agent_boxes[i][valid].tolist(),
                    "obj_names": [n for n, v in zip(self.agent_names, valid) if v],
                    "planned_traj": {
                        "traj": [tuple(p) for p in plan[i].tolist()],
                        "timestep": float(self.meta.get("plan_dt", 0.5)),
                    },
                    "collision": bool(a.collision[i]),
                    "rc": float(a.rc[i]),
                }
            )
        return frames


def hugsim_plan(ego_state: np.ndarray, plan: np.ndarray) -> np.ndarray:
    """(T, H-1, 3) ego-frame plans (T, H, 2) made at the poses ``ego_state[:, :3]`` as HUGSIM's
    runner builds them: world-frame waypoints, each with the heading to the next one (the last
    waypoint only sets a heading)."""
    world = ego_to_world(plan, ego_state[:, :3])
    d = np.diff(world, axis=1)
    yaw = np.arctan2(d[..., 1], d[..., 0])
    return np.concatenate([world[:, :-1], yaw[..., None]], -1)


# ------------------------------------------------------------------- validation
_STR_FIELDS = ("scene", "agent", "termination", "path")
_INT_FIELDS = ("seed", "steps")
_POSITIVE_FIELDS = ("plan_dt", "dt")


def _is_number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _is_finite(v: object) -> bool:
    try:
        return _is_number(v) and math.isfinite(v)
    except OverflowError:  # an integer beyond float range
        return False


def _read_meta(jpath: Path) -> dict:
    meta = read_json(jpath, "episode record", kind=dict)
    for key in _STR_FIELDS:
        if key in meta and not isinstance(meta[key], str):
            raise FormatError(jpath, key, f"expected a string, got {type(meta[key]).__name__}")
    if "scene" in meta:  # a scene id: looked up as a bundled scene (never a path)
        from mpa.storage.names import check_name

        check_name(meta["scene"], "scene id", jpath, "scene")
    for key in _INT_FIELDS:
        if key in meta and (not isinstance(meta[key], int) or isinstance(meta[key], bool) or meta[key] < 0):
            raise FormatError(jpath, key, f"expected a non-negative integer, got {meta[key]!r}")
    for key in _POSITIVE_FIELDS:
        v = meta.get(key, 1.0)
        if not (_is_finite(v) and 0 < v <= 3600):
            raise FormatError(jpath, key, f"expected a positive number of seconds, got {v!r}")
    metrics = meta.get("metrics", {})
    if not isinstance(metrics, dict):
        raise FormatError(jpath, "metrics", f"expected an object, got {type(metrics).__name__}")
    for k, v in metrics.items():
        if not _is_number(v):
            raise FormatError(jpath, f"metrics.{k}", f"expected a number, got {type(v).__name__}")
    selection = meta.get("selection", {})
    if not isinstance(selection, dict):
        raise FormatError(jpath, "selection", f"expected an object, got {type(selection).__name__}")
    for key in ("weights", "agent_weight_scale"):
        v = selection.get(key, [1.0] * 4)
        if not (isinstance(v, list) and len(v) == 4 and all(_is_finite(x) for x in v)):
            raise FormatError(jpath, f"selection.{key}", f"expected 4 finite numbers, got {v!r}")
    names = meta.get("agent_names", [])
    if not isinstance(names, list):
        raise FormatError(jpath, "agent_names", f"expected a list of names, got {type(names).__name__}")
    for i, n in enumerate(names):
        if not isinstance(n, str):
            raise FormatError(jpath, f"agent_names[{i}]", f"expected a string, got {type(n).__name__}")
    return meta
