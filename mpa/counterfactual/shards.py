"""A counterfactual dataset on disk: one zarr shard per scene and a manifest, every array
verified against the checksum recorded when it was written, the content fingerprints that tell
two datasets apart wherever they lie, and the torch ``Dataset`` the trainers read.

    DATA/
      .mpa-output.json                    the folder is the output of `mpa counterfactual generate`
      settings.json                       the full GenerateConfig (checked on resume)
      manifest.json                       config, per-shard counts, provenance (scene folder) and content
                                          digest (so the manifest's hash changes with the arrays)
      shards/SCENE_ID/ (zarr)             states/{images, bev, ego, features (history)}; transitions/{state, plan,
                                          base_plan, mode, rewards (T, 4), returns (4,), best,
                                          collided, done, depth, frame}
                                          attrs: format, scene, scene_dir, counts, config, arrays
                                          (per array: shape, dtype, chunk count, sha256)

A shard is named by its scene id, here and in the manifest. It appears atomically (built in a
temp folder, renamed: ``mpa.counterfactual.generate``), so a rerun skips finished scenes and an
interrupted run leaves no shard that a reader would accept.
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import numpy as np

from mpa.errors import FormatError
from mpa.policies import features as F
from mpa.storage.checksums import read_zarr_array, write_zarr_array
from mpa.storage.names import check_name, inside

SHARDS = "shards"
MANIFEST = "manifest.json"
SETTINGS = "settings.json"
MANIFEST_FORMAT = "mpa-counterfactual/1"
SHARD_FORMAT = "mpa-counterfactual-shard/1"
COMMAND = "mpa counterfactual generate"
STATE_ARRAYS = ("images", "bev", "ego", "features")
# transition arrays: dtype and trailing shape (T: the horizon), also of an empty shard
TRANSITION_ARRAYS = {
    "state": (np.int64, ()),
    "plan": (np.float32, (F.HORIZON, 2)),
    "base_plan": (np.float32, (F.HORIZON, 2)),
    "mode": (np.int16, (2,)),
    "rewards": (np.float32, ("T", 4)),
    "returns": (np.float32, (4,)),
    "best": (np.float32, (F.HORIZON, 2)),
    "collided": (np.bool_, ()),
    "done": (np.bool_, ()),
    "depth": (np.int16, ()),
    "frame": (np.int32, ()),
}
COUNT_KEYS = ("transitions", "states", "rejected_lateral", "rejected_reward", "collided")
_ARRAY_NAMES = "|".join(STATE_ARRAYS + tuple(TRANSITION_ARRAYS))
_SHARD_FILE = re.compile(
    rf"zarr\.json|(states|transitions)/zarr\.json|(states|transitions)/({_ARRAY_NAMES})/(zarr\.json|c(/\d+)+)"
)
REGENERATE = f"regenerate it: rerun `{COMMAND}` with the same --out and settings"


# --- shards on disk --------------------------------------------------------------------------


def group_attrs(folder: Path) -> dict | None:
    """The attributes of the zarr group at ``folder`` (read as JSON), or None."""
    try:
        meta = json.loads((folder / "zarr.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    if not isinstance(meta, dict) or meta.get("node_type") != "group" or not isinstance(meta.get("attributes"), dict):
        return None
    return meta["attributes"]


def is_shard(folder: Path) -> bool:
    """A shard this command wrote (our format marker, or a shard from before the marker)."""
    attrs = group_attrs(folder)
    if attrs is None:
        return False
    legacy = "format" not in attrs and {"scene", "counts", "config"} <= set(attrs)
    return attrs.get("format") == SHARD_FORMAT or legacy


def is_shard_file(rel: str) -> bool:
    return _SHARD_FILE.fullmatch(rel) is not None


def check_counts(counts: object, path: object, field: str) -> dict:
    if not isinstance(counts, dict):
        raise FormatError(path, field, f"expected an object of counts, got {type(counts).__name__}")
    for k in COUNT_KEYS:
        v = counts.get(k)
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise FormatError(path, f"{field}.{k}", f"expected a non-negative integer, got {v!r}")
    per_mode = counts.get("per_mode", {})
    if not isinstance(per_mode, dict) or not all(
        isinstance(v, int) and not isinstance(v, bool) for v in per_mode.values()
    ):
        raise FormatError(path, f"{field}.per_mode", "expected an object of integer counts")
    return counts


def shard_path(out: str | Path, sid: str) -> Path:
    """The folder of scene ``sid``'s shard inside ``out`` (a safe name, never outside ``out``)."""
    out = Path(out)
    check_name(sid, "scene id")
    return inside(out, out / SHARDS / sid)


def read_shard(out: str | Path, sid: str, names: tuple[str, ...] | None = None) -> tuple[dict, dict]:
    """(attrs, arrays) of the shard of scene ``sid``, every array verified against its recorded
    shape, dtype, chunk count and checksum (a FormatError naming the shard and array otherwise).

    ``names``: the arrays to read (``"states/ego"``, ``"transitions/plan"``, ...; all by default)."""
    import zarr

    path = Path(out) / SHARDS / check_name(sid, "shard (scene id)", Path(out) / MANIFEST, "shards")
    if not (path / "zarr.json").is_file():
        raise FormatError(path, None, f"shard missing (the manifest lists it); {REGENERATE}")
    try:
        root = zarr.open_group(str(path), mode="r")
        attrs = dict(root.attrs)
    except Exception as exc:
        raise FormatError(path, None, f"not a readable zarr group ({type(exc).__name__}: {exc})") from exc
    if "format" not in attrs and "arrays" not in attrs:
        raise FormatError(
            path, "arrays", f"no checksums recorded: the shard was written before shards were verified; {REGENERATE}"
        )
    if attrs.get("format") != SHARD_FORMAT:
        raise FormatError(path, "format", f"expected {SHARD_FORMAT!r}, got {attrs.get('format')!r}")
    records = attrs.get("arrays")
    if not isinstance(records, dict):
        raise FormatError(path, "arrays", f"no checksums recorded (got {type(records).__name__}); {REGENERATE}")
    if attrs.get("scene") != sid:
        raise FormatError(path, "scene", f"the shard holds scene {attrs.get('scene')!r}, but is listed as {sid!r}")
    check_counts(attrs.get("counts"), path, "counts")
    if not isinstance(attrs.get("config"), dict):
        raise FormatError(path, "config", "missing or not an object")
    wanted = names or tuple(f"states/{k}" for k in STATE_ARRAYS) + tuple(f"transitions/{k}" for k in TRANSITION_ARRAYS)
    arrays = {}
    for name in wanted:
        if name not in records:
            raise FormatError(path, f"arrays.{name}", f"no checksum recorded for this array; {REGENERATE}")
        try:
            arrays[name] = read_zarr_array(root, name, records[name], path)
        except FormatError as exc:
            raise FormatError(exc.path, exc.field, f"{exc.problem}; {REGENERATE}") from exc
    _check_shard_arrays(arrays, attrs, path)
    return attrs, arrays


def _check_shard_arrays(arrays: dict, attrs: dict, path: Path) -> None:
    """Lengths and indices agree (the data matches its checksums; this guards the records)."""
    n_states = {len(v) for k, v in arrays.items() if k.startswith("states/")}
    n_trans = {len(v) for k, v in arrays.items() if k.startswith("transitions/")}
    if len(n_states) > 1 or len(n_trans) > 1:
        raise FormatError(path, "arrays", "arrays of the shard differ in length")
    counts = attrs["counts"]
    if n_trans and counts["transitions"] != next(iter(n_trans)):
        raise FormatError(path, "counts.transitions", f"{counts['transitions']} but the arrays hold {n_trans.pop()}")
    if n_states and counts["states"] != next(iter(n_states)):
        raise FormatError(path, "counts.states", f"{counts['states']} but the arrays hold {n_states.pop()}")
    state = arrays.get("transitions/state")
    if state is not None and len(state) and (state.min() < 0 or state.max() >= counts["states"]):
        raise FormatError(path, "transitions/state", f"state indices outside 0..{counts['states'] - 1}")
    for name, ndim in (("transitions/mode", 2), ("transitions/returns", 2), ("transitions/plan", 3), ("states/ego", 2)):
        if name in arrays and arrays[name].ndim != ndim:
            raise FormatError(path, name, f"expected {ndim} dimensions, got shape {arrays[name].shape}")
    mode = arrays.get("transitions/mode")
    if mode is not None and len(mode) and (mode.shape[1] != 2 or mode.min() < 0):
        raise FormatError(path, "transitions/mode", "expected (rotation, scale) labels >= 0")


def write_shard(tmp: Path, states: dict, trans: dict, attrs: dict) -> None:
    import zarr

    root = zarr.open_group(str(tmp), mode="w")
    sg, tg = root.create_group("states"), root.create_group("transitions")
    records = {}
    for k, v in states.items():
        records[f"states/{k}"] = write_zarr_array(sg, k, np.stack(v), 64)
    horizon = attrs["config"]["horizon"]
    for k, (dtype, tail) in TRANSITION_ARRAYS.items():
        v = trans[k]
        tail = tuple(horizon if d == "T" else d for d in tail)
        arr = np.concatenate(v) if v else np.zeros((0, *tail), dtype)
        records[f"transitions/{k}"] = write_zarr_array(tg, k, arr, 1024)
    root.attrs.update({**attrs, "arrays": records})


def load_manifest(out: str | Path) -> dict:
    """The validated manifest of a counterfactual dataset (a FormatError naming the field)."""
    path = Path(out) / MANIFEST
    if not path.is_file():
        raise FormatError(path, None, "missing: not a counterfactual dataset (or generation did not finish)")
    try:
        m = json.loads(path.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise FormatError(path, None, f"not a JSON manifest ({exc})") from exc
    except OSError as exc:
        raise FormatError(path, None, f"unreadable ({exc})") from exc
    if not isinstance(m, dict):
        raise FormatError(path, None, f"expected a JSON object, got {type(m).__name__}")
    if m.get("format") != MANIFEST_FORMAT:
        raise FormatError(path, "format", f"expected {MANIFEST_FORMAT!r}, got {m.get('format')!r}")
    shards = m.get("shards")
    if not isinstance(shards, dict):
        raise FormatError(path, "shards", f"expected an object of scene id -> counts, got {type(shards).__name__}")
    for sid, entry in shards.items():
        check_name(sid, "shard (scene id)", path, "shards")
        check_counts(entry, path, f"shards.{sid}")
        if "scene_dir" in entry and not isinstance(entry["scene_dir"], str):
            raise FormatError(
                path, f"shards.{sid}.scene_dir", f"expected a path, got {type(entry['scene_dir']).__name__}"
            )
    total = m.get("transitions")
    if isinstance(total, bool) or not isinstance(total, int) or total < 0:
        raise FormatError(path, "transitions", f"expected a non-negative integer, got {total!r}")
    if total != sum(e["transitions"] for e in shards.values()):
        raise FormatError(path, "transitions", f"{total} differs from the sum over the shards")
    if not isinstance(m.get("config"), dict):
        raise FormatError(path, "config", "missing or not an object")
    return m


def content_fingerprint(out: str | Path) -> dict:
    """{"content_sha256", "transitions", "shards", "shards_sha256"} of a finished dataset: the
    SHA-256 over its settings and every shard's array checksums (as recorded when written), in
    scene order, and each shard's :func:`shard_digest`. Unlike
    the manifest's hash it does not depend on where the data or the scenes lie, so a dataset
    generated again on another machine can be compared with the one a model was trained on.
    Reads only the shards' metadata (a FormatError naming the shard if it holds no checksums)."""
    out = Path(out)
    m = load_manifest(out)
    h = hashlib.sha256(json.dumps(m["config"], sort_keys=True).encode())
    per_shard = {}
    for sid in sorted(m["shards"]):
        digests = _array_digests(shard_path(out, sid))
        for name, digest in digests:
            h.update(f"{sid} {name} {digest}\n".encode())
        per_shard[sid] = _digest_of(digests)
    return {
        "content_sha256": h.hexdigest(),
        "transitions": m["transitions"],
        "shards": len(m["shards"]),
        "shards_sha256": per_shard,  # which scenes differ, when two datasets do
    }


def _array_digests(path: Path) -> list[tuple[str, str]]:
    """(array name, SHA-256) of every array of the shard at ``path``, as recorded when written."""
    records = (group_attrs(path) or {}).get("arrays")
    if not isinstance(records, dict):
        raise FormatError(path, "arrays", f"no checksums recorded; {REGENERATE}")
    out = []
    for name in sorted(records):
        digest = records[name].get("sha256") if isinstance(records[name], dict) else None
        if not isinstance(digest, str):
            raise FormatError(path, f"arrays.{name}.sha256", f"missing; {REGENERATE}")
        out.append((name, digest))
    return out


def _digest_of(digests: list[tuple[str, str]]) -> str:
    return hashlib.sha256("".join(f"{name} {digest}\n" for name, digest in digests).encode()).hexdigest()


def shard_digest(path: Path) -> str:
    """The SHA-256 of a shard's content (over its arrays' recorded checksums): the same for the
    same arrays wherever the shard lies."""
    return _digest_of(_array_digests(path))


def load_shards(out: str | Path) -> dict[str, np.ndarray]:
    """All shards concatenated (transition state indices made global), each verified."""
    out = Path(out)
    m = load_manifest(out)
    data: dict[str, list] = {}
    offset = 0
    horizons = set()
    for sid, entry in m["shards"].items():
        attrs, arrays = read_shard(out, sid)
        if attrs["counts"]["transitions"] != entry["transitions"]:
            raise FormatError(
                out / MANIFEST,
                f"shards.{sid}.transitions",
                f"{entry['transitions']} but the shard holds {attrs['counts']['transitions']}",
            )
        horizons.add(arrays["transitions/rewards"].shape[1:])
        if len(horizons) > 1:
            raise FormatError(out / SHARDS / sid, "transitions/rewards", "a horizon T other than the other shards'")
        for k in STATE_ARRAYS:
            data.setdefault(f"state_{k}", []).append(arrays[f"states/{k}"])
        for k in TRANSITION_ARRAYS:
            arr = arrays[f"transitions/{k}"]
            data.setdefault(k, []).append(arr + offset if k == "state" else arr)
        offset += attrs["counts"]["states"]
    if not data:
        raise FormatError(out / MANIFEST, "shards", "lists no shard")
    return {k: np.concatenate(v) for k, v in data.items()}


class TransitionDataset:
    """A torch ``Dataset`` of transitions: state images / BEV / ego features with the
    candidate, its mode, per-principle returns, the best candidate a* and flags."""

    def __init__(self, out: str | Path, exclude_collided: bool = False):
        self.data = load_shards(out)
        idx = np.arange(len(self.data["state"]))
        if exclude_collided:  # the adapter's data (paper appendix)
            idx = idx[~self.data["collided"]]
        self.index = idx

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict:
        import torch

        k = int(self.index[i])
        s = int(self.data["state"][k])
        d = self.data
        return {
            "images": torch.as_tensor(d["state_images"][s]),
            "bev": torch.as_tensor(d["state_bev"][s]),
            "ego": torch.as_tensor(d["state_features"][s]),
            "plan": torch.as_tensor(d["plan"][k]),
            "base_plan": torch.as_tensor(d["base_plan"][k]),
            "best": torch.as_tensor(d["best"][k]),
            "mode": torch.as_tensor(d["mode"][k].astype(np.int64)),
            "returns": torch.as_tensor(d["returns"][k]),
            "collided": bool(d["collided"][k]),
            "done": bool(d["done"][k]),
        }
