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
from mpa.geometry import Box
from mpa.metrics.episode import ScoringEpisode
from mpa.storage.atomic import atomic_path, write_bytes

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


def restricted_loads(data: bytes):
    """Unpickle ``data`` allowing only plain containers, str / numbers and NumPy arrays / scalars.

    Used for data.pkl and for the HUGSIM pipe messages (mpa.bridge.pipes); raises
    ``pickle.UnpicklingError`` ("refusing to load global ...") for anything else."""
    return _SafeUnpickler(io.BytesIO(data)).load()


# Bounds on what a HUGSIM episode may hold (they cap the memory a file can make us allocate).
MAX_PKL_BYTES = 1 << 30
MAX_FRAMES = 100_000
MAX_OBJECTS = 10_000  # boxes in one frame
MAX_PLAN_POINTS = 1_000  # planned points in one frame
MAX_CELLS = 20_000_000  # frames x (objects or planned points) after padding
MAX_COORD = 1e7  # metres (UTM northings stay below); anything larger is a broken file
MAX_SIZE = 1e3  # box sides in metres


def load_data_pkl(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, None, "file not found")
    size = path.stat().st_size
    if size > MAX_PKL_BYTES:
        raise FormatError(path, None, f"{size} bytes is more than the {MAX_PKL_BYTES} bytes a data.pkl may hold")
    try:
        data = restricted_loads(path.read_bytes())
    except MemoryError:
        raise FormatError(path, None, "not a HUGSIM data.pkl (it asks for more memory than is available)") from None
    except Exception as exc:  # UnpicklingError, EOFError, and whatever a damaged opcode stream raises
        raise FormatError(path, None, f"not a HUGSIM data.pkl ({type(exc).__name__}: {exc})") from exc
    if isinstance(data, list):
        if len(data) != 1:
            raise FormatError(path, None, f"expected one experiment record, found {len(data)}")
        data = data[0]
    if not isinstance(data, dict):
        raise FormatError(path, None, f"expected a dict (or a list of one), got {type(data).__name__}")
    if "frames" not in data:
        raise FormatError(path, "frames", "missing")
    return data


def read_ply_xyz(path: str | Path, allow_empty: bool = True) -> np.ndarray:
    """(N, 3) float64 vertex positions of a point-cloud PLY, validated (finite, bounded)."""
    from mpa.render.splats import open_ply, ply_scalar

    path = Path(path)
    ply = open_ply(path)
    n = ply["vertex"].count
    if n == 0 and not allow_empty:
        raise FormatError(path, "vertex", "zero vertices (empty point cloud)")
    xyz = np.stack([ply_scalar(path, ply, k) for k in ("x", "y", "z")], -1)
    for j, k in enumerate("xyz"):
        col = xyz[:, j]
        if not np.all(np.isfinite(col)):
            raise FormatError(path, f"vertex.{k}", f"holds NaN or inf (vertex {int(np.argmax(~np.isfinite(col)))})")
        if len(col) and np.abs(col).max() > MAX_COORD:
            raise FormatError(path, f"vertex.{k}", f"|{k}| up to {np.abs(col).max():.3g} m, more than {MAX_COORD:g} m")
    return xyz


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


def _as_array(path: Path, field: str, value, shape_tail: tuple[int, ...], max_rows: int = MAX_OBJECTS) -> np.ndarray:
    """A numeric array of shape (n, *shape_tail) (or shape_tail when it is a fixed vector).

    Refuses strings, booleans, None and ragged nesting instead of letting NumPy coerce them,
    bounds n by ``max_rows`` before anything is allocated, and checks finiteness."""
    if isinstance(value, np.ndarray):
        arr = value
    elif isinstance(value, (list, tuple)):
        if len(value) > max_rows:
            raise FormatError(path, field, f"{len(value)} rows, more than the limit of {max_rows}")
        try:
            arr = np.asarray(value)
        except (TypeError, ValueError, RecursionError, OverflowError) as exc:
            raise FormatError(path, field, f"not a numeric array ({exc})") from exc
    else:
        raise FormatError(path, field, f"expected a list or array of numbers, got {type(value).__name__}")
    if arr.size == 0:
        return np.zeros((0, *shape_tail))
    if arr.dtype.kind not in "iuf":
        raise FormatError(path, field, f"expected numbers, got {_kind(arr)}")
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail or len(arr) > max_rows:
        want = f"(n, {', '.join(map(str, shape_tail))})" if shape_tail else "(n,)"
        raise FormatError(path, field, f"expected shape {want} with n <= {max_rows}, got {arr.shape}")
    arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise FormatError(path, field, "holds NaN or inf")
    return arr


def _kind(arr: np.ndarray) -> str:
    return {"U": "strings", "S": "bytes", "O": "mixed or non-numeric values", "b": "booleans"}.get(
        arr.dtype.kind, f"dtype {arr.dtype}"
    )


def _number(path: Path, field: str, value, low: float = -MAX_COORD, high: float = MAX_COORD) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise FormatError(path, field, f"expected a number, got {type(value).__name__} {value!r:.40}")
    try:
        x = float(value)
    except OverflowError:
        raise FormatError(path, field, "number too large") from None
    if not np.isfinite(x):
        raise FormatError(path, field, f"must be finite, got {x}")
    if not low <= x <= high:
        raise FormatError(path, field, f"{x:g} is outside [{low:g}, {high:g}]")
    return x


def _flag(path: Path, field: str, value) -> bool:
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)) and value in (0, 1):
        return bool(value)
    raise FormatError(path, field, f"expected true / false, got {type(value).__name__} {value!r:.40}")


def _check_boxes(path: Path, field: str, boxes: np.ndarray, ego: bool) -> None:
    """[x, y, z, w, l, h, yaw] rows: bounded positions, sides in (0, MAX_SIZE] (ego) / [0, MAX_SIZE]."""
    if not len(boxes):
        return
    if np.abs(boxes[:, [Box.X, Box.Y, Box.Z, Box.YAW]]).max() > MAX_COORD:
        raise FormatError(path, field, f"a position or yaw beyond {MAX_COORD:g}")
    sides = boxes[:, [Box.W, Box.L, Box.H]]
    if (np.any(sides <= 0) if ego else np.any(sides < 0)) or np.any(sides > MAX_SIZE):
        rule = "in (0, " if ego else "in [0, "
        raise FormatError(path, field, f"box sides w, l, h must lie {rule}{MAX_SIZE:g}] m, got {sides.tolist()[:1]}")


def episode_from_hugsim(folder: str | Path) -> ScoringEpisode:
    """Read a HUGSIM episode folder into the scorer's arrays.

    Every field is checked at this boundary (type, shape, finiteness, bounds) and a bad one
    raises ``FormatError(file, 'frames[i].field', ...)``; ground.ply must hold at least one
    point (without drivable-area points every footprint is off-road and DAC would silently
    be 0); scene.ply may be empty (no static obstacles: NC / TTC then test car boxes only)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FormatError(folder, None, "HUGSIM episode folder not found")
    pkl = folder / "data.pkl"
    data = load_data_pkl(pkl)
    frames = data["frames"]
    if not isinstance(frames, list) or not frames:
        raise FormatError(pkl, "frames", f"must be a non-empty list, got {type(frames).__name__}")
    if len(frames) > MAX_FRAMES:
        raise FormatError(pkl, "frames", f"{len(frames)} frames, more than the limit of {MAX_FRAMES}")
    required = ("time_stamp", "is_key_frame", "ego_box", "obj_boxes", "obj_names", "planned_traj", "rc")
    f = len(frames)
    ts = np.zeros(f)
    key = np.zeros(f, bool)
    ego = np.zeros((f, 7))
    rc = np.zeros(f)
    plan_dt = np.zeros(f)
    boxes_of, names_of, trajs = [], [], []
    for i, fr in enumerate(frames):
        where = f"frames[{i}]"
        if not isinstance(fr, dict):
            raise FormatError(pkl, where, f"expected a dict, got {type(fr).__name__}")
        for key_name in required:
            if key_name not in fr:
                raise FormatError(pkl, f"{where}.{key_name}", "missing")
        ts[i] = _number(pkl, f"{where}.time_stamp", fr["time_stamp"])
        key[i] = _flag(pkl, f"{where}.is_key_frame", fr["is_key_frame"])
        box = _as_array(pkl, f"{where}.ego_box", fr["ego_box"], (), max_rows=64)
        if box.shape != (7,):
            raise FormatError(pkl, f"{where}.ego_box", f"expected 7 numbers [x, y, z, w, l, h, yaw], got {box.size}")
        _check_boxes(pkl, f"{where}.ego_box", box[None], ego=True)
        ego[i] = box
        boxes = _as_array(pkl, f"{where}.obj_boxes", fr["obj_boxes"], (7,))
        _check_boxes(pkl, f"{where}.obj_boxes", boxes, ego=False)
        names = fr["obj_names"]
        if not isinstance(names, (list, tuple)) or not all(isinstance(nm, str) for nm in names):
            raise FormatError(pkl, f"{where}.obj_names", "expected a list of strings")
        if len(names) != len(boxes):
            raise FormatError(pkl, f"{where}.obj_names", f"{len(names)} names for {len(boxes)} boxes")
        pt = fr["planned_traj"]
        if not isinstance(pt, dict) or "traj" not in pt or "timestep" not in pt:
            raise FormatError(pkl, f"{where}.planned_traj", "needs 'traj' and 'timestep'")
        traj = _as_array(pkl, f"{where}.planned_traj.traj", pt["traj"], (3,), max_rows=MAX_PLAN_POINTS)
        if len(traj) and np.abs(traj).max() > MAX_COORD:
            raise FormatError(pkl, f"{where}.planned_traj.traj", f"a coordinate beyond {MAX_COORD:g}")
        plan_dt[i] = _number(pkl, f"{where}.planned_traj.timestep", pt["timestep"], 1e-6, 1e3)
        rc[i] = _number(pkl, f"{where}.rc", fr["rc"], 0.0, 1e3)
        boxes_of.append(boxes)
        names_of.append(names)
        trajs.append(traj)
    n = max(len(b) for b in boxes_of)
    p = max(len(t) for t in trajs)
    if f * max(n, p, 1) > MAX_CELLS:
        raise FormatError(pkl, "frames", f"{f} frames x {max(n, p)} boxes / planned points exceed {MAX_CELLS} cells")
    obj = np.zeros((f, n, 7))
    valid = np.zeros((f, n), bool)
    car = np.zeros((f, n), bool)
    plan = np.zeros((f, max(p, 1), 3))
    plan_len = np.zeros(f, np.int64)
    for i, (boxes, names, traj) in enumerate(zip(boxes_of, names_of, trajs)):
        obj[i, : len(boxes)] = boxes
        valid[i, : len(boxes)] = True
        car[i, : len(boxes)] = [nm == "car" for nm in names]
        plan[i, : len(traj)] = traj
        plan_len[i] = len(traj)
    ground = from_camera_convention(read_ply_xyz(folder / "ground.ply", allow_empty=False))[:, :2]
    scene = from_camera_convention(read_ply_xyz(folder / "scene.ply"))
    return ScoringEpisode(ts, key, ego, obj, valid, car, plan, plan_len, plan_dt, rc, ground, scene, source=str(pkl))


def write_hugsim(folder: str | Path, frames: list[dict], ground_xyz: np.ndarray, scene_xyz: np.ndarray) -> None:
    """Write frames (HUGSIM dicts of plain floats / lists) and clouds (x-forward frame)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_bytes(folder / "data.pkl", pickle.dumps([{"type": "closeloop", "frames": frames}], protocol=4))
    write_ply_xyz(folder / "ground.ply", to_camera_convention(np.asarray(ground_xyz, float).reshape(-1, 3)))
    write_ply_xyz(folder / "scene.ply", to_camera_convention(np.asarray(scene_xyz, float).reshape(-1, 3)))
