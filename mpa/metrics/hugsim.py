"""HUGSIM's ScoreCalculator, vectorized over frames, planned points and objects.

Each sub-metric is a small stateless function (prepared frames -> MetricResult with a
per-frame value and valid mask), looked up by name in ``METRICS``; ``ScoreConfig`` says
which to run and how they aggregate: multiplicative NC x DAC times the weighted mean of
TTC and COM (NAVSIM's PDM scorer shape), as in HUGSIM.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from mpa._points_kernel import PointGrid, cell_occupancy, count_in_boxes
from mpa.errors import FormatError
from mpa.geometry import Box, planar_boxes, planar_of, sat_overlap, world_to_ego
from mpa.metrics.episode import ScoringEpisode

OBJ_X, OBJ_Y, OBJ_Z, OBJ_W, OBJ_L, OBJ_H, OBJ_YAW = Box  # HUGSIM's box columns (mpa.geometry.Box)


class SubMetric(enum.IntEnum):
    NC = 0
    DAC = 1
    TTC = 2
    COM = 3


@dataclass(frozen=True)
class ComfortBounds:
    """HUGSIM's comfort boundaries. Some HUGSIM revisions compare the longitudinal
    acceleration with ``max_abs_lat_accel`` (4.89); the reference evaluator that produced
    tests/data/hugsim_episodes/*/expected.json uses 2.40, as documented. Set
    ``max_lon_accel=4.89`` to reproduce the other revisions."""

    max_abs_lat_accel: float = 4.89
    max_lon_accel: float = 2.40
    min_lon_accel: float = -4.05
    max_abs_yaw_accel: float = 1.93
    max_abs_lon_jerk: float = 8.37
    max_abs_yaw_rate: float = 0.95


@dataclass(frozen=True)
class ScoreConfig:
    metrics: tuple[str, ...] = ("nc", "dac", "ttc", "com")
    multiplicative: tuple[str, ...] = ("nc", "dac")
    weights: dict[str, float] = field(default_factory=lambda: {"ttc": 5.0, "com": 2.0})
    ttc_times: tuple[float, ...] = (0.5, 1.0)
    background_points: int = 100
    short_plan_distance: float = 1.0  # below this plan span every yaw becomes the current yaw
    dac_cells: tuple[int, int] = (2, 2)
    comfort: ComfortBounds = ComfortBounds()


@dataclass(frozen=True)
class MetricResult:
    value: np.ndarray  # (F,) per scored frame
    valid: np.ndarray  # (F,) bool


@dataclass(frozen=True)
class PreparedFrames:
    """Scored frames only. traj: (F, P, 3) current pose + plan; mask: (F, P) valid points;
    obs_frame: (F, P) index of the recorded frame whose boxes meet each point."""

    traj: np.ndarray
    mask: np.ndarray
    obs_frame: np.ndarray
    ego_box: np.ndarray
    dt: np.ndarray
    episode: ScoringEpisode
    frame_index: np.ndarray  # (F,) index in the episode
    scene_grid: PointGrid  # static points bucketed once for NC and TTC
    cache: dict = field(default_factory=dict)  # collision tests shared by NC and TTC
    ground_grid: PointGrid | None = None  # ground points bucketed for DAC (None: built from episode.ground_xy)


def plan_points(ego: np.ndarray, plan: np.ndarray, plan_len: np.ndarray, cfg: ScoreConfig):
    """(F, P+1, 3) current pose + plan and its (F, P+1) valid mask, of ego boxes (F, 7) and
    plans (F, P, 3) with plan_len valid points (each frame on its own)."""
    n_pts = plan.shape[1] + 1
    traj = np.concatenate([ego[:, None, [OBJ_X, OBJ_Y, OBJ_YAW]], plan], axis=1)
    length = plan_len + 1
    mask = np.arange(n_pts)[None] < length[:, None]
    traj = np.where(mask[..., None], traj, 0.0)
    last = traj[np.arange(len(traj)), length - 1, :2]
    short = np.linalg.norm(last - traj[:, 0, :2], axis=-1) < cfg.short_plan_distance
    traj[..., 2] = np.where(short[:, None], traj[:, :1, 2], traj[..., 2])
    return traj, mask


def walk_targets(t0: np.ndarray, dt: np.ndarray, n_pts: int) -> np.ndarray:
    """(F, n_pts) the times t, t+dt, ..., t+(n_pts-1)*dt each planned point is checked at."""
    k = np.arange(n_pts)
    return t0[:, None] + np.cumsum(np.where(k == 0, 0.0, 1.0)[None] * dt[:, None], axis=1)


WALK_TOLERANCE = 1e-5  # a recorded frame matches a target time within this many seconds


def walk_frames(timestamps: np.ndarray, targets: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(F, P) index of the recorded frame whose boxes meet each planned point (HUGSIM's
    timestamp walk): the walk stops at the first time no frame matches; later points reuse
    the last found frame."""
    tol = WALK_TOLERANCE
    k = np.arange(targets.shape[1])
    pos = np.clip(np.searchsorted(timestamps, targets - tol), 0, len(timestamps) - 1)
    hit = np.abs(timestamps[pos] - targets) < tol
    hit &= mask  # targets beyond planned_last_timestamp are never walked
    found = np.cumprod(hit, axis=1).astype(bool)
    count = found.sum(1)
    idx = np.minimum(k[None], count[:, None] - 1)
    return np.take_along_axis(pos, idx, axis=1)


def prepare(ep: ScoringEpisode, cfg: ScoreConfig) -> PreparedFrames:
    scored = np.flatnonzero(ep.is_key_frame & (ep.plan_len >= 2))
    ego = ep.ego_box[scored]
    traj, mask = plan_points(ego, ep.plan[scored], ep.plan_len[scored], cfg)
    # Boxes of the recorded frames at t, t+dt, ..., t+len*dt (HUGSIM's timestamp walk)
    dt = ep.plan_dt[scored]
    targets = walk_targets(ep.timestamps[scored], dt, traj.shape[1])
    obs_frame = walk_frames(ep.timestamps, targets, mask)
    return PreparedFrames(traj, mask, obs_frame, ego, dt, ep, scored, PointGrid.build(ep.scene_xyz))


def _collides(pf: PreparedFrames, traj: np.ndarray, cfg: ScoreConfig) -> np.ndarray:
    """(F, P) whether the ego box at each planned point hits a car box or the background."""
    ep = pf.episode
    ego = pf.ego_box
    f, p = traj.shape[:2]
    # broad phase on centre distances, exact separating-axis test on the close pairs only
    obj = ep.obj_boxes
    cars = (ep.obj_valid & ep.obj_is_car)[pf.obs_frame] & pf.mask[..., None]  # (F, P, N)
    r_obj = 0.5 * np.hypot(obj[..., OBJ_W], obj[..., OBJ_L])[pf.obs_frame]
    r_ego = 0.5 * np.hypot(ego[:, OBJ_W], ego[:, OBJ_L])[:, None, None]
    dx = obj[..., OBJ_X][pf.obs_frame] - traj[..., 0, None]
    dy = obj[..., OBJ_Y][pf.obs_frame] - traj[..., 1, None]
    fi, pi, ni = np.nonzero(cars & (dx * dx + dy * dy <= (r_ego + r_obj) ** 2 + 1e-9))
    hit_car = np.zeros((f, p), bool)
    if len(fi):
        e5 = planar_boxes(traj[fi, pi, 0], traj[fi, pi, 1], traj[fi, pi, 2], ego[fi, OBJ_L], ego[fi, OBJ_W])
        o = obj[pf.obs_frame[fi, pi], ni]
        o5 = planar_of(o)
        exact = sat_overlap(e5, o5)
        hit_car[fi[exact], pi[exact]] = True
    boxes3d = np.stack(
        [
            traj[..., 0],
            traj[..., 1],
            np.repeat(ego[:, None, OBJ_Z], p, 1),
            np.repeat(ego[:, None, OBJ_W], p, 1),
            np.repeat(ego[:, None, OBJ_L], p, 1),
            np.repeat(ego[:, None, OBJ_H], p, 1),
            traj[..., 2],
        ],
        -1,
    )
    flat = boxes3d[pf.mask]
    counts = np.zeros((f, p), dtype=np.int64)
    counts[pf.mask] = count_in_boxes(pf.scene_grid, flat)
    return (hit_car | (counts > cfg.background_points)) & pf.mask


def _collisions_by_shift(pf: PreparedFrames, cfg: ScoreConfig) -> dict[float, np.ndarray]:
    """(F, P) collision masks of the plan shifted by velocity x t, t in {0} + ttc_times, all
    tested in one batched call (NC uses t = 0, TTC the others)."""
    if "shifts" not in pf.cache:
        shifts = (0.0, *cfg.ttc_times)
        vel = np.diff(pf.traj[..., :2], axis=1) / pf.dt[:, None, None]
        vel = np.concatenate([vel[:, :1], vel], axis=1)
        trajs = []
        for t in shifts:
            shifted = pf.traj.copy()
            shifted[..., :2] += vel * t
            trajs.append(shifted)
        f = len(pf.traj)
        stacked = PreparedFrames(
            np.concatenate(trajs),
            np.tile(pf.mask, (len(shifts), 1)),
            np.tile(pf.obs_frame, (len(shifts), 1)),
            np.tile(pf.ego_box, (len(shifts), 1)),
            np.tile(pf.dt, len(shifts)),
            pf.episode,
            pf.frame_index,
            pf.scene_grid,
        )
        hits = _collides(stacked, stacked.traj, cfg)
        pf.cache["shifts"] = {t: hits[i * f : (i + 1) * f] for i, t in enumerate(shifts)}
    return pf.cache["shifts"]


def no_collision(pf: PreparedFrames, cfg: ScoreConfig) -> MetricResult:
    hit = _collisions_by_shift(pf, cfg)[0.0]
    return MetricResult(np.where(hit.any(1), 0.0, 1.0), np.ones(len(hit), bool))


def time_to_collision(pf: PreparedFrames, cfg: ScoreConfig) -> MetricResult:
    hits = _collisions_by_shift(pf, cfg)
    fail = np.zeros(len(pf.traj), bool)
    for t in cfg.ttc_times:
        fail |= hits[t].any(1)
    return MetricResult(np.where(fail, 0.0, 1.0), np.ones(len(fail), bool))


def ground_grid(ground_xy: np.ndarray) -> PointGrid:
    """Ground points (G, 2) bucketed for DAC's cell occupancy."""
    return PointGrid.build(np.concatenate([ground_xy, np.zeros((len(ground_xy), 1))], 1))


def drivable_area_compliance(pf: PreparedFrames, cfg: ScoreConfig) -> MetricResult:

    ep = pf.episode
    m, n = cfg.dac_cells
    f, p = pf.traj.shape[:2]
    length = np.repeat(pf.ego_box[:, None, OBJ_L], p, 1)[pf.mask]
    width = np.repeat(pf.ego_box[:, None, OBJ_W], p, 1)[pf.mask]
    poses = pf.traj[pf.mask]
    grid = pf.ground_grid if pf.ground_grid is not None else ground_grid(ep.ground_xy)
    occupied = cell_occupancy(grid, poses, length, width, m, n)
    ratio = occupied.sum(1) / (m * n)
    per_point = np.ones((f, p))
    per_point[pf.mask] = np.where(ratio < 0.3, 0.0, np.where(ratio < 0.5, 0.5, 1.0))
    return MetricResult(per_point.min(1), np.ones(f, bool))


def comfort_checks(xy: np.ndarray, yaw: np.ndarray, mask: np.ndarray, dt: np.ndarray, b: ComfortBounds) -> np.ndarray:
    """(N, 5) bool: which of HUGSIM's comfort checks each of N plans passes, in the order of
    ``COMFORT_CHECKS``. xy: (N, P, 2) and yaw: (N, P) in the ego frame of the plan's first point;
    mask: (N, P) valid points; dt: (N,) seconds between points. Plans of fewer than 4 valid
    points pass every check (as in HUGSIM); the lateral acceleration is taken as 0 (HUGSIM's)."""
    dt = dt[:, None]
    v = np.diff(xy, axis=1) / dt[..., None]
    dyaw = np.diff(yaw, axis=1)
    dyaw = np.where(dyaw > np.pi, dyaw - 2 * np.pi, dyaw)
    dyaw = np.where(dyaw < -np.pi, dyaw + 2 * np.pi, dyaw)
    yaw_rate = dyaw / dt
    yaw_acc = np.diff(yaw_rate, axis=1) / dt
    speed = np.linalg.norm(v, axis=-1)
    acc = np.diff(speed, axis=1) / dt
    jerk = np.diff(acc, axis=1) / dt
    m = mask
    checks = np.stack(
        [
            np.where(m[:, 1:], np.abs(yaw_rate) <= b.max_abs_yaw_rate, True).all(1),
            np.where(m[:, 2:], np.abs(yaw_acc) <= b.max_abs_yaw_accel, True).all(1),
            np.where(m[:, 2:], (acc <= b.max_lon_accel) & (acc >= b.min_lon_accel), True).all(1),
            np.where(m[:, 3:], np.abs(jerk) <= b.max_abs_lon_jerk, True).all(1),
            np.full(len(m), 0.0 <= b.max_abs_lat_accel),
        ],
        1,
    )
    return checks | (m.sum(1) < 4)[:, None]


COMFORT_CHECKS = ("yaw_rate", "yaw_acc", "lon_acc", "lon_jerk", "lat_acc")


def comfort(pf: PreparedFrames, cfg: ScoreConfig) -> MetricResult:
    """HUGSIM's comfort check on the plan in the current ego frame (lateral accel is 0)."""
    ego_pose = pf.ego_box[:, [OBJ_X, OBJ_Y, OBJ_YAW]]
    xy = world_to_ego(pf.traj[..., :2], ego_pose)
    yaw = pf.traj[..., 2] - ego_pose[:, None, 2]
    ok = comfort_checks(xy, yaw, pf.mask, pf.dt, cfg.comfort).all(1)
    return MetricResult(ok.astype(float), np.ones(len(ok), bool))


def plan_comfort(plans: np.ndarray, dt: float, cfg: ScoreConfig = ScoreConfig()) -> np.ndarray:
    """(..., 5) bool: HUGSIM's comfort checks (``COMFORT_CHECKS``) of ego-frame plans (..., H, 2)
    made at the ego's pose, scored as the evaluator scores an executed plan: the current pose,
    then the first H-1 waypoints, each headed to the next one (every heading the current one
    when the plan spans less than ``cfg.short_plan_distance``). ``.all(-1)`` is the frame's COM."""
    plans = np.asarray(plans, float)
    lead, (h, _) = plans.shape[:-2], plans.shape[-2:]
    flat = plans.reshape(-1, h, 2)
    d = np.diff(flat, axis=1)
    heading = np.arctan2(d[..., 1], d[..., 0])
    xy = np.concatenate([np.zeros((len(flat), 1, 2)), flat[:, :-1]], 1)
    yaw = np.concatenate([np.zeros((len(flat), 1)), heading], 1)
    short = np.linalg.norm(xy[:, -1], axis=-1) < cfg.short_plan_distance
    yaw = np.where(short[:, None], 0.0, yaw)
    mask = np.ones(xy.shape[:2], bool)
    checks = comfort_checks(xy, yaw, mask, np.full(len(flat), float(dt)), cfg.comfort)
    return checks.reshape(*lead, len(COMFORT_CHECKS))


METRICS: dict[str, Callable[[PreparedFrames, ScoreConfig], MetricResult]] = {
    "nc": no_collision,
    "dac": drivable_area_compliance,
    "ttc": time_to_collision,
    "com": comfort,
}


@dataclass(frozen=True)
class EpisodeScore:
    """Per-frame sub-metrics (F_scored, 4) indexed by SubMetric, frame scores and totals."""

    frame_metrics: np.ndarray
    frame_score: np.ndarray
    frame_index: np.ndarray
    rc: float

    @property
    def means(self) -> np.ndarray:
        return self.frame_metrics.mean(0) if len(self.frame_metrics) else np.full(4, np.nan)

    @property
    def hdscore(self) -> float:
        return float(self.frame_score.mean() * self.rc) if len(self.frame_score) else float("nan")

    def as_dict(self) -> dict[str, float]:
        """The six HUGSIM numbers x100 (NaN, except RC, when no frame was scored: see
        ``check_scorable``, which ``score_episode(..., strict=True)`` applies first)."""
        m = self.means
        return {
            "rc": 100.0 * self.rc,
            "nc": 100.0 * float(m[SubMetric.NC]),
            "dac": 100.0 * float(m[SubMetric.DAC]),
            "ttc": 100.0 * float(m[SubMetric.TTC]),
            "com": 100.0 * float(m[SubMetric.COM]),
            "hdscore": 100.0 * self.hdscore,
        }


def check_scorable(ep: ScoringEpisode, cfg: ScoreConfig = ScoreConfig()) -> None:
    """Refuse an episode whose scores would be undefined or silently wrong.

    - No scored frame (no key frame with a plan of at least 2 points): NC, DAC, TTC, COM and
      HDScore are means over an empty set, so undefined (NaN, which is not JSON). RC alone is
      defined, but reporting it next to blanks invites averaging the blanks as 0 or 100, so
      the episode is an error rather than a partial score.
    - DAC requested and no ground points: every footprint is off-road, DAC is 0 and HDScore 0
      whatever was driven; that is a missing input (a scene without ground splats, an empty
      ground.ply), not a result.
    With at least one scored frame and ground points every number is finite: the inputs are
    checked finite by ScoringEpisode and each sub-metric is a mean of values in {0, 0.5, 1}.
    """
    scored = int(np.count_nonzero(ep.is_key_frame & (ep.plan_len >= 2)))
    if scored == 0:
        raise FormatError(
            ep.source,
            "planned_traj",
            f"no frame to score: none of the {ep.num_frames} frames is a key frame with a plan of at least "
            "2 points, so NC, DAC, TTC, COM and HDScore are undefined",
        )
    if "dac" in cfg.metrics and len(ep.ground_xy) == 0:
        raise FormatError(
            ep.source,
            "ground points",
            "empty: without drivable-area (ground) points DAC would be 0 for any drive",
        )


def frame_values(pf: PreparedFrames, cfg: ScoreConfig) -> np.ndarray:
    """(F, 4) the sub-metrics of each prepared frame (1 where a metric is not run)."""
    values = np.ones((len(pf.traj), len(SubMetric)))
    for name in cfg.metrics:
        if name not in METRICS:
            raise KeyError(f"unknown metric {name!r}; known: {sorted(METRICS)}")  # a programming error
        res = METRICS[name](pf, cfg)
        values[:, SubMetric[name.upper()]] = np.where(res.valid, res.value, 1.0)
    return values


def frame_scores(values: np.ndarray, cfg: ScoreConfig) -> np.ndarray:
    """(F,) each frame's score: the product of the multiplicative sub-metrics times the
    weighted mean of the others."""
    f = len(values)
    mult = np.prod([values[:, SubMetric[n.upper()]] for n in cfg.multiplicative], axis=0) if f else np.zeros(0)
    wsum = sum(cfg.weights.values())
    weighted = sum(w * values[:, SubMetric[n.upper()]] for n, w in cfg.weights.items()) / wsum
    return mult * weighted


def score_episode(ep: ScoringEpisode, cfg: ScoreConfig = ScoreConfig(), strict: bool = False) -> EpisodeScore:
    """Score ``ep``. ``strict`` first applies ``check_scorable`` (FormatError instead of NaN
    or a DAC of 0 from missing ground points)."""
    if strict:
        check_scorable(ep, cfg)
    pf = prepare(ep, cfg)
    values = frame_values(pf, cfg)
    rc = float(min(np.max(ep.rc), 1.0))
    return EpisodeScore(values, frame_scores(values, cfg), pf.frame_index, rc)
