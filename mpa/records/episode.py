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
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file, save

from mpa.errors import FormatError
from mpa.geometry import ego_to_world
from mpa.metrics.episode import ScoringEpisode
from mpa.storage.atomic import write_bytes, write_text
from mpa.storage.jsonfile import read_json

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
    source: str | None = None  # the arrays file a loaded record came from (named in scoring errors)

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
            arrays = load_file(str(apath))
        except Exception as exc:
            raise FormatError(apath, None, f"cannot read safetensors ({exc})") from exc
        names = meta.pop("agent_names", [])
        _check_arrays(arrays, apath)
        t, a = arrays["agent_boxes"].shape[:2]
        if len(names) != a:
            raise FormatError(jpath, "agent_names", f"{len(names)} names for {a} agents")
        if "steps" in meta and meta["steps"] != t:
            raise FormatError(jpath, "steps", f"{meta['steps']} steps, but {apath.name} holds {t}")
        return EpisodeRecord(meta, arrays, names, source=str(apath))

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
            source=self.source or str(self.meta.get("path", "<record>")),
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


# ------------------------------------------------------------------- validation
_STR_FIELDS = ("scene", "agent", "termination", "path")
_INT_FIELDS = ("seed", "steps")
_POSITIVE_FIELDS = ("plan_dt", "dt")
# array -> (shape over T steps, A agents, K candidates, H plan points, N points; ints are fixed),
#          whether NaN is meaningful (a missing value), whether every value is 0 or 1
_ARRAYS = {
    "timestamps": (("T",), False, False),
    "ego_state": (("T", 5), False, False),
    "ego_box": (("T", 7), False, False),
    "agent_valid": (("T", "A"), False, True),
    "agent_boxes": (("T", "A", 7), None, False),  # None: finite where the agent is valid (checked above)
    "plan": (("T", "H", 2), False, False),
    "control": (("T", 2), False, False),
    "rewards": (("T", 4), False, False),
    "collision": (("T",), False, True),
    "rc": (("T",), False, False),
    "candidates": (("T", "K", "H", 2), False, False),
    "candidate_q": (("T", "K", 4), True, False),
    "candidate_q_true": (("T", "K", 4), True, False),
    "chosen": (("T",), False, False),
    "ground_points": (("G", 3), False, False),
    "obstacle_points": (("S", 3), False, False),
    "frame_metrics": (("T", 5), False, False),
}
assert set(_ARRAYS) == set(ARRAY_KEYS)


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


def _check_arrays(arrays: dict[str, np.ndarray], apath: Path) -> None:
    for k in ARRAY_KEYS:
        if k not in arrays:
            raise FormatError(apath, k, "missing")
    sizes: dict[str, tuple[int, str]] = {}  # symbol -> (size, the array that set it)
    for k, (shape, nan_ok, binary) in _ARRAYS.items():
        arr = arrays[k]
        if arr.dtype.kind not in "biuf":
            raise FormatError(apath, k, f"dtype {arr.dtype} is not numeric")
        if arr.ndim != len(shape):
            raise FormatError(apath, k, f"shape {arr.shape}, expected {len(shape)} dimensions {shape}")
        for dim, want in zip(arr.shape, shape):
            if isinstance(want, int):
                if dim != want:
                    raise FormatError(apath, k, f"shape {arr.shape}, expected {shape}")
            elif want in sizes and sizes[want][0] != dim:
                n, other = sizes[want]
                raise FormatError(apath, k, f"shape {arr.shape}: {want} = {dim}, but {other} has {want} = {n}")
            else:
                sizes.setdefault(want, (dim, k))
        if arr.dtype.kind == "f":
            bad = ~np.isfinite(arr)
            if nan_ok:
                bad &= ~np.isnan(arr)
            elif nan_ok is None:  # agent boxes: only the rows of valid agents are used
                bad &= arrays["agent_valid"].astype(bool)[..., None]
            if bad.any():
                raise FormatError(apath, k, f"{int(bad.sum())} values are NaN or infinite")
        if binary and not np.isin(arr, (0, 1)).all():
            raise FormatError(apath, k, "values must be 0 or 1")
    t, h, k = sizes["T"][0], sizes["H"][0], sizes["K"][0]
    if t < 1:
        raise FormatError(apath, "timestamps", "the record has no steps")
    if h < 2:
        raise FormatError(apath, "plan", f"plans of {h} points (at least 2)")
    if np.any(np.diff(arrays["timestamps"]) < 0):
        raise FormatError(apath, "timestamps", "not in increasing order")
    chosen = arrays["chosen"]
    if chosen.dtype.kind not in "iu":
        raise FormatError(apath, "chosen", f"dtype {chosen.dtype}, expected integers")
    if np.any((chosen < -1) | (chosen >= k)):
        raise FormatError(apath, "chosen", f"indices outside -1..{k - 1} (the {k} candidates)")
