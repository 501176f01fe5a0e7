from pathlib import Path

import numpy as np
import pytest

from mpa.scene.model import AgentSpec, Lane, Scene

DATA = Path(__file__).parent / "data"
REPO = Path(__file__).resolve().parents[1]


def straight_scene(agents=(), agent_rows=None, obstacles=None, length=200.0, steps=80) -> Scene:
    """A synthetic straight road along +x (lane centre y = 0), built in code."""
    lane = Lane("l0", np.stack([np.linspace(-10, length, 50), np.zeros(50)], -1), 3.5, (), 13.9)
    route = np.stack([np.linspace(0, length - 20, int(length - 20) + 1), np.zeros(int(length - 20) + 1)], -1)
    ego_log = np.zeros((steps, 4))
    ego_log[:, 0] = np.arange(steps) * 2.0
    ego_log[:, 3] = 8.0
    a = len(agents)
    rows = np.zeros((a, steps, 4)) if agent_rows is None else agent_rows
    gx, gy = np.meshgrid(np.arange(-10, length, 0.5), np.arange(-3.5, 3.5, 0.5), indexing="ij")
    ground = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], -1)
    return Scene(
        id="synthetic",
        lanes=(lane,),
        drivable_area=(np.array([[-10, -3.5], [length, -3.5], [length, 3.5], [-10, 3.5]]),),
        route=route,
        ego_log=ego_log,
        agents=tuple(agents),
        agent_log=rows,
        agent_log_valid=np.ones((a, steps), bool),
        ground_points=ground,
        obstacle_points=np.zeros((0, 3)) if obstacles is None else obstacles,
    )


@pytest.fixture
def empty_road() -> Scene:
    return straight_scene()


def car(id_, controller="log", **params):
    return AgentSpec(id_, "car", 4.5, 1.9, 1.6, controller, params)


def run_cli(*args):
    """``mpa ARGS`` in this process (paths and numbers may be passed as they are)."""
    from typer.testing import CliRunner

    from mpa.cli import app

    return CliRunner().invoke(app, [str(a) for a in args])


def assert_refused(result, *fragments):
    """Exit 2, an `error:` line naming the problem (each fragment), no traceback."""
    assert result.exit_code == 2, (result.exit_code, result.output, result.exception)
    assert "Traceback" not in result.output
    text = result.output.replace("\n", " ")
    assert "error: " in text or "Error" in text, result.output
    for f in fragments:
        assert f in text, (f, result.output)


def make_episode(
    n=8,
    speed=4.0,
    objs=None,
    names=None,
    ground=None,
    scene=None,
    plan_fn=None,
    dt=0.25,
    plan_dt=0.5,
    ground_length=100.0,
    rc_end=0.5,
):
    """A synthetic ScoringEpisode: the ego drives +x at ``speed``; plan = 6 points ``plan_dt``
    apart; objs: (n, N, 7) boxes per frame; ground: a strip along the road unless given."""
    from mpa.metrics.episode import ScoringEpisode

    t = np.arange(n) * dt
    ego = np.zeros((n, 7))
    ego[:, 0] = speed * t
    ego[:, 3:6] = [1.6, 3.0, 1.5]
    k = np.arange(1, 7) * plan_dt
    plan = np.zeros((n, 6, 3))
    plan[:, :, 0] = ego[:, None, 0] + speed * k
    if plan_fn is not None:
        plan = plan_fn(plan, ego)
    if objs is None:
        objs = np.zeros((n, 0, 7))
    names = names or ["car"] * objs.shape[1]
    if ground is None:
        gx, gy = np.meshgrid(np.arange(-10, ground_length, 0.3), np.arange(-3, 3, 0.3), indexing="ij")
        ground = np.stack([gx.ravel(), gy.ravel()], -1)
    return ScoringEpisode(
        timestamps=t,
        is_key_frame=np.ones(n, bool),
        ego_box=ego,
        obj_boxes=objs,
        obj_valid=np.ones(objs.shape[:2], bool),
        obj_is_car=np.array([[nm == "car" for nm in names]] * n).reshape(n, -1),
        plan=plan,
        plan_len=np.full(n, 6),
        plan_dt=np.full(n, plan_dt),
        rc=np.linspace(0.1, rc_end, n),
        ground_xy=ground,
        scene_xyz=np.zeros((0, 3)) if scene is None else scene,
    )
