"""Our scorer against HUGSIM's own evaluator (expected.json), and against a brute-force
shapely port of HUGSIM's ScoreCalculator loop on the same episodes."""

import json

import numpy as np
import pytest
from shapely.geometry import Polygon

from mpa.metrics.hugsim import score_episode
from mpa.records.hugsim_format import episode_from_hugsim
from tests.conftest import DATA

CASES = sorted(p for p in (DATA / "hugsim_episodes").iterdir() if p.is_dir())


@pytest.mark.parametrize("case", CASES, ids=lambda p: p.name)
def test_reference_episode_scores_match_hugsim(case):
    expected = json.loads((case / "expected.json").read_text())
    got = score_episode(episode_from_hugsim(case)).as_dict()
    for key, value in expected.items():
        assert got[key] == pytest.approx(value, abs=0.01), key


def _rect(x, y, w, l, yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    pts = [
        (x + dx * c - dy * s, y + dx * s + dy * c)
        for dx, dy in ((l / 2, w / 2), (l / 2, -w / 2), (-l / 2, -w / 2), (-l / 2, w / 2))
    ]
    return Polygon(pts)


def test_nc_matches_a_shapely_brute_force_on_case0():
    ep = episode_from_hugsim(CASES[0])
    from mpa.metrics.hugsim import ScoreConfig, no_collision, prepare

    pf = prepare(ep, ScoreConfig())
    ours = no_collision(pf, ScoreConfig()).value
    brute = np.ones(len(pf.traj))
    for i in range(len(pf.traj)):  # reference loop, deliberately unvectorized
        e = pf.ego_box[i]
        for k in np.flatnonzero(pf.mask[i]):
            x, y, yaw = pf.traj[i, k]
            ego = _rect(x, y, e[3], e[4], yaw)
            f = pf.obs_frame[i, k]
            for j in np.flatnonzero(ep.obj_valid[f] & ep.obj_is_car[f]):
                b = ep.obj_boxes[f, j]
                if ego.intersects(_rect(b[0], b[1], b[3], b[4], b[6])):
                    brute[i] = 0.0
            pts = ep.scene_xyz
            c, s = np.cos(yaw), np.sin(yaw)
            lx = c * (pts[:, 0] - x) + s * (pts[:, 1] - y)
            ly = -s * (pts[:, 0] - x) + c * (pts[:, 1] - y)
            inside = (np.abs(lx) < e[4] / 2) & (np.abs(ly) < e[3] / 2) & (pts[:, 2] > e[2]) & (pts[:, 2] < e[2] + e[5])
            if inside.sum() > 100:
                brute[i] = 0.0
    np.testing.assert_array_equal(ours, brute)
