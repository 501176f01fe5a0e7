"""The expert dataset (zarr): six camera images, ego features, the expert's next 6 waypoints
and ground truth for auxiliary losses (BEV raster, agent boxes, lane pieces).

    DATA.zarr/
      images (N, 6, H, W, 3) uint8   ego (N, EGO_DIM) f4      target (N, 6, 2) f4
      bev (N, C, 32, 32) uint8        agents (N, 8, 7) f4      lanes (N, 8, 4, 2) f4
      scene (N,) i4  frame (N,) i4    attrs: format, scenes, split, image_hw, stride, seed, samples,
                                      arrays (per array: shape, dtype, chunk count, sha256)

The dataset appears atomically (built in a temp folder beside it, renamed); an existing folder
is replaced only when it is an expert dataset holding nothing but its zarr files. Readers
verify every array against its recorded checksum (a missing chunk file would read as zeros).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from mpa.errors import FormatError, InputError
from mpa.policies import features as F
from mpa.storage.checksums import StreamDigest, read_zarr_array

BEV_SIZE, BEV_RES = 32, 1.5
FORMAT = "mpa-expert-dataset/1"
MAX_IMAGE_SIDE, MAX_STRIDE = 1024, 100_000
REQUIRED = ("images", "ego", "target", "bev", "agents", "lanes", "scene", "frame")
_FILE = re.compile(rf"zarr\.json|({'|'.join(REQUIRED)})/(zarr\.json|c(/\d+)+)")
REBUILD = "rebuild it with `mpa dataset build`"


def drive_length(ego_log: np.ndarray) -> int:
    """Rows of the expert drive before the log is padded with its last row."""
    moved = np.any(np.abs(np.diff(ego_log, axis=0)) > 1e-9, axis=1)
    return int(np.flatnonzero(moved)[-1] + 2) if moved.any() else 1


def scene_samples(scene, image_hw=(48, 84), stride: int = 2):
    """Yield the samples of one scene (dicts of arrays)."""
    from mpa.render.observer import SceneRenderer
    from mpa.sim.engine import Engine
    from mpa.sim.observers import BEVRasterObserver

    eng = Engine(scene)
    bev_obs = BEVRasterObserver(BEV_SIZE, BEV_RES)
    renderer = SceneRenderer(scene) if scene.splats is not None else None
    lanes = F.lane_pieces(scene.lanes)
    log = scene.ego_log
    n = drive_length(log)
    dt = scene.dt
    state0 = eng.reset(1, seed=0)
    for t in range(0, n - 2 * F.HORIZON, stride):
        pose = log[t, :3]
        hist = np.stack([log[max(t - 2 * k, 0), :3] for k in range(F.HISTORY, 0, -1)] + [pose])
        v = log[t, 3]
        a = (log[t, 3] - log[max(t - 1, 0), 3]) / dt
        yr = np.angle(np.exp(1j * (log[t, 2] - log[max(t - 1, 0), 2]))) / dt
        ego = F.ego_features(hist, v, a, yr, scene.speed_limit, eng.ctx.route, eng.ctx.route_cum)
        future = log[t + 2 : t + 2 * F.HORIZON + 1 : 2, :2]
        from mpa.geometry import world_to_ego

        target = world_to_ego(future[None], pose[None])[0].astype(np.float32)
        agents_t = scene.agent_log[:, t]
        valid_t = scene.agent_log_valid[:, t]
        st = state0.replace(
            ego=np.array([[*pose, v, 0.0]]), agents=agents_t[None].copy(), agent_valid=valid_t[None].copy()
        )
        bev = bev_obs.observe(eng, st)
        boxes = (
            np.c_[agents_t[:, :3], eng.ctx.agents.length, eng.ctx.agents.width]
            if scene.num_agents
            else np.zeros((0, 5))
        )
        if renderer is not None:
            outs = renderer.render(log[t], agents_t, valid_t, *image_hw)
            images = np.stack([o.rgb for o in outs.values()])
        else:
            images = np.zeros((6, *image_hw, 3), np.uint8)
        yield {
            "images": images,
            "ego": ego,
            "target": target,
            "bev": bev,
            "agents": F.agent_targets(pose, boxes, valid_t),
            "lanes": F.lane_targets(pose, lanes),
            "frame": t,
        }


def _is_dataset(folder: Path) -> bool:
    """An expert dataset (a zarr group whose attributes carry our format marker)."""
    import json

    try:
        meta = json.loads((folder / "zarr.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    attrs = meta.get("attributes") if isinstance(meta, dict) else None
    return isinstance(attrs, dict) and attrs.get("format") == FORMAT


def _dataset_file(rel: str) -> bool:
    return _FILE.fullmatch(rel) is not None


def check_target(out: str | Path) -> Path:
    """``out`` if a dataset may be written there (absent, empty, or an earlier expert dataset
    holding only its files); an InputError otherwise."""
    from mpa.storage.outputs import check_replaceable

    check_replaceable(Path(out), _is_dataset, _dataset_file, "an expert dataset (zarr)")
    return Path(out)


def check_build_options(image_hw, stride: int, seed: int = 0) -> tuple[int, int]:
    """(height, width) if the build options are valid; an InputError naming the option otherwise."""
    hw = tuple(image_hw) if isinstance(image_hw, (tuple, list)) else ()
    if len(hw) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) and 8 <= v <= MAX_IMAGE_SIDE for v in hw):
        raise InputError(f"--image-hw must be two integers height,width in 8..{MAX_IMAGE_SIDE}, not {image_hw!r}")
    if isinstance(stride, bool) or not isinstance(stride, int) or not 1 <= stride <= MAX_STRIDE:
        raise InputError(f"--stride must be an integer in 1..{MAX_STRIDE}, not {stride!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise InputError(f"--seed must be a non-negative integer, not {seed!r}")
    return hw  # type: ignore[return-value]


def build_dataset(
    scene_dirs: list[Path],
    out: str | Path,
    image_hw=(48, 84),
    stride: int = 2,
    seed: int = 0,
    split: str = "train",
    progress=None,
) -> Path:
    """Render the expert dataset of ``scene_dirs`` into the zarr folder ``out`` (replacing an
    earlier expert dataset there, refusing any other folder)."""
    import zarr

    from mpa.scene.io import load_scene
    from mpa.storage.checksums import ZARR_CONFIG
    from mpa.storage.outputs import staged_folder

    if not scene_dirs:
        raise InputError("no scenes to build a dataset from")
    image_hw = check_build_options(image_hw, stride, seed)
    out = check_target(out)
    what = "an expert dataset (zarr)"
    with staged_folder(out, _is_dataset, _dataset_file, what) as tmp:
        root = zarr.open_group(str(tmp), mode="w")
        arrays, digests = {}, {}
        ids = []
        count = 0
        for si, folder in enumerate(scene_dirs):
            scene = load_scene(folder)
            ids.append(scene.id)
            rows = list(scene_samples(scene, image_hw, stride))
            if progress:
                progress()
            if not rows:
                continue
            batch = {k: np.stack([r[k] for r in rows]) for k in rows[0]}
            batch["scene"] = np.full(len(rows), si, np.int32)
            batch["frame"] = batch["frame"].astype(np.int32)
            for k, v in batch.items():
                if k not in arrays:
                    arrays[k] = root.create_array(
                        k, shape=(0, *v.shape[1:]), chunks=(256, *v.shape[1:]), dtype=v.dtype, config=ZARR_CONFIG
                    )
                    digests[k] = StreamDigest()
                arrays[k].append(v)
                digests[k].update(v)
            count += len(rows)
        if not count:
            raise InputError(f"the scenes give no expert samples (drives too short for stride {stride})")
        root.attrs.update(
            {
                "format": FORMAT,
                "scenes": ids,
                "split": split,
                "image_hw": list(image_hw),
                "stride": stride,
                "seed": seed,
                "samples": count,
                "arrays": {k: digests[k].record(chunks=arrays[k].nchunks) for k in arrays},
            }
        )
    return out


def _attrs(path: Path, attrs: dict) -> dict:
    if attrs.get("format") != FORMAT:
        raise FormatError(path, "format", f"expected {FORMAT!r}, got {attrs.get('format')!r}: not an expert dataset")
    if "arrays" not in attrs:
        raise FormatError(path, "arrays", f"no checksums recorded: written before datasets were verified; {REBUILD}")
    if not isinstance(attrs["arrays"], dict):
        raise FormatError(path, "arrays", f"expected an object of array records, got {type(attrs['arrays']).__name__}")
    hw = attrs.get("image_hw")
    if not (isinstance(hw, list) and len(hw) == 2 and all(isinstance(v, int) and not isinstance(v, bool) for v in hw)):
        raise FormatError(path, "image_hw", f"expected [height, width], got {hw!r}")
    scenes = attrs.get("scenes")
    if not isinstance(scenes, list) or not all(isinstance(v, str) for v in scenes):
        raise FormatError(path, "scenes", "expected a list of scene ids")
    n = attrs.get("samples")
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise FormatError(path, "samples", f"expected a non-negative integer, got {n!r}")
    return attrs


def load_dataset(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of an expert dataset (and its ``attrs``), each verified against its checksum."""
    import zarr

    path = Path(path)
    if not path.exists():
        raise FormatError(path, None, "dataset not found")
    if not (path / "zarr.json").is_file():
        raise FormatError(path, None, "not a zarr dataset (no zarr.json)")
    try:
        root = zarr.open_group(str(path), mode="r")
        attrs = dict(root.attrs)
    except Exception as exc:
        raise FormatError(path, None, f"not a zarr dataset ({type(exc).__name__}: {exc})") from exc
    attrs = _attrs(path, attrs)
    out = {}
    for k in REQUIRED:
        if k not in attrs["arrays"]:
            raise FormatError(path, f"arrays.{k}", f"no checksum recorded for this array; {REBUILD}")
        try:
            out[k] = read_zarr_array(root, k, attrs["arrays"][k], path)
        except FormatError as exc:
            raise FormatError(exc.path, exc.field, f"{exc.problem}; {REBUILD}") from exc
    n, (h, w) = attrs["samples"], attrs["image_hw"]
    shapes = {
        "images": (n, 6, h, w, 3),
        "ego": (n, F.EGO_DIM),
        "target": (n, F.HORIZON, 2),
        "scene": (n,),
        "frame": (n,),
    }
    for k, shape in shapes.items():
        if out[k].shape != shape:
            raise FormatError(path, k, f"expected shape {shape}, got {out[k].shape}")
    for k in ("bev", "agents", "lanes"):
        if len(out[k]) != n:
            raise FormatError(path, k, f"expected {n} samples, got {len(out[k])}")
    if n and (out["scene"].min() < 0 or out["scene"].max() >= len(attrs["scenes"])):
        raise FormatError(path, "scene", f"scene indices outside 0..{len(attrs['scenes']) - 1}")
    out["attrs"] = attrs
    return out
