"""HUGSIM's scores of a growing episode, one frame at a time, at a cost per frame that does not
grow with the episode.

``RunningScore.add`` takes the per-frame inputs a ``ScoringEpisode`` holds; after N frames
``result()`` equals ``score_episode(<the first N frames>).as_dict()`` float for float.

What depends on later frames: a frame's plan is checked against the object boxes of the
recorded frames at t, t + dt, ... (HUGSIM's timestamp walk, ``walk_frames``), so its NC and
TTC (and nothing else) read frames up to one plan horizon ahead. In a prefix the walk simply
stops at the last recorded frame, which is what ``score_episode`` of that prefix scores; here a
frame stays *pending* with those provisional sub-metrics until no later frame can change its
walk (every point it walked to, and its first miss, lies inside the recorded frames), and is
re-scored only on the steps where its walk reaches a new frame. The pending frames are those
less than one plan horizon old, so each ``add`` costs a bounded amount of work. DAC and COM read
only the frame itself and the static ground; they are scored with the rest of the frame on the
steps it is (re-)scored.

Exactness: every sub-metric is computed by the same functions ``score_episode`` uses, frame by
frame (they are elementwise over frames). The means of NC, DAC, TTC and COM are kept as running
sums: the values are in {0, 0.5, 1}, so the sums are exact in any order and sum / N is the
same float as ``mean``. HDScore's mean of frame scores (fractions such as 5/7) is numpy's
pairwise sum, whose rounding depends on the order of the whole array; ``result()`` takes that
mean over the stored frame scores (one vectorized pass over N floats: 5 us at 1,000 frames,
27 us at 100,000), the one step that is O(N), kept for float-for-float equality.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numba
import numpy as np

from mpa._points_kernel import PointGrid
from mpa.errors import FormatError
from mpa.metrics.episode import ScoringEpisode
from mpa.metrics.hugsim import (
    WALK_TOLERANCE,
    EpisodeScore,
    PreparedFrames,
    ScoreConfig,
    SubMetric,
    frame_scores,
    frame_values,
    ground_grid,
    plan_points,
    walk_frames,
    walk_targets,
)


@contextmanager
def _serial_kernels() -> Iterator[None]:
    """Run the point kernels on the calling thread only (numba's thread count is per thread):
    a step scores a few dozen boxes, too few to gain from threads, and a parallel region on a
    busy machine waits for its slowest worker (measured: 5-10 ms a step instead of 0.5 ms)."""
    saved = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        yield
    finally:
        numba.set_num_threads(saved)


class _Growing:
    """An array that grows along its first axis at amortized O(1) per row."""

    def __init__(self, shape: tuple[int, ...], dtype):
        self.data = np.zeros((16, *shape), dtype)
        self.n = 0

    def append(self, row) -> int:
        if self.n == len(self.data):
            self.data = np.concatenate([self.data, np.zeros_like(self.data)])
        self.data[self.n] = row
        self.n += 1
        return self.n - 1

    @property
    def view(self) -> np.ndarray:
        return self.data[: self.n]


class _Objects:
    """The object boxes of a few recorded frames, as ``_collides`` reads them from an episode."""

    def __init__(self, frames: list[tuple[np.ndarray, np.ndarray, np.ndarray]]):
        n = max(len(b) for b, _, _ in frames)
        self.obj_boxes = np.zeros((len(frames), n, 7))
        self.obj_valid = np.zeros((len(frames), n), bool)
        self.obj_is_car = np.zeros((len(frames), n), bool)
        for i, (b, v, c) in enumerate(frames):  # padded rows stay invalid, as in ScoringEpisode
            self.obj_boxes[i, : len(b)], self.obj_valid[i, : len(b)], self.obj_is_car[i, : len(b)] = b, v, c


class _Pending:
    """A scored frame whose walk may still reach later frames."""

    __slots__ = ("slot", "traj", "mask", "ego", "dt", "targets", "obs")

    def __init__(self, slot, traj, mask, ego, dt, targets):
        self.slot, self.traj, self.mask, self.ego, self.dt, self.targets = slot, traj, mask, ego, dt, targets
        self.obs: np.ndarray | None = None


def _pad(rows: list[np.ndarray], width: int, fill=0) -> np.ndarray:
    out = np.full((len(rows), width, *rows[0].shape[1:]), fill, dtype=rows[0].dtype)
    for i, r in enumerate(rows):
        out[i, : len(r)] = r
    return out


class RunningScore:
    """HUGSIM's six numbers of the frames added so far. ``ground_xy`` (G, 2) and ``scene_xyz``
    (S, 3) are the episode's static points (``ScoringEpisode.ground_xy`` / ``scene_xyz``)."""

    def __init__(self, ground_xy: np.ndarray, scene_xyz: np.ndarray, cfg: ScoreConfig = ScoreConfig()):
        self.cfg = cfg
        self.source = "<running>"
        ground = np.asarray(ground_xy, np.float64)
        scene = np.asarray(scene_xyz, np.float64)
        if ground.ndim != 2 or ground.shape[1] != 2:
            raise FormatError(self.source, "ground points", f"expected (G, 2), got {ground.shape}")
        if scene.ndim != 2 or scene.shape[1] != 3:
            raise FormatError(self.source, "scene points", f"expected (S, 3), got {scene.shape}")
        self._ground_grid = ground_grid(ground)
        self._scene_grid = PointGrid.build(scene)
        self._ts = _Growing((), np.float64)
        self._objects: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # per recorded frame
        self._values = _Growing((len(SubMetric),), np.float64)  # per scored frame
        self._scores = _Growing((), np.float64)
        self._index = _Growing((), np.int64)  # the scored frames' indices among all frames
        self._sums = np.zeros(len(SubMetric))
        self._rc = -np.inf
        self._pending: list[_Pending] = []

    @property
    def num_frames(self) -> int:
        return self._ts.n

    @property
    def num_pending(self) -> int:
        """Scored frames whose NC / TTC a later frame may still change."""
        return len(self._pending)

    def add(
        self,
        timestamp: float,
        ego_box: np.ndarray,
        obj_boxes: np.ndarray,
        obj_valid: np.ndarray,
        obj_is_car: np.ndarray,
        plan: np.ndarray,
        plan_len: int,
        plan_dt: float,
        rc: float,
        is_key_frame: bool = True,
    ) -> None:
        """One frame, as one row of a ScoringEpisode: ego_box (7,), obj_boxes (N, 7),
        obj_valid / obj_is_car (N,), plan (P, 3) world-frame (x, y, yaw) with plan_len valid."""
        i = self._ts.n
        where = f"frames[{i}]"
        t = float(timestamp)
        ego = np.asarray(ego_box, np.float64)
        boxes = np.asarray(obj_boxes, np.float64).reshape(-1, 7)
        valid = np.asarray(obj_valid).astype(bool).reshape(-1)
        car = np.asarray(obj_is_car).astype(bool).reshape(-1)
        plan = np.asarray(plan, np.float64).reshape(-1, 3)
        plan_len, plan_dt, rc = int(plan_len), float(plan_dt), float(rc)
        if ego.shape != (7,) or len(valid) != len(boxes) or len(car) != len(boxes):
            raise FormatError(self.source, where, "ego_box must be (7,), obj_valid / obj_is_car one per box")
        if not (np.isfinite(t) and np.isfinite(ego).all() and np.isfinite(plan_dt) and np.isfinite(rc)):
            raise FormatError(self.source, where, "time, ego_box, plan timestep and rc must be finite")
        if not np.isfinite(plan[:plan_len]).all() or not np.isfinite(boxes[valid]).all():
            raise FormatError(self.source, where, "plan or object boxes hold NaN or inf")
        if i and t <= self._ts.data[i - 1]:
            raise FormatError(self.source, f"{where}.time_stamp", "timestamps must strictly increase")
        if plan_dt <= 0:
            raise FormatError(self.source, f"{where}.planned_traj.timestep", "must be positive")
        self._ts.append(t)
        self._objects.append((boxes, valid, car))
        self._rc = max(self._rc, rc)
        if is_key_frame and plan_len >= 2:
            slot = self._index.append(i)
            self._values.append(np.ones(len(SubMetric)))  # replaced below (scored as pending)
            self._sums += 1.0
            self._scores.append(0.0)
            traj, mask = plan_points(ego[None], plan[None], np.array([plan_len]), self.cfg)
            targets = walk_targets(np.array([t]), np.array([plan_dt]), traj.shape[1])
            self._pending.append(_Pending(slot, traj[0], mask[0], ego, plan_dt, targets[0]))
        self._update_pending()

    def add_frame(self, ep: ScoringEpisode, i: int) -> None:
        """Frame ``i`` of ``ep``."""
        self.add(
            ep.timestamps[i],
            ep.ego_box[i],
            ep.obj_boxes[i],
            ep.obj_valid[i],
            ep.obj_is_car[i],
            ep.plan[i],
            ep.plan_len[i],
            ep.plan_dt[i],
            ep.rc[i],
            bool(ep.is_key_frame[i]),
        )

    def _update_pending(self) -> None:
        if not self._pending:
            return
        ts = self._ts.view
        n = len(ts)
        width = max(len(p.targets) for p in self._pending)
        targets = _pad([p.targets for p in self._pending], width, np.inf)
        mask = _pad([p.mask for p in self._pending], width, False)
        obs = walk_frames(ts, targets, mask)
        # settled: no later frame can change the walk. A point's match can only change while its
        # target is beyond the last recorded time (searchsorted would land past the prefix); the
        # points that matter are the walked ones up to and including the first miss.
        pos = np.searchsorted(ts, targets - WALK_TOLERANCE)
        hit = (np.abs(ts[np.minimum(pos, n - 1)] - targets) < WALK_TOLERANCE) & mask
        walked = np.cumprod(np.concatenate([np.ones((len(hit), 1), bool), hit[:, :-1]], 1), axis=1).astype(bool)
        settled = ~(walked & mask & (pos >= n)).any(1)
        changed = []
        for j, p in enumerate(self._pending):
            o = obs[j, : len(p.targets)]
            if p.obs is None or not np.array_equal(o, p.obs):
                p.obs = o
                changed.append(p)
        if changed:
            self._score(changed)
        self._pending = [p for j, p in enumerate(self._pending) if not settled[j]]

    def _score(self, frames: list[_Pending]) -> None:
        """(Re-)score pending frames with their current walks, in one batch."""
        width = max(len(p.targets) for p in frames)
        used = np.unique(np.concatenate([p.obs for p in frames]))
        local = [np.searchsorted(used, p.obs) for p in frames]
        pf = PreparedFrames(
            _pad([p.traj for p in frames], width),
            _pad([p.mask for p in frames], width, False),
            _pad(local, width),
            np.stack([p.ego for p in frames]),
            np.array([p.dt for p in frames]),
            _Objects([self._objects[k] for k in used]),
            np.array([self._index.data[p.slot] for p in frames]),
            self._scene_grid,
            ground_grid=self._ground_grid,
        )
        with _serial_kernels():
            values = frame_values(pf, self.cfg)
        scores = frame_scores(values, self.cfg)
        slots = np.array([p.slot for p in frames])
        self._sums += values.sum(0) - self._values.data[slots].sum(0)  # exact: values are in {0, 0.5, 1}
        self._values.data[slots] = values
        self._scores.data[slots] = scores

    # ------------------------------------------------------------------ results
    def score(self) -> EpisodeScore:
        """The EpisodeScore of the frames so far (views of the stored per-frame values)."""
        rc = float(min(self._rc, 1.0)) if self._ts.n else float("nan")
        return EpisodeScore(self._values.view, self._scores.view, self._index.view, rc)

    def result(self) -> dict[str, float]:
        """``score_episode(<frames so far>).as_dict()``, float for float ({} before any frame)."""
        if not self._ts.n:
            return {}
        f = self._values.n
        rc = float(min(self._rc, 1.0))
        means = self._sums / f if f else np.full(len(SubMetric), np.nan)
        hdscore = float(self._scores.view.mean() * rc) if f else float("nan")
        return {
            "rc": 100.0 * rc,
            "nc": 100.0 * float(means[SubMetric.NC]),
            "dac": 100.0 * float(means[SubMetric.DAC]),
            "ttc": 100.0 * float(means[SubMetric.TTC]),
            "com": 100.0 * float(means[SubMetric.COM]),
            "hdscore": 100.0 * hdscore,
        }


def prefix_results(ep: ScoringEpisode, cfg: ScoreConfig = ScoreConfig()) -> list[dict[str, float]]:
    """``score_episode(first_frames(ep, n)).as_dict()`` for n = 1..F, in one pass."""
    running = RunningScore(ep.ground_xy, ep.scene_xyz, cfg)
    out = []
    for i in range(ep.num_frames):
        running.add_frame(ep, i)
        out.append(running.result())
    return out


def first_frames(ep: ScoringEpisode, n: int) -> ScoringEpisode:
    """The episode's first ``n`` frames (what ``score_episode`` of a prefix scores)."""
    return ScoringEpisode(
        timestamps=ep.timestamps[:n],
        is_key_frame=ep.is_key_frame[:n],
        ego_box=ep.ego_box[:n],
        obj_boxes=ep.obj_boxes[:n],
        obj_valid=ep.obj_valid[:n],
        obj_is_car=ep.obj_is_car[:n],
        plan=ep.plan[:n],
        plan_len=ep.plan_len[:n],
        plan_dt=ep.plan_dt[:n],
        rc=ep.rc[:n],
        ground_xy=ep.ground_xy,
        scene_xyz=ep.scene_xyz,
        source=ep.source,
    )
