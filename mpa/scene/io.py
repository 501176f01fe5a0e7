"""Scene folder format.

    SCENE/
      scene.json          id, town, split, dt, speed_limit, description,
                          lanes [{id, centerline [[x, y], ...], width, successors, speed_limit}],
                          drivable_area [[[x, y], ...], ...] (polygons),
                          agents [{id, kind, size [l, w, h], controller, params}]
      arrays.safetensors  route (R, 2), ego_log (T, 4), agent_log (A, T, 4),
                          agent_log_valid (A, T) uint8, ground_points (G, 3),
                          obstacle_points (S, 3)     all float64 unless noted

Logs hold (x, y, yaw, v) rows at dt. Loading validates every field and names the file and
field of the first problem found.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file, save

from mpa.errors import FormatError
from mpa.scene.model import AGENT_KINDS, CONTROLLERS, AgentSpec, Lane, Scene
from mpa.storage.atomic import write_bytes, write_text
from mpa.storage.jsonfile import read_json
from mpa.storage.names import check_name
from mpa.storage.outputs import staged_folder

SCENE_JSON = "scene.json"
ARRAYS = "arrays.safetensors"
SPLATS = "splats.ply"
_ARRAY_SHAPES = {
    "route": (None, 2),
    "ego_log": (None, 4),
    "agent_log": (None, None, 4),
    "agent_log_valid": (None, None),
    "ground_points": (None, 3),
    "obstacle_points": (None, 3),
}


def save_scene(scene: Scene, folder: str | Path) -> Path:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    meta = {
        "format": "mpa-scene/1",
        "id": scene.id,
        "town": scene.town,
        "split": scene.split,
        "dt": scene.dt,
        "speed_limit": scene.speed_limit,
        "description": scene.description,
        "meta": scene.meta,
        "lanes": [
            {
                "id": lane.id,
                "centerline": np.asarray(lane.centerline).round(4).tolist(),
                "width": lane.width,
                "successors": list(lane.successors),
                "speed_limit": lane.speed_limit,
            }
            for lane in scene.lanes
        ],
        "drivable_area": [np.asarray(p).round(4).tolist() for p in scene.drivable_area],
        "agents": [
            {
                "id": a.id,
                "kind": a.kind,
                "size": [a.length, a.width, a.height],
                "controller": a.controller,
                "params": a.params,
            }
            for a in scene.agents
        ],
    }
    arrays = {
        "route": np.asarray(scene.route, np.float64),
        "ego_log": np.asarray(scene.ego_log, np.float64),
        "agent_log": np.asarray(scene.agent_log, np.float64).reshape(len(scene.agents), -1, 4),
        "agent_log_valid": np.asarray(scene.agent_log_valid, np.uint8).reshape(len(scene.agents), -1),
        "ground_points": np.asarray(scene.ground_points, np.float64).reshape(-1, 3),
        "obstacle_points": np.asarray(scene.obstacle_points, np.float64).reshape(-1, 3),
    }
    if scene.splats is not None:
        from mpa.render.splats import write_ply

        write_ply(folder / SPLATS, scene.splats)
        del arrays["ground_points"], arrays["obstacle_points"]  # derived from the splats on load
    write_bytes(folder / ARRAYS, save({k: np.ascontiguousarray(v) for k, v in arrays.items()}))
    write_text(folder / SCENE_JSON, json.dumps(meta, indent=1))
    return folder


SCENE_FILES = frozenset({SCENE_JSON, ARRAYS, SPLATS})


def is_scene_folder(folder: Path) -> bool:
    """``folder`` holds a scene.json of our format (a folder we may replace)."""
    try:
        meta = read_json(Path(folder) / SCENE_JSON, "scene file")
    except FormatError:
        return False
    return isinstance(meta, dict) and meta.get("format") == "mpa-scene/1"


def read_scene_id(folder: str | Path) -> str:
    """The validated id of a scene folder, without loading its arrays."""
    jpath = Path(folder) / SCENE_JSON
    meta = read_json(jpath, "scene folder", kind=dict)
    return check_name(_need(meta, "id", jpath, "", str), "scene id", jpath, "id")


def write_scene(scene: Scene, folder: str | Path) -> Path:
    """Save ``scene`` as ``folder`` atomically: the folder appears whole or not at all, and an
    existing folder is replaced only when it is a scene folder holding nothing but scene files."""
    folder = Path(folder)
    check_name(scene.id, "scene id")
    with staged_folder(folder, is_scene_folder, lambda rel: rel in SCENE_FILES, "a scene folder") as tmp:
        save_scene(scene, tmp)
    return folder


def _need(obj: dict, key: str, path: Path, where: str, kind=None):
    if not isinstance(obj, dict) or key not in obj:
        raise FormatError(path, f"{where}{key}", "missing")
    value = obj[key]
    if kind is not None and not isinstance(value, kind):
        raise FormatError(
            path, f"{where}{key}", f"expected {getattr(kind, '__name__', kind)}, got {type(value).__name__}"
        )
    return value


def _number(obj: dict, key: str, path: Path, where: str, positive: bool = True, default=None) -> float:
    if default is not None and key not in obj:
        return float(default)
    value = _need(obj, key, path, where, (int, float))
    if isinstance(value, bool) or not math.isfinite(value) or (positive and value <= 0):
        raise FormatError(
            path, f"{where}{key}", f"must be a {'positive ' if positive else ''}finite number, got {value!r}"
        )
    return float(value)


def _strings(value: list, path: Path, field: str) -> list[str]:
    for j, v in enumerate(value):
        if not isinstance(v, str):
            raise FormatError(path, f"{field}[{j}]", f"expected a lane id (str), got {type(v).__name__}")
    return value


def _points(value, path: Path, field: str, dim: int) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise FormatError(path, field, f"not a list of {dim}-vectors ({exc})") from exc
    if arr.ndim != 2 or arr.shape[1] != dim or len(arr) < 2:
        raise FormatError(path, field, f"expected at least 2 points of {dim} numbers, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise FormatError(path, field, "holds NaN or inf")
    return arr


def load_scene(folder: str | Path) -> Scene:
    folder = Path(folder)
    jpath, apath = folder / SCENE_JSON, folder / ARRAYS
    if not folder.is_dir():
        raise FormatError(folder, None, "scene folder not found")
    for p in (jpath, apath):
        if not p.is_file():
            raise FormatError(p, None, "missing file of the scene folder")
    meta = read_json(jpath, "scene folder", kind=dict)
    scene_id = check_name(_need(meta, "id", jpath, "", str), "scene id", jpath, "id")  # ids become folder names
    for key in ("town", "split", "description"):
        if key in meta and not isinstance(meta[key], str):
            raise FormatError(jpath, key, f"expected str, got {type(meta[key]).__name__}")
    if not isinstance(meta.get("meta", {}), dict):
        raise FormatError(jpath, "meta", "must be an object")
    dt = _number(meta, "dt", jpath, "")
    speed_limit = _number(meta, "speed_limit", jpath, "")
    lanes = []
    for i, lane in enumerate(_need(meta, "lanes", jpath, "", list)):
        where = f"lanes[{i}]."
        lanes.append(
            Lane(
                id=_need(lane, "id", jpath, where, str),
                centerline=_points(_need(lane, "centerline", jpath, where), jpath, where + "centerline", 2),
                width=_number(lane, "width", jpath, where),
                successors=tuple(_strings(_need(lane, "successors", jpath, where, list), jpath, where + "successors")),
                speed_limit=_number(lane, "speed_limit", jpath, where, default=speed_limit),
            )
        )
    ids = {lane.id for lane in lanes}
    if len(ids) != len(lanes):
        raise FormatError(jpath, "lanes", "lane ids are not unique")
    for i, lane in enumerate(lanes):
        for s in lane.successors:
            if s not in ids:
                raise FormatError(jpath, f"lanes[{i}].successors", f"unknown lane id {s!r}")
    drivable = tuple(
        _points(p, jpath, f"drivable_area[{i}]", 2) for i, p in enumerate(_need(meta, "drivable_area", jpath, "", list))
    )
    agents = []
    for i, a in enumerate(_need(meta, "agents", jpath, "", list)):
        where = f"agents[{i}]."
        kind = _need(a, "kind", jpath, where, str)
        if kind not in AGENT_KINDS:
            raise FormatError(jpath, where + "kind", f"unknown kind {kind!r}; known: {', '.join(AGENT_KINDS)}")
        controller = _need(a, "controller", jpath, where, str)
        if controller not in CONTROLLERS:
            raise FormatError(
                jpath, where + "controller", f"unknown controller {controller!r}; known: {', '.join(CONTROLLERS)}"
            )
        size = _need(a, "size", jpath, where, list)
        if len(size) != 3 or not all(isinstance(s, (int, float)) and s > 0 and math.isfinite(s) for s in size):
            raise FormatError(jpath, where + "size", f"expected 3 positive numbers [l, w, h], got {size!r}")
        params = a.get("params", {})
        if not isinstance(params, dict):
            raise FormatError(jpath, where + "params", "must be an object")
        agent_id = a.get("id", str(i))
        if not isinstance(agent_id, (str, int)) or isinstance(agent_id, bool):
            raise FormatError(jpath, where + "id", f"expected str, got {type(agent_id).__name__}")
        if controller in ("idm", "log_idm"):
            lane_ids = _strings(_need(params, "lanes", jpath, where + "params.", list), jpath, where + "params.lanes")
            for lid in lane_ids:
                if lid not in ids:
                    raise FormatError(jpath, where + "params.lanes", f"unknown lane id {lid!r}")
            for key in ("v0", "time_headway", "min_gap", "a_max", "b_comf"):
                if key in params:
                    _number(params, key, jpath, where + "params.")
        if controller == "pedestrian":
            _points(_need(params, "path", jpath, where + "params."), jpath, where + "params.path", 2)
            _number(params, "speed", jpath, where + "params.")
            _number(params, "start_time", jpath, where + "params.", positive=False, default=0.0)
        agents.append(AgentSpec(str(agent_id), kind, *map(float, size), controller, params))
    try:
        arrays = load_file(str(apath))
    except Exception as exc:  # safetensors raises its own error types
        raise FormatError(apath, None, f"cannot read safetensors ({exc})") from exc
    splats = None
    if (folder / SPLATS).is_file():
        from mpa.render.splats import GROUND_CLASSES, OBSTACLE_CLASSES, read_ply

        splats = read_ply(folder / SPLATS)
        arrays["ground_points"] = splats.points_of(GROUND_CLASSES)
        arrays["obstacle_points"] = splats.points_of(OBSTACLE_CLASSES)
    for name, shape in _ARRAY_SHAPES.items():
        if name not in arrays:
            raise FormatError(
                apath, name, "missing (and no splats.ply to derive it from)" if "points" in name else "missing"
            )
        arr = arrays[name]
        if arr.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, arr.shape)):
            raise FormatError(apath, name, f"expected shape {shape}, got {arr.shape}")
        if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            raise FormatError(apath, name, "holds NaN or inf")
    if len(arrays["ground_points"]) == 0:  # HUGSIM's DAC would score every drive 0
        where, field = (folder / SPLATS, "semantic") if splats is not None else (apath, "ground_points")
        raise FormatError(where, field, "no ground points (road / ground splats): the drivable-area check needs them")
    if len(arrays["route"]) < 2:
        raise FormatError(apath, "route", "needs at least 2 points")
    if len(arrays["ego_log"]) < 1:
        raise FormatError(apath, "ego_log", "needs at least 1 row")
    if arrays["agent_log"].shape[0] != len(agents) or arrays["agent_log_valid"].shape != arrays["agent_log"].shape[:2]:
        raise FormatError(
            apath, "agent_log", f"holds {arrays['agent_log'].shape[0]} agents, scene.json lists {len(agents)}"
        )
    if drivable:
        import shapely

        area = shapely.union_all([shapely.Polygon(p).buffer(0) for p in drivable]).buffer(0.75)
        inside = shapely.contains_xy(area, arrays["route"][:, 0], arrays["route"][:, 1])
        if not inside.all():
            k = int(np.argmin(inside))
            raise FormatError(
                apath, f"route[{k}]", f"point {arrays['route'][k].round(2).tolist()} leaves the drivable area"
            )
    valid = arrays["agent_log_valid"].astype(bool)
    for i, a in enumerate(agents):
        if a.controller != "log" and not valid[i, 0]:
            raise FormatError(
                apath, f"agent_log_valid[{i}]", f"agent {a.id!r} ({a.controller}) needs a valid first row"
            )
    return Scene(
        id=scene_id,
        lanes=tuple(lanes),
        drivable_area=drivable,
        route=arrays["route"],
        ego_log=arrays["ego_log"],
        agents=tuple(agents),
        agent_log=arrays["agent_log"],
        agent_log_valid=valid,
        ground_points=arrays["ground_points"],
        obstacle_points=arrays["obstacle_points"],
        dt=dt,
        speed_limit=speed_limit,
        town=meta.get("town", "handmade"),
        split=meta.get("split", "demo"),
        description=meta.get("description", ""),
        splats=splats,
        meta=meta.get("meta", {}),
    )
