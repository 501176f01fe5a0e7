"""Counterfactual data generation (the paper's Algorithm 1), sharded per scene.

For reference frames of every scene (teacher forcing: the world is put in the expert's state),
the base agent plans, ``beam_search`` branches it, and every branch becomes a transition whose
per-principle T-step returns come from executing its plan for T steps from the same state
(batched forks). Beam states are stored once (cameras, BEV, ego features) and transitions refer
to them.

With ``states="agent"`` (``mpa.counterfactual.onpolicy``, DAgger-style) the states are instead
the agent's own closed-loop drive, and the transitions are the candidates the agent itself ranks
(an MPA agent's adapter samples and the base plan), each scored by the simulator the same way:
data on the distribution the Q model meets at inference.

The dataset's layout on disk, its verified reads and its fingerprints are
``mpa.counterfactual.shards``. Each shard is built in a temp folder and renamed into place, so
a rerun skips finished scenes and an interrupted run leaves no shard a reader would accept.
"""

from __future__ import annotations

import json
import math
import sys
import zlib
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from mpa.agents.base import Agent
from mpa.counterfactual.augment import AugmentConfig
from mpa.counterfactual.beam import BeamConfig, beam_search
from mpa.counterfactual.returns import MAX_TAIL, TAIL_COUNTS, candidate_returns, check_tail_counts
from mpa.counterfactual.shards import (
    COMMAND,
    MANIFEST,
    MANIFEST_FORMAT,
    SETTINGS,
    SHARD_FORMAT,
    SHARDS,
    STATE_ARRAYS,
    TRANSITION_ARRAYS,
    group_attrs,
    is_shard,
    is_shard_file,
    read_shard,
    shard_digest,
    shard_path,
    write_shard,
)
from mpa.errors import FormatError, InputError
from mpa.policies import features as F
from mpa.scene.io import read_scene_id

STATE_SOURCES = ("expert", "agent")
MAX_BEAMS, MAX_DEPTH, MAX_FRAME_STRIDE, MAX_IMAGE_SIDE = 64, 24, 100_000, 1024


def _int(value, name: str, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not lo <= value <= hi:
        raise InputError(f"{name} must be an integer in {lo}..{hi}, not {value!r}")
    return int(value)


def _real(value, name: str, lo: float, hi: float, open_lo: bool = False) -> float:
    ok = (
        isinstance(value, (int, float, np.integer, np.floating))
        and not isinstance(value, bool)
        and math.isfinite(value)
    )
    if not ok or value > hi or value < lo or (open_lo and value == lo):
        raise InputError(f"{name} must be a finite number in {'(' if open_lo else '['}{lo}, {hi}], not {value!r}")
    return float(value)


@dataclass(frozen=True)
class GenerateConfig:
    """``horizon``: T, the steps each candidate is rolled out for its returns (at most the
    plan's 3 s = 12 steps); ``depth``: the beam search's levels (0: T, the paper's setting),
    so that the return horizon can grow without the tree. ``states``: where the states come from
    ("expert": the expert log, the beam search over augmentations; "agent": the ``base`` agent's
    own drive, its candidates every ``frame_stride`` steps; beams, depth, lateral_limit,
    min_step_reward and augment then play no part). ``tail``: steps of the braking check after
    the T steps (``mpa.counterfactual.returns``; 0: the paper's T-step returns alone);
    ``tail_counts``: what makes its fallback count as colliding (``TAIL_COUNTS``)."""

    base: str = "route-follower"
    horizon: int = 5
    beams: int = 4
    depth: int = 0
    gamma: float = 0.9
    lateral_limit: float = 0.6
    min_step_reward: float = -1e9
    frame_stride: int = 8  # a reference start every 2 s of the expert drive
    image_hw: tuple[int, int] = (48, 84)
    cameras: bool = True
    seed: int = 0
    weights: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    states: str = "expert"  # "expert": teacher forcing (Algorithm 1); "agent": the agent's own drive
    tail: int = 0  # braking-tail steps added to every return (mpa.counterfactual.returns; 0: T steps alone)
    tail_counts: str = TAIL_COUNTS[0]  # the first version of the check: datasets made before it hold it

    def __post_init__(self) -> None:
        put = object.__setattr__  # frozen: normalise numpy scalars to plain numbers (stored as JSON)
        if not isinstance(self.base, str) or not self.base.strip():
            raise InputError(f"the base agent must be a non-empty name, not {self.base!r}")
        if isinstance(self.horizon, (int, np.integer)) and not isinstance(self.horizon, bool):
            put(self, "horizon", int(self.horizon))
        if (
            not isinstance(self.horizon, int)
            or isinstance(self.horizon, bool)
            or not 1 <= self.horizon <= 2 * F.HORIZON
        ):
            raise InputError(
                f"counterfactual horizon T must be 1..{2 * F.HORIZON} steps (the plan's 3 s), not {self.horizon}"
            )
        if isinstance(self.depth, (int, np.integer)) and not isinstance(self.depth, bool) and self.depth < 0:
            raise InputError(f"beam depth must be >= 0 (0: the horizon), not {self.depth}")
        put(self, "beams", _int(self.beams, "beams (K, --beams)", 1, MAX_BEAMS))
        put(self, "depth", _int(self.depth, "beam depth (--depth, 0: the horizon)", 0, MAX_DEPTH))
        put(self, "frame_stride", _int(self.frame_stride, "frame stride (--frame-stride)", 1, MAX_FRAME_STRIDE))
        put(self, "seed", _int(self.seed, "seed (--seed)", 0, 2**63 - 1))
        put(self, "gamma", _real(self.gamma, "gamma", 0.0, 1.0, open_lo=True))
        put(self, "lateral_limit", _real(self.lateral_limit, "lateral_limit", 0.0, 1e6, open_lo=True))
        put(self, "min_step_reward", _real(self.min_step_reward, "min_step_reward", -1e30, 1e30))
        if not isinstance(self.cameras, (bool, np.bool_)):
            raise InputError(f"cameras must be true or false, not {self.cameras!r}")
        put(self, "cameras", bool(self.cameras))
        hw = tuple(self.image_hw) if isinstance(self.image_hw, (tuple, list)) else ()
        if len(hw) != 2:
            raise InputError(f"image_hw must be (height, width), not {self.image_hw!r}")
        put(self, "image_hw", tuple(_int(v, n, 8, MAX_IMAGE_SIDE) for v, n in zip(hw, ("image height", "image width"))))
        w = tuple(self.weights) if isinstance(self.weights, (tuple, list)) else ()
        if len(w) != 4:
            raise InputError(f"weights must be 4 numbers (one per principle), not {self.weights!r}")
        put(self, "weights", tuple(_real(v, "each principle weight", -1e6, 1e6) for v in w))
        if not isinstance(self.augment, AugmentConfig):
            raise InputError(f"augment must be an AugmentConfig, not {type(self.augment).__name__}")
        put(self, "tail", _int(self.tail, "braking tail (--tail, steps)", 0, MAX_TAIL))
        check_tail_counts(self.tail_counts, "what the braking tail counts (--tail-counts)")
        if self.states not in STATE_SOURCES:
            raise InputError(f"states (--states) must be one of {', '.join(STATE_SOURCES)}, not {self.states!r}")

    @property
    def beam_depth(self) -> int:
        return self.depth or self.horizon

    def beam(self) -> BeamConfig:
        return BeamConfig(
            self.beam_depth, self.beams, self.lateral_limit, self.min_step_reward, self.weights, self.augment
        )


def _state_at(engine, scene, t: int):
    """The world in the expert's state at log row t (teacher forcing)."""
    st = engine.reset(1, seed=0)
    log = scene.ego_log[t]
    ego = np.array([[log[0], log[1], log[2], log[3], 0.0]])
    return st.replace(
        ego=ego,
        agents=scene.agent_log[:, t][None].copy(),
        agent_valid=scene.agent_log_valid[:, t][None].copy(),
        step=np.array([t]),
        progress=engine._route_progress(ego[:, :2])[0],
        rc=engine.route_completion(ego[:, :2]),
    )


def _diff(old: dict, new: dict) -> list[str]:
    keys = sorted(set(old) | set(new))
    return [
        f"{k}: {json.dumps(old.get(k))} in the shard, {json.dumps(new.get(k))} now"
        for k in keys
        if old.get(k) != new.get(k)
    ]


def _existing_shard(final: Path, sid: str, cfg_dict: dict) -> dict | None:
    """The counts of a finished shard of this scene and settings (None: build it)."""
    if not (final / "zarr.json").is_file() or not is_shard(final):
        return None  # absent, or foreign (then staged_folder refuses to replace it)
    attrs = group_attrs(final) or {}
    if attrs.get("format") != SHARD_FORMAT or "arrays" not in attrs:
        return None  # written before checksums: ours, rebuilt
    old = attrs.get("config")
    if isinstance(old, dict) and old != cfg_dict:  # JSON values (1 == 1.0)
        raise InputError(
            f"{final}: the shard was generated with other settings ({'; '.join(_diff(old, cfg_dict))}); "
            "use another --out (or the shard's settings)"
        )
    try:
        attrs, _ = read_shard(final.parent.parent, sid)
    except FormatError as exc:
        print(f"warning: rebuilding a damaged shard: {exc}", file=sys.stderr)
        return None
    return dict(attrs["counts"])


def generate_shard(scene_dir: str, out: str, cfg: GenerateConfig, make_agent: Callable[[str], Agent]) -> dict:
    """Generate (or skip, if present with the same settings) the shard of one scene; returns its
    counts. ``make_agent(cfg.base)`` builds the base agent (a picklable callable, e.g.
    ``mpa.registry.make_agent``: the shard may run in a worker process)."""
    from mpa.scene.io import load_scene
    from mpa.sim.engine import Engine
    from mpa.storage.outputs import check_replaceable, staged_folder

    scene = load_scene(scene_dir)
    final = shard_path(out, scene.id)
    cfg_dict = _jsonable(cfg)
    counts = _existing_shard(final, scene.id, cfg_dict)
    if counts is not None:
        return counts
    check_replaceable(final, is_shard, is_shard_file, "a counterfactual shard")  # refuse before the work
    engine = Engine(scene)
    agent = make_agent(cfg.base)
    renderer = None
    if cfg.cameras and scene.splats is not None:
        from mpa.render.observer import SceneRenderer

        renderer = SceneRenderer(scene)
    from mpa.sim.observers import BEVRasterObserver

    bev_obs = BEVRasterObserver(32, 1.5)
    rng = np.random.default_rng([cfg.seed, zlib.crc32(scene.id.encode())])  # stable across processes
    states: dict[str, list] = {k: [] for k in STATE_ARRAYS}
    trans: dict[str, list] = {k: [] for k in TRANSITION_ARRAYS}
    counts = {"transitions": 0, "states": 0, "rejected_lateral": 0, "rejected_reward": 0, "collided": 0, "per_mode": {}}
    if cfg.states == "agent":
        from mpa.counterfactual.onpolicy import agent_states

        agent_states(scene, engine, agent, renderer, bev_obs, cfg, states, trans, counts)
    else:
        _expert_states(scene, engine, agent, renderer, bev_obs, rng, cfg, states, trans, counts)
    counts["transitions"] = int(sum(len(x) for x in trans["state"]))
    counts["states"] = len(states["ego"])
    attrs = {
        "format": SHARD_FORMAT,
        "scene": scene.id,
        "scene_dir": str(Path(scene_dir).resolve()),
        "counts": counts,
        "config": cfg_dict,
    }
    with staged_folder(final, is_shard, is_shard_file, "a counterfactual shard") as tmp:
        write_shard(tmp, states, trans, attrs)
    return counts


def _expert_states(scene, engine, agent, renderer, bev_obs, rng, cfg, states, trans, counts) -> None:
    """The paper's Algorithm 1: from expert states every ``frame_stride`` steps (teacher forcing),
    the beam search over augmentations of the base agent's plans; appends to the tables."""
    from mpa.policies.dataset import drive_length

    w = np.asarray(cfg.weights, float)
    for t0 in range(0, max(drive_length(scene.ego_log) - 2 * max(cfg.horizon, cfg.beam_depth), 1), cfg.frame_stride):
        start = _state_at(engine, scene, t0)
        expert_past = np.array([scene.ego_log[max(t0 - k, 0), :4] for k in range(2 * F.HISTORY, 0, -1)])
        steps = beam_search(engine, start, agent, cfg.beam(), rng, history=expert_past)
        beam_states = start
        # pose history per beam: the expert's past (teacher forcing), then the beam's own path
        hists = [[scene.ego_log[max(t0 - k, 0), :4] for k in range(2 * F.HISTORY, -1, -1)]]
        for depth, s in enumerate(steps):
            # store the K beam states of this depth once
            first = len(states["ego"])
            for i in range(beam_states.batch_size):
                sub = beam_states.take([i])
                states["bev"].append(bev_obs.observe(engine, sub))
                states["ego"].append(sub.ego[0].astype(np.float32))
                states["features"].append(
                    F.history_features(
                        [np.asarray(p, float) for p in hists[i]],
                        scene.dt,
                        scene.speed_limit,
                        engine.ctx.route,
                        engine.ctx.route_cum,
                    )
                )
                if renderer is not None:
                    outs = renderer.render(sub.ego[0], sub.agents[0], sub.agent_valid[0], *cfg.image_hw)
                    states["images"].append(np.stack([o.rgb for o in outs.values()]))
                else:
                    states["images"].append(np.zeros((6, *cfg.image_hw, 3), np.uint8))
            # T-step returns of every branch: execute its plan from its parent state
            labels = candidate_returns(
                engine,
                beam_states.take(s.parent),
                s.plans,
                cfg.horizon,
                cfg.gamma,
                cfg.tail,
                tail_counts=cfg.tail_counts,
            )
            rewards = np.transpose(labels.rewards, (1, 0, 2))  # (N, T, 4)
            returns = labels.returns
            totals = returns @ w
            best = np.zeros(len(s.parent), np.int64)
            for p in np.unique(s.parent):  # a* of each beam state (argmax over its 21 candidates)
                members = np.flatnonzero(s.parent == p)
                best[members] = members[np.argmax(totals[members])]
            keep = ~s.rejected_lateral & ~s.rejected_reward
            n = int(keep.sum())
            trans["state"].append(first + s.parent[keep])
            trans["plan"].append(s.plans[keep].astype(np.float32))
            trans["base_plan"].append(_base_of(s, keep))
            trans["mode"].append(s.modes[keep].astype(np.int16))
            trans["rewards"].append(rewards[keep].astype(np.float32))
            trans["returns"].append(returns[keep].astype(np.float32))
            trans["best"].append(s.plans[best[keep]].astype(np.float32))
            trans["collided"].append(s.collided[keep])
            trans["done"].append(s.collided[keep] | ~s.kept[keep])
            trans["depth"].append(np.full(n, depth, np.int16))
            trans["frame"].append(np.full(n, t0, np.int32))
            counts["rejected_lateral"] += int(s.rejected_lateral.sum())
            counts["rejected_reward"] += int((s.rejected_reward & ~s.rejected_lateral).sum())
            counts["collided"] += int(s.collided[keep].sum())
            for m in s.modes[keep]:
                key = f"{m[0]}_{m[1]}"
                counts["per_mode"][key] = counts["per_mode"].get(key, 0) + 1
            if not s.kept.any():
                break
            from mpa.sim.state import WorldState

            nxt, _ = engine.step_plans(beam_states.take(s.parent[s.kept]), s.plans[s.kept])
            hists = [hists[p] + [nxt.ego[j, :4]] for j, p in enumerate(s.parent[s.kept])]
            beam_states = WorldState.concat([nxt])


def _base_of(s, keep) -> np.ndarray:
    """The unrotated, unscaled behaviour of each transition's parent (its base plan)."""
    modes = s.modes
    base_idx = np.zeros(len(s.parent), np.int64)
    for p in np.unique(s.parent):
        members = np.flatnonzero(s.parent == p)
        d = np.abs(s.plans[members] - s.plans[members].mean(0)).sum((1, 2))
        ident = (
            members[(modes[members, 0] == 1) & (modes[members, 1] == 3)]
            if len(members) == 21
            else members[np.argmin(d)][None]
        )
        base_idx[members] = ident[0] if len(ident) else members[0]
    return s.plans[base_idx[keep]].astype(np.float32)


def _jsonable(cfg: GenerateConfig) -> dict:
    d = asdict(cfg)
    if d["states"] == "expert":  # datasets from before on-policy states were teacher-forced: their settings hold
        del d["states"]
    if d["tail"] == 0:  # and had no braking tail
        del d["tail"]
    if d["tail_counts"] == TAIL_COUNTS[0]:  # nor a choice of what it counts
        del d["tail_counts"]
    return json.loads(json.dumps(d, default=list))


def generate(
    scene_dirs: list[Path],
    out: str | Path,
    cfg: GenerateConfig,
    workers: int = 1,
    ray_address: str | None = None,
    progress=None,
    *,
    make_agent: Callable[[str], Agent],
) -> dict:
    """All shards (skipping finished ones), then the manifest. ``make_agent(name)`` builds the
    base agent ``cfg.base`` (the CLI and the studies pass ``mpa.registry.make_agent``; it is
    sent to the worker processes, so it must pickle: a module-level function).

    Before any work: the scene ids are read (each one a safe name, each at most once), ``out``
    is claimed as this command's output (a folder of other files is refused) and the settings
    are stored there (a resume with other settings is refused)."""
    from mpa.storage.outputs import claim_output
    from mpa.storage.settings import check_settings

    if not scene_dirs:
        raise InputError("no scenes to generate counterfactual data from")
    if not isinstance(cfg, GenerateConfig):
        raise InputError(f"expected a GenerateConfig, got {type(cfg).__name__}")
    _int(workers, "workers (--workers)", 1, 4096)
    folders: dict[str, Path] = {}
    for folder in map(Path, scene_dirs):
        sid = read_scene_id(folder)
        if sid in folders:
            raise InputError(
                f"two scene folders have the scene id {sid!r}: {folders[sid]} and {folder}; "
                "shards are named by scene id, so each id may appear once in a run"
            )
        folders[sid] = folder
    make_agent(cfg.base)  # an unknown base agent fails before the folder is touched
    out = Path(out)
    claim_output(out, COMMAND, legacy=(MANIFEST, SHARDS))
    cfg_dict = _jsonable(cfg)
    check_settings(out / SETTINGS, cfg_dict, COMMAND)
    if (out / SHARDS).is_symlink() or ((out / SHARDS).exists() and not (out / SHARDS).is_dir()):
        raise InputError(f"{out / SHARDS}: expected the folder of shards, found a file or link; choose another --out")
    (out / SHARDS).mkdir(parents=True, exist_ok=True)
    for sid in folders:
        shard_path(out, sid)  # inside out
    jobs = [str(p) for p in folders.values()]
    from mpa.parallel import run_tasks

    results = run_tasks(
        generate_shard,
        jobs,
        str(out),
        cfg,
        make_agent,
        workers=workers,
        ray_address=ray_address,
        progress=(lambda _: progress()) if progress else None,
    )
    manifest = {
        "format": MANIFEST_FORMAT,
        "config": cfg_dict,
        "shards": {  # each shard's content digest: the manifest's hash (a model's provenance) tells contents apart
            sid: {
                **r,
                "scene": sid,
                "scene_dir": str(Path(j).resolve()),
                "content_sha256": shard_digest(shard_path(out, sid)),
            }
            for sid, j, r in zip(folders, jobs, results)
        },
        "transitions": int(sum(r["transitions"] for r in results)),
    }
    from mpa.storage.atomic import write_text

    write_text(out / MANIFEST, json.dumps(manifest, indent=1))
    return manifest
