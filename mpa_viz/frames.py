"""What the viewer draws for one step, from a live driver or a recorded episode."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mpa.errors import FormatError
from mpa.geometry import ego_to_world
from mpa.metrics.hugsim import plan_comfort
from mpa.metrics.running import prefix_results
from mpa.records.episode import RECORD_ARRAYS, RECORD_JSON, EpisodeRecord, RecordArrays
from mpa.sim.rewards import PRINCIPLE_NAMES, PrincipleWeights


@dataclass
class Frame:
    """One step. Boxes are [x, y, z, w, l, h, yaw]; plans in the world frame with the ego
    position first: base (H+1, 2), candidates (K, H+1, 2); q (K, 4) per principle; totals (K,)
    weighted with ``weights`` (4,: the sliders' weights times the agent's own multipliers and
    switches, so totals = q @ weights); chosen: index of the executed candidate (-1 = the base
    plan). For a learned selector (MPA) q is the learned Q and q_true (K, 4) the simulator's
    (oracle) Q of the same candidates, when computed; oracle_totals weighs q_true like totals."""

    step: int
    time: float
    ego_box: np.ndarray
    agent_boxes: np.ndarray
    agent_valid: np.ndarray
    agent_names: list[str]
    base_world: np.ndarray
    candidates_world: np.ndarray
    q: np.ndarray
    totals: np.ndarray
    chosen: int
    trail: np.ndarray  # (T, 2) past ego positions
    metrics: dict[str, float] = field(default_factory=dict)
    q_true: np.ndarray | None = None
    oracle_totals: np.ndarray | None = None
    weights: np.ndarray | None = None
    comfortable: np.ndarray | None = None  # (K,) bool: the candidate passes HUGSIM's comfort checks

    def contributions(self, index: int, oracle: bool = False) -> dict[str, float]:
        """Candidate ``index``'s weighted principle terms w_i * Q_i (they sum to its total);
        {} without weights or such a candidate."""
        q = self.q_true if oracle else self.q
        if self.weights is None or q is None or not 0 <= index < len(q):
            return {}
        return {name: float(v) for name, v in zip(PRINCIPLE_NAMES, q[index] * self.weights)}

    @property
    def best(self) -> int:
        """The candidate with the largest weighted total (-1 without candidates)."""
        return int(np.argmax(self.totals)) if len(self.totals) else -1

    @property
    def oracle_best(self) -> int:
        """The candidate the simulator's Q would choose (-1 when not computed)."""
        return int(np.argmax(self.oracle_totals)) if self.oracle_totals is not None and len(self.oracle_totals) else -1

    @property
    def disagrees(self) -> bool:
        """The learned choice differs from the oracle's (only for learned selectors)."""
        return self.q_true is not None and self.chosen >= 0 and 0 <= self.oracle_best != self.chosen

    def oracle_breakdown(self, index: int) -> dict[str, float]:
        if self.q_true is None or not 0 <= index < len(self.q_true):
            return {}
        out = {name: float(v) for name, v in zip(PRINCIPLE_NAMES, self.q_true[index])}
        out["total"] = float(self.oracle_totals[index])
        return out

    def breakdown(self, index: int) -> dict[str, float]:
        """Per-principle values of candidate ``index`` plus its weighted total."""
        if index < 0 or index >= len(self.q):
            return {}
        out = {name: float(v) for name, v in zip(PRINCIPLE_NAMES, self.q[index])}
        out["total"] = float(self.totals[index])
        return out


def world_plan(plan: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(..., H, 2) ego-frame plans -> (..., H+1, 2) world polylines starting at the ego."""
    plan = np.asarray(plan, float)
    if plan.size == 0:
        return np.zeros((*plan.shape[:-2], 0, 2))
    flat = plan.reshape(-1, *plan.shape[-2:])
    world = ego_to_world(flat, np.broadcast_to(pose[:3], (len(flat), 3)))
    start = np.broadcast_to(pose[:2], (len(flat), 1, 2))
    return np.concatenate([start, world], 1).reshape(*plan.shape[:-2], plan.shape[-2] + 1, 2)


# array -> the shape it must have: T steps, A agents, K candidates, H / P plan points ("" any size);
# "finite": every value must be finite (candidate arrays may hold NaN: those candidates are skipped)
_SHAPES = {
    "timestamps": (("T",), True),
    "ego_state": (("T", "3+"), True),
    "ego_box": (("T", 7), True),
    "agent_boxes": (("T", "A", 7), False),
    "agent_valid": (("T", "A"), True),
    "plan": (("T", "H", 2), True),
    "candidates": (("T", "K", "P", 2), False),
    "candidate_q": (("T", "K", 4), False),
    "chosen": (("T",), True),
    "rc": (("T",), True),
    "frame_metrics": (("T", 5), True),
}


def check_record(record: EpisodeRecord, folder: str | Path | None = None) -> None:
    """What the replay reads of a record, checked up front: a FormatError naming the file and
    field instead of a TypeError / IndexError in the middle of drawing."""
    base = Path(folder) if folder is not None else Path("<record>")
    jpath, apath = base / RECORD_JSON, base / RECORD_ARRAYS
    meta = record.meta
    if not isinstance(meta, dict):
        raise FormatError(jpath, None, f"must hold a JSON object, not {type(meta).__name__}")
    sel = meta.get("selection", {})
    if not isinstance(sel, dict):
        raise FormatError(jpath, "selection", f"must be an object, not {type(sel).__name__}")
    scale = sel.get("agent_weight_scale", [1.0] * 4)
    if (
        not isinstance(scale, list)
        or len(scale) != 4
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) for v in scale)
    ):
        raise FormatError(jpath, "selection.agent_weight_scale", "must be 4 finite numbers")
    arrays = record.arrays
    if not isinstance(arrays, RecordArrays):
        raise FormatError(apath, None, "no arrays")
    sizes: dict[str, int] = {}
    for key, (shape, finite) in _SHAPES.items():
        a = getattr(arrays, key)
        if not isinstance(a, np.ndarray):
            raise FormatError(apath, key, f"expected an array, got {type(a).__name__}")
        if not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
            raise FormatError(apath, key, f"must be numeric, not {a.dtype}")
        if a.ndim != len(shape):
            raise FormatError(apath, key, f"must have {len(shape)} dimensions, not shape {a.shape}")
        for dim, want in zip(a.shape, shape):
            if isinstance(want, int) and dim != want:
                raise FormatError(apath, key, f"shape {a.shape} is not {shape}")
            if want == "3+" and dim < 3:
                raise FormatError(apath, key, f"shape {a.shape}: at least 3 columns")
            if isinstance(want, str) and want.isalpha() and sizes.setdefault(want, dim) != dim:
                raise FormatError(apath, key, f"shape {a.shape}: {want} = {dim}, elsewhere {sizes[want]}")
        if finite and not np.isfinite(a).all():
            raise FormatError(apath, key, "holds NaN or infinite values")
    if sizes["T"] < 1:
        raise FormatError(apath, "timestamps", "no steps")
    valid = arrays.agent_valid.astype(bool)
    if not np.isfinite(arrays.agent_boxes[valid]).all():
        raise FormatError(apath, "agent_boxes", "NaN or infinite boxes of valid agents")
    chosen = arrays.chosen
    if (chosen != np.round(chosen)).any() or (chosen < -1).any() or (chosen >= sizes["K"]).any():
        raise FormatError(apath, "chosen", f"must be candidate indices in -1..{sizes['K'] - 1}")
    qt = arrays.candidate_q_true
    if not isinstance(qt, np.ndarray) or qt.shape != arrays.candidate_q.shape:
        want = arrays.candidate_q.shape
        raise FormatError(apath, "candidate_q_true", f"must have the shape of candidate_q {want}")
    names = record.agent_names
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise FormatError(jpath, "agent_names", "must be a list of strings")
    if len(names) != sizes["A"]:
        raise FormatError(jpath, "agent_names", f"{len(names)} names for {sizes['A']} agents")


class ReplayIndex:
    """Random access to the frames of a recorded episode (scrubbing is O(1) per frame). The
    record is checked first (:func:`check_record`); ``folder`` names it in errors."""

    def __init__(self, record: EpisodeRecord, folder: str | Path | None = None):
        check_record(record, folder)
        self.record = record
        a = record.arrays
        self.n = record.num_steps
        self.pose = a.ego_state[:, :3].astype(float)
        self.times = a.timestamps.astype(float)
        # the running metrics shown at frame i: ``mpa score`` of the first i + 1 frames (HUGSIM's
        # scores of that prefix, where the last plans' look-ahead stops at frame i), in one pass
        self.running = prefix_results(record.to_scoring())
        # the recorded agent's own weight multipliers: totals re-ranked as the agent ranked them
        scale = record.meta.get("selection", {}).get("agent_weight_scale", [1.0] * 4)
        self.weight_scale = np.asarray(scale, float)

    def __len__(self) -> int:
        return self.n

    def frame_at_time(self, t: float) -> int:
        return int(np.clip(np.searchsorted(self.times, t + 1e-9, side="right") - 1, 0, self.n - 1))

    def frame(self, i: int, weights=None, enabled=None) -> Frame:
        if not 0 <= i < self.n:
            raise IndexError(f"frame {i} outside 0..{self.n - 1}")
        a = self.record.arrays
        q = a.candidate_q[i].astype(float)
        cand = a.candidates[i].astype(float)
        valid_k = np.isfinite(q).all(-1) & np.isfinite(cand).all((-1, -2)) & (np.abs(cand).sum((-1, -2)) > 0)
        q = q[valid_k]
        chosen = int(a.chosen[i])  # an index of all K candidates -> of the valid ones drawn
        chosen = int(valid_k[:chosen].sum()) if chosen >= 0 and valid_k[chosen] else -1
        w = PrincipleWeights().as_array() if weights is None else np.asarray(weights, float)
        w = w * self.weight_scale
        e = np.ones(4) if enabled is None else np.asarray(enabled, float)
        q_true = a.candidate_q_true[i][valid_k].astype(float)
        learned = len(q_true) and np.isfinite(q_true).all() and not np.allclose(q_true, q)
        q_true = q_true if learned else None
        metrics = dict(self.running[i])
        weights = w * e
        return Frame(
            step=i,
            time=float(self.times[i]),
            ego_box=a.ego_box[i],
            agent_boxes=a.agent_boxes[i],
            agent_valid=a.agent_valid[i].astype(bool),
            agent_names=self.record.agent_names,
            base_world=world_plan(a.plan[i], self.pose[i]),
            candidates_world=world_plan(cand[valid_k], self.pose[i]),
            q=q,
            totals=q @ weights,
            chosen=chosen,
            trail=self.pose[: i + 1, :2],
            metrics=metrics,
            q_true=q_true,
            oracle_totals=None if q_true is None else q_true @ weights,
            weights=weights,
            comfortable=plan_comfort(cand[valid_k], float(self.record.meta.get("plan_dt", 0.5))).all(-1),
        )

    def disagreements(self, weights=None, enabled=None) -> list[int]:
        """Steps where a learned selector's choice differs from the oracle's choice."""
        return [i for i in range(self.n) if self.frame(i, weights, enabled).disagrees]
