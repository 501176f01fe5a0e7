"""One episode folder, written the same way by ``mpa sim run``, ``mpa eval`` and the viewer's
export:

    FOLDER/
      record.json, record.safetensors   the episode record (``mpa.records.episode``)
      frames.csv                        per frame: time, NC, DAC, TTC, COM, frame score, RC,
                                        collision flag, the four principle rewards
      hugsim/                           data.pkl, ground.ply, scene.ply in HUGSIM's format
      episode.png                       top view of the drive (when the scene is given)
      metrics.json                      HUGSIM's metrics (x100) with scene, agent, seed, steps,
                                        termination and the caller's fields (an evaluation's job)

``metrics.json`` is written last (every file atomically), so its presence marks a finished
episode: an interrupted evaluation resumes by skipping the folders that have one."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

from mpa.records.episode import RECORD_ARRAYS, RECORD_JSON, EpisodeRecord
from mpa.sim.rewards import PRINCIPLE_NAMES
from mpa.storage.atomic import write_text

METRICS_JSON, FRAMES_CSV, HUGSIM_DIR, FIGURE = "metrics.json", "frames.csv", "hugsim", "episode.png"
EPISODE_FILES = frozenset(
    {
        RECORD_JSON,
        RECORD_ARRAYS,
        METRICS_JSON,
        FRAMES_CSV,
        FIGURE,
        *(f"{HUGSIM_DIR}/{n}" for n in ("data.pkl", "ground.ply", "scene.ply")),
    }
)
FRAME_COLUMNS = (
    "step",
    "time",
    "nc",
    "dac",
    "ttc",
    "com",
    "score",
    "rc",
    "collision",
    *(f"r_{n}" for n in PRINCIPLE_NAMES),
)


def episode_row(record: EpisodeRecord) -> dict:
    """What metrics.json says of a record: who drove where, how it ended, its metrics."""
    meta = record.meta
    return {
        "scene": meta.get("scene"),
        "agent": meta.get("agent"),
        "seed": meta.get("seed"),
        "steps": record.num_steps,
        "termination": meta.get("termination"),
        **meta.get("metrics", {}),
    }


def frames_csv(record: EpisodeRecord) -> str:
    a = record.arrays
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(FRAME_COLUMNS)
    for i in range(record.num_steps):
        w.writerow(
            [
                i,
                a.timestamps[i],
                *a.frame_metrics[i].round(6),
                a.rc[i],
                int(a.collision[i]),
                *a.rewards[i].round(6),
            ]
        )
    return buf.getvalue()


def write_episode(
    folder: str | Path, record: EpisodeRecord, scene=None, extra: dict | None = None, hugsim: bool = True
) -> dict:
    """Write the episode folder (see the module doc); returns the metrics.json row.

    ``scene``: draw episode.png; ``extra``: fields added to the row (they win over the record's);
    ``hugsim``: also write the HUGSIM-format copy."""
    from mpa.records.hugsim_format import write_hugsim

    folder = Path(folder)
    record.save(folder)
    write_text(folder / FRAMES_CSV, frames_csv(record))
    if hugsim:
        a = record.arrays
        write_hugsim(folder / HUGSIM_DIR, record.hugsim_frames(), a.ground_points, a.obstacle_points)
    if scene is not None:
        from mpa.records.figures import render_episode_png

        render_episode_png(record, scene, folder / FIGURE)
    row = {**episode_row(record), **(extra or {})}
    write_text(folder / METRICS_JSON, json.dumps(row, allow_nan=False))
    return row
