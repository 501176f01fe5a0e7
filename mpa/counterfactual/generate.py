"""Counterfactual data generation (the paper's Algorithm 1), sharded per scene.

For reference frames of every scene (teacher forcing: the world is put in the expert's state),
the base agent plans, ``beam_search`` branches it, and every branch becomes a transition whose
per-principle T-step returns come from executing its plan for T steps from the same state
(batched forks). Beam states are stored once (cameras, BEV, ego features) and transitions refer
to them.

    DATA/
      manifest.json                       config, per-shard counts
      shards/SCENE_ID/ (zarr)             states/{images, bev, ego, features (history)}; transitions/{state, plan,
                                          base_plan, mode, rewards (T, 4), returns (4,), best,
                                          collided, done, depth, frame}
A shard appears atomically (built in a temp folder, renamed), so a rerun skips finished
scenes and an interrupted run leaves no shard that a reader would accept.
"""

from __future__ import annotations

import json
import os
import shutil
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from mpa.counterfactual.augment import AugmentConfig
from mpa.counterfactual.beam import BeamConfig, beam_search
from mpa.errors import FormatError, InputError
from mpa.policies import features as F

SHARDS = "shards"


@dataclass(frozen=True)
class GenerateConfig:
    """``horizon``: T, the steps each candidate is rolled out for its returns (at most the
    plan's 3 s = 12 steps); ``depth``: the beam search's levels (0: T, the paper's setting),
    so that the return horizon can grow without the tree."""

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

    def __post_init__(self) -> None:
        if not 1 <= self.horizon <= 2 * F.HORIZON:
            raise InputError(
                f"counterfactual horizon T must be 1..{2 * F.HORIZON} steps (the plan's 3 s), not {self.horizon}"
            )
        if self.depth < 0:
            raise InputError(f"beam depth must be >= 0 (0: the horizon), not {self.depth}")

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


def generate_shard(scene_dir: str, out: str, cfg: GenerateConfig) -> dict:
    """Generate (or skip, if present) the shard of one scene; returns its counts."""
    import zarr

    from mpa.agents import make_agent
    from mpa.policies.dataset import drive_length
    from mpa.scene.io import load_scene
    from mpa.sim.engine import Engine

    scene = load_scene(scene_dir)
    final = Path(out) / SHARDS / scene.id
    if (final / "zarr.json").is_file():
        root = zarr.open_group(str(final), mode="r")
        return dict(root.attrs["counts"])
    engine = Engine(scene)
    agent = make_agent(cfg.base)
    renderer = None
    if cfg.cameras and scene.splats is not None:
        from mpa.render.observer import SceneRenderer

        renderer = SceneRenderer(scene)
    from mpa.sim.observers import BEVRasterObserver

    bev_obs = BEVRasterObserver(32, 1.5)
    rng = np.random.default_rng([cfg.seed, zlib.crc32(scene.id.encode())])  # stable across processes
    states = {"images": [], "bev": [], "ego": [], "features": []}
    trans = {
        k: []
        for k in (
            "state",
            "plan",
            "base_plan",
            "mode",
            "rewards",
            "returns",
            "best",
            "collided",
            "done",
            "depth",
            "frame",
        )
    }
    counts = {"transitions": 0, "states": 0, "rejected_lateral": 0, "rejected_reward": 0, "collided": 0, "per_mode": {}}
    discount = cfg.gamma ** np.arange(cfg.horizon)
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
                h = np.asarray(hists[i])
                past = np.stack([h[max(len(h) - 1 - 2 * k, 0), :3] for k in range(F.HISTORY, 0, -1)] + [h[-1, :3]])
                acc = (h[-1, 3] - h[-2, 3]) / scene.dt if len(h) > 1 else 0.0
                yr = float(np.angle(np.exp(1j * (h[-1, 2] - h[-2, 2])))) / scene.dt if len(h) > 1 else 0.0
                states["features"].append(
                    F.ego_features(past, h[-1, 3], acc, yr, scene.speed_limit, engine.ctx.route, engine.ctx.route_cum)
                )
                if renderer is not None:
                    outs = renderer.render(sub.ego[0], sub.agents[0], sub.agent_valid[0], *cfg.image_hw)
                    states["images"].append(np.stack([o.rgb for o in outs.values()]))
                else:
                    states["images"].append(np.zeros((6, *cfg.image_hw, 3), np.uint8))
            # T-step returns of every branch: execute its plan from its parent state
            forks = beam_states.take(s.parent)
            _, rewards = engine.rollout_plans(forks, s.plans, steps=cfg.horizon)  # (T, N, 4)
            rewards = np.transpose(rewards, (1, 0, 2))
            returns = np.einsum("t,ntp->np", discount, rewards)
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
    counts["transitions"] = int(sum(len(x) for x in trans["state"]))
    counts["states"] = len(states["ego"])
    tmp = Path(out) / SHARDS / f".tmp-{scene.id}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    root = zarr.open_group(str(tmp), mode="w")
    sg, tg = root.create_group("states"), root.create_group("transitions")
    for k, v in states.items():
        arr = np.stack(v)
        sg.create_array(k, data=arr, chunks=(min(64, len(arr)), *arr.shape[1:]))
    for k, v in trans.items():
        arr = np.concatenate(v) if v else np.zeros(0)
        tg.create_array(k, data=arr, chunks=(max(min(1024, len(arr)), 1), *arr.shape[1:]))
    root.attrs.update({"scene": scene.id, "counts": counts, "config": _jsonable(cfg)})
    final.parent.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    return counts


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
    return json.loads(json.dumps(d, default=list))


def generate(
    scene_dirs: list[Path],
    out: str | Path,
    cfg: GenerateConfig,
    workers: int = 1,
    ray_address: str | None = None,
    progress=None,
) -> dict:
    """All shards (skipping finished ones), then the manifest."""
    if not scene_dirs:
        raise InputError("no scenes to generate counterfactual data from")
    out = Path(out)
    (out / SHARDS).mkdir(parents=True, exist_ok=True)
    jobs = [str(p) for p in scene_dirs]
    from mpa.parallel import run_tasks

    results = run_tasks(
        generate_shard,
        jobs,
        str(out),
        cfg,
        workers=workers,
        ray_address=ray_address,
        progress=(lambda _: progress()) if progress else None,
    )
    manifest = {
        "format": "mpa-counterfactual/1",
        "config": _jsonable(cfg),
        "shards": {Path(j).name: r for j, r in zip(jobs, results)},
        "transitions": int(sum(r["transitions"] for r in results)),
    }
    from mpa.records.atomic import write_text

    write_text(out / "manifest.json", json.dumps(manifest, indent=1))
    return manifest


def load_shards(out: str | Path) -> dict[str, np.ndarray]:
    """All shards concatenated (transition state indices made global)."""
    import zarr

    out = Path(out)
    manifest = out / "manifest.json"
    if not manifest.is_file():
        raise FormatError(manifest, None, "missing: not a counterfactual dataset (or generation did not finish)")
    m = json.loads(manifest.read_text())
    data: dict[str, list] = {}
    offset = 0
    for sid in m["shards"]:
        root = zarr.open_group(str(out / SHARDS / sid), mode="r")
        n_states = root["states/ego"].shape[0]
        for k in ("images", "bev", "ego", "features"):
            data.setdefault(f"state_{k}", []).append(np.asarray(root[f"states/{k}"][:]))
        for k in root["transitions"].array_keys():
            arr = np.asarray(root[f"transitions/{k}"][:])
            data.setdefault(k, []).append(arr + offset if k == "state" else arr)
        offset += n_states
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
