"""HUGSIM's closed-loop episode format: ``data.pkl`` + ``ground.ply`` + ``scene.ply``.

data.pkl is ``[{'type': 'closeloop', 'frames': [...]}]``; each frame holds time_stamp,
is_key_frame, ego_box, obj_boxes, obj_names, planned_traj {traj, timestep}, collision, rc.
Boxes are [x, y, z, w, l, h, yaw] in an x-forward, y-left, z-up frame; the point clouds are
stored in HUGSIM's camera convention (x, y, z)_ply = (-y, -z, x).

Reading a pickle can run arbitrary code, so ``load_data_pkl`` uses a restricted unpickler
that only rebuilds plain containers and NumPy scalars / arrays; anything else is refused.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path

import numpy as np
from plyfile import PlyData, PlyElement

from mpa.errors import FormatError
from mpa.metrics.episode import ScoringEpisode
from mpa.records.atomic import atomic_path, write_bytes

_ALLOWED_GLOBALS = {
    ("numpy", "dtype"),
    ("numpy", "ndarray"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"),
    ("builtins", "tuple"),
    ("builtins", "list"),
    ("builtins", "dict"),
    ("builtins", "float"),
    ("builtins", "int"),
    ("builtins", "bool"),
    ("builtins", "str"),
    ("collections", "OrderedDict"),
}


class _SafeUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if (module, name) in _ALLOWED_GLOBALS:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to load global {module}.{name}")


def load_data_pkl(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, None, "file not found")
    try:
        data = _SafeUnpickler(io.BytesIO(path.read_bytes())).load()
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError) as exc:
        raise FormatError(path, None, f"not a HUGSIM data.pkl ({exc})") from exc
    if isinstance(data, list):
        if len(data) != 1:
            raise FormatError(path, None, f"expected one experiment record, found {len(data)}")
        data = data[0]
    if not isinstance(data, dict) or "frames" not in data:
        raise FormatError(path, "frames", "missing")
    return data


def read_ply_xyz(path: str | Path) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, None, "file not found")
    try:
        ply = PlyData.read(str(path))
        v = ply["vertex"]
        return np.stack([np.asarray(v["x"]), np.asarray(v["y"]), np.asarray(v["z"])], -1).astype(np.float64)
    except (KeyError, ValueError, IndexError) as exc:
        raise FormatError(path, "vertex.x/y/z", f"cannot read point cloud ({exc})") from exc


def write_ply_xyz(path: str | Path, xyz: np.ndarray) -> None:
    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    vertex = np.empty(len(xyz), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    vertex["x"], vertex["y"], vertex["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    with atomic_path(path) as tmp:
        PlyData([PlyElement.describe(vertex, "vertex")]).write(str(tmp))


def to_camera_convention(xyz: np.ndarray) -> np.ndarray:
    """x-forward, y-left, z-up -> HUGSIM camera convention (-y, -z, x)."""
    return np.stack([-xyz[:, 1], -xyz[:, 2], xyz[:, 0]], -1)


def from_camera_convention(xyz: np.ndarray) -> np.ndarray:
    return np.stack([xyz[:, 2], -xyz[:, 0], -xyz[:, 1]], -1)


def _as_array(path: Path, field: str, value, shape_tail: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise FormatError(path, field, f"not numeric ({exc})") from exc
    if len(shape_tail) and (arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail):
        if arr.size == 0:
            return np.zeros((0, *shape_tail))
        raise FormatError(path, field, f"expected shape (n, {', '.join(map(str, shape_tail))}), got {arr.shape}")
    return arr


def episode_from_hugsim(folder: str | Path) -> ScoringEpisode:
    """Read a HUGSIM episode folder into the scorer's arrays."""
    folder = Path(folder)
    pkl = folder / "data.pkl"
    data = load_data_pkl(pkl)
    frames = data["frames"]
    if not isinstance(frames, list) or not frames:
        raise FormatError(pkl, "frames", "must be a non-empty list")
    required = ("time_stamp", "is_key_frame", "ego_box", "obj_boxes", "obj_names", "planned_traj", "rc")
    f = len(frames)
    n = max(len(fr.get("obj_boxes", [])) for fr in frames)
    p = max(len(fr.get("planned_traj", {}).get("traj", [])) for fr in frames)
    ts = np.zeros(f)
    key = np.zeros(f, bool)
    ego = np.zeros((f, 7))
    obj = np.zeros((f, n, 7))
    valid = np.zeros((f, n), bool)
    car = np.zeros((f, n), bool)
    plan = np.zeros((f, max(p, 1), 3))
    plan_len = np.zeros(f, np.int64)
    plan_dt = np.zeros(f)
    rc = np.zeros(f)
    for i, fr in enumerate(frames):
        for key_name in required:
            if key_name not in fr:
                raise FormatError(pkl, f"frames[{i}].{key_name}", "missing")
        ts[i] = float(fr["time_stamp"])
        key[i] = bool(fr["is_key_frame"])
        ego[i] = _as_array(pkl, f"frames[{i}].ego_box", fr["ego_box"], ()).reshape(-1)[:7]
        if np.asarray(fr["ego_box"]).size != 7:
            raise FormatError(pkl, f"frames[{i}].ego_box", "expected 7 numbers [x, y, z, w, l, h, yaw]")
        boxes = _as_array(pkl, f"frames[{i}].obj_boxes", fr["obj_boxes"], (7,))
        names = list(fr["obj_names"])
        if len(names) != len(boxes):
            raise FormatError(pkl, f"frames[{i}].obj_names", f"{len(names)} names for {len(boxes)} boxes")
        obj[i, : len(boxes)] = boxes
        valid[i, : len(boxes)] = True
        car[i, : len(boxes)] = [nm == "car" for nm in names]
        pt = fr["planned_traj"]
        if not isinstance(pt, dict) or "traj" not in pt or "timestep" not in pt:
            raise FormatError(pkl, f"frames[{i}].planned_traj", "needs 'traj' and 'timestep'")
        traj = _as_array(pkl, f"frames[{i}].planned_traj.traj", pt["traj"], (3,))
        plan[i, : len(traj)] = traj
        plan_len[i] = len(traj)
        plan_dt[i] = float(pt["timestep"])
        rc[i] = float(fr["rc"])
    ground = from_camera_convention(read_ply_xyz(folder / "ground.ply"))[:, :2]
    scene = from_camera_convention(read_ply_xyz(folder / "scene.ply"))
    return ScoringEpisode(ts, key, ego, obj, valid, car, plan, plan_len, plan_dt, rc, ground, scene, source=str(pkl))


def write_hugsim(folder: str | Path, frames: list[dict], ground_xyz: np.ndarray, scene_xyz: np.ndarray) -> None:
    """Write frames (HUGSIM dicts of plain floats / lists) and clouds (x-forward frame)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_bytes(folder / "data.pkl", pickle.dumps([{"type": "closeloop", "frames": frames}], protocol=4))
    write_ply_xyz(folder / "ground.ply", to_camera_convention(np.asarray(ground_xyz, float).reshape(-1, 3)))
    write_ply_xyz(folder / "scene.ply", to_camera_convention(np.asarray(scene_xyz, float).reshape(-1, 3)))
