"""Result figures: grouped bars of a metric per agent and split, with the std over seeds."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from mpa.render.canvas import write_png

COLORS = [
    (66, 133, 244),
    (219, 68, 55),
    (244, 180, 0),
    (15, 157, 88),
    (171, 71, 188),
    (0, 172, 193),
    (255, 112, 67),
    (121, 85, 72),
    (96, 125, 139),
    (233, 30, 99),
    (139, 195, 74),
    (63, 81, 181),
]


def metric_bars(summary: dict, agents: list[str], path: Path, metric: str = "hdscore", title: str = "") -> Path:
    splits = sorted({s for a in agents for s in summary.get(a, {})})
    w, h, m, top = 120 + 95 * len(agents) * max(len(splits), 1), 360, 50, 40
    img = np.full((h, w, 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    y0, y1 = h - m - 40, top
    cv2.line(img, (m, y0), (w - 10, y0), (0, 0, 0), 1)
    for v in (0, 25, 50, 75, 100):
        y = int(y0 - (y0 - y1) * v / 100)
        cv2.line(img, (m - 4, y), (w - 10, y), (225, 225, 225), 1)
        cv2.putText(img, str(v), (8, y + 4), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    group_w = (w - m - 20) / max(len(splits), 1)
    bar_w = group_w / (len(agents) + 1)
    for gi, split in enumerate(splits):
        gx = m + 10 + gi * group_w
        cv2.putText(img, split, (int(gx), h - 22), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        for ai, agent in enumerate(agents):
            e = summary.get(agent, {}).get(split)
            if e is None:
                continue
            mean, std = e[metric]["mean"], e[metric]["std"]
            x = int(gx + ai * bar_w)
            y = int(y0 - (y0 - y1) * mean / 100)
            cv2.rectangle(img, (x, y), (int(x + bar_w * 0.85), y0), COLORS[ai % len(COLORS)][::-1], -1)
            ys = [int(y0 - (y0 - y1) * v / 100) for v in (mean - std, mean + std)]
            xc = int(x + bar_w * 0.42)
            cv2.line(img, (xc, ys[0]), (xc, ys[1]), (0, 0, 0), 1)
            cv2.putText(img, f"{mean:.0f}", (x, y - 4), font, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    for ai, agent in enumerate(agents):  # legend
        x = m + 10 + (ai % 5) * 150
        y = 14 + 14 * (ai // 5)
        cv2.rectangle(img, (x, y - 8), (x + 10, y), COLORS[ai % len(COLORS)][::-1], -1)
        cv2.putText(img, agent, (x + 14, y), font, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, title or f"{metric} (mean +- std over seeds)", (m, h - 6), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return write_png(path, img[..., ::-1])
