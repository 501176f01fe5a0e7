"""The arrays of an episode record (``record.safetensors``): one typed, validated container."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mpa.errors import FormatError

# the arrays the recorder appends to once per step, in the order it fills them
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


@dataclass(frozen=True, eq=False)
class RecordArrays:
    """The arrays of one recorded episode, one field per array of ``record.safetensors``.

    Shapes: T steps taken, A agents of the scene, K scored candidates per step (0 when none were
    scored), H points per plan (every 0.5 s by default), G ground and S obstacle points. Step t
    pairs the pose at time t with the plan made there (as HUGSIM's evaluator scores it). Boxes
    are HUGSIM's 7 columns (``mpa.geometry.Box``: x, y, bottom z, width, length, height, yaw).

    The constructor stores what it is given (the recorder's arrays, trusted); ``from_dict``
    validates arrays read from a file. Fields are not copied: treat them as read-only, and make
    a changed container with ``replace``. Compare two containers through ``as_dict()``.

    Attributes:
      timestamps: (T,) float, seconds since the start of the episode, non-decreasing.
      ego_state: (T, 5) float, the ego's state before the step: x, y, yaw, v, steer.
      ego_box: (T, 7) float, the ego's box before the step.
      agent_boxes: (T, A, 7) float, every agent's box before the step (finite where valid).
      agent_valid: (T, A) 0 / 1, whether the agent is present at the step.
      plan: (T, H, 2) float, the executed plan: ego-frame (x forward, y left) waypoints.
      control: (T, 2) float, the control applied: acceleration, steering rate.
      rewards: (T, 4) float, the step's principle rewards: route, dist, collision, speed.
      collision: (T,) 0 / 1, whether the step ended in a collision.
      rc: (T,) float, HUGSIM's route completion at the pose after the step (1: route complete).
      candidates: (T, K, H, 2) float, the scored candidate plans (ego frame; zero padding).
      candidate_q: (T, K, 4) float, the candidates' per-principle values as the selector saw
        them (learned for an MPA agent, else the oracle's); NaN marks a missing value.
      candidate_q_true: (T, K, 4) float, the simulator's values of the candidates; NaN where
        not computed.
      chosen: (T,) int, the index of the executed candidate, -1 where the base plan was driven.
      ground_points: (G, 3) float, the scene's ground points (world frame).
      obstacle_points: (S, 3) float, the scene's static obstacle points (world frame).
      frame_metrics: (T, 5) float, HUGSIM's per-frame NC, DAC, TTC, COM and frame score.
    """

    timestamps: np.ndarray
    ego_state: np.ndarray
    ego_box: np.ndarray
    agent_boxes: np.ndarray
    agent_valid: np.ndarray
    plan: np.ndarray
    control: np.ndarray
    rewards: np.ndarray
    collision: np.ndarray
    rc: np.ndarray
    candidates: np.ndarray
    candidate_q: np.ndarray
    candidate_q_true: np.ndarray
    chosen: np.ndarray
    ground_points: np.ndarray
    obstacle_points: np.ndarray
    frame_metrics: np.ndarray

    @classmethod
    def from_dict(cls, arrays: Mapping[str, np.ndarray], source: str | Path = "<record>") -> RecordArrays:
        """The container of ``arrays`` (name -> array, as ``safetensors.numpy.load_file`` reads
        them), validated: every array present, numeric, of its shape (T, A, K and H agreeing
        across arrays) and finite where NaN has no meaning; a FormatError naming ``source`` (the
        file) and the field otherwise. Arrays of other names are ignored."""
        _check_arrays(arrays, source)
        return cls(**{k: arrays[k] for k in ARRAY_KEYS})

    def as_dict(self) -> dict[str, np.ndarray]:
        """name -> array, in field order (what ``record.safetensors`` holds)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def replace(self, **changes: np.ndarray) -> RecordArrays:
        """A copy with the named arrays replaced (not validated)."""
        return dataclasses.replace(self, **changes)

    @property
    def num_steps(self) -> int:
        """T."""
        return len(self.timestamps)

    @property
    def num_agents(self) -> int:
        """A."""
        return self.agent_boxes.shape[1]

    @property
    def num_candidates(self) -> int:
        """K (0 where the episode scored no candidates)."""
        return self.candidates.shape[1]


assert tuple(f.name for f in dataclasses.fields(RecordArrays)) == ARRAY_KEYS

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


def _check_arrays(arrays: Mapping[str, np.ndarray], apath: str | Path) -> None:
    for k in ARRAY_KEYS:
        if k not in arrays:
            raise FormatError(apath, k, "missing")
    sizes: dict[str, tuple[int, str]] = {}  # symbol -> (size, the array that set it)
    for k, (shape, nan_ok, binary) in _ARRAYS.items():
        arr = arrays[k]
        if not isinstance(arr, np.ndarray):
            raise FormatError(apath, k, f"expected an array, got {type(arr).__name__}")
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
