"""Write an episode record for the rerun viewer (rerun-sdk): poses, boxes, plans, candidates
coloured by score, camera images (when the scene has splats) and metric time series."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mpa.records.episode import EpisodeRecord
from mpa.storage.atomic import atomic_path


def _quat_z(yaw: np.ndarray) -> np.ndarray:
    """xyzw quaternions of rotations about +z (rerun's convention)."""
    return np.stack([np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2), np.cos(yaw / 2)], -1)


def write_rrd(
    record: EpisodeRecord, out: str | Path, scene=None, camera_hw: tuple[int, int] | None = (90, 160)
) -> Path:
    import rerun as rr

    from mpa.geometry import Box, ego_to_world

    out = Path(out)
    rec = rr.RecordingStream(f"mpa_{record.meta.get('scene', 'episode')}")
    a = record.arrays
    renderer = None
    if scene is not None and scene.splats is not None and camera_hw is not None:
        from mpa.render.observer import SceneRenderer

        renderer = SceneRenderer(scene)
        rec.log(
            "world/route",
            rr.LineStrips3D([np.c_[scene.route, np.full(len(scene.route), 0.1)]], colors=[220, 30, 30]),
            static=True,
        )
        rec.log(
            "world/lanes",
            rr.LineStrips3D(
                [np.c_[ln.centerline, np.zeros(len(ln.centerline))] for ln in scene.lanes], colors=[150, 150, 160]
            ),
            static=True,
        )
    names = record.agent_names
    fm = a.frame_metrics
    for t in range(record.num_steps):
        rec.set_time("step", sequence=t)
        rec.set_time("time", duration=float(a.timestamps[t]))
        e = a.ego_box[t]
        rec.log(
            "world/ego",
            rr.Boxes3D(
                centers=[[e[Box.X], e[Box.Y], e[Box.H] / 2]],
                half_sizes=[[e[Box.L] / 2, e[Box.W] / 2, e[Box.H] / 2]],
                quaternions=_quat_z(np.array([e[Box.YAW]])),
                colors=[240, 120, 20],
            ),
        )
        valid = a.agent_valid[t].astype(bool)
        b = a.agent_boxes[t][valid]
        if len(b):
            rec.log(
                "world/agents",
                rr.Boxes3D(
                    centers=np.c_[b[:, [Box.X, Box.Y]], b[:, Box.H] / 2],
                    half_sizes=np.c_[b[:, Box.L] / 2, b[:, Box.W] / 2, b[:, Box.H] / 2],
                    quaternions=_quat_z(b[:, Box.YAW]),
                    labels=[n for n, v in zip(names, valid) if v],
                ),
            )
        pose = a.ego_state[t, :3]
        plan = ego_to_world(a.plan[t][None], pose[None])[0]
        rec.log(
            "world/plan",
            rr.LineStrips3D([np.c_[np.vstack([pose[:2], plan]), np.full(len(plan) + 1, 0.3)]], colors=[255, 255, 255]),
        )
        cands = a.candidates[t]
        if len(cands) and np.abs(cands).sum() > 0:
            q = np.nan_to_num(a.candidate_q[t]).sum(-1)
            x = (q - q.min()) / max(np.ptp(q), 1e-9)
            colors = np.stack([255 * (1 - x), 255 * x, np.full_like(x, 40)], -1).astype(np.uint8)
            world = ego_to_world(cands, np.broadcast_to(pose, (len(cands), 3)))
            rec.log(
                "world/candidates", rr.LineStrips3D([np.c_[w, np.full(len(w), 0.25)] for w in world], colors=colors)
            )
        for i, k in enumerate(("nc", "dac", "ttc", "com", "score")):
            rec.log(f"metrics/{k}", rr.Scalars(float(fm[t, i])))
        rec.log("metrics/rc", rr.Scalars(float(a.rc[t])))
        if renderer is not None:
            outs = renderer.render(
                a.ego_state[t],
                np.c_[a.agent_boxes[t][:, [Box.X, Box.Y]], a.agent_boxes[t][:, Box.YAW], np.zeros(len(names))],
                valid,
                *camera_hw,
            )
            for name, o in outs.items():
                rec.log(f"cameras/{name}", rr.Image(o.rgb))
    with atomic_path(out) as tmp:
        rec.save(str(tmp))
        rec.flush()
        rec.disconnect()
    return out
