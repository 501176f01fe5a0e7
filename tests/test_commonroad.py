import json
import subprocess
import sys

import numpy as np
import pytest

from mpa.errors import FormatError
from mpa.scene.io import load_scene
from mpa.suite.commonroad_import import import_commonroad
from tests.conftest import DATA

CR = DATA / "commonroad"


@pytest.fixture(scope="module")
def us101():
    return import_commonroad(CR / "USA_US101-3_3_T-1.xml")


def test_lanelets_obstacles_and_planning_problem_are_imported(us101):
    from commonroad.common.file_reader import CommonRoadFileReader

    scenario, problems = CommonRoadFileReader(str(CR / "USA_US101-3_3_T-1.xml")).open()
    assert len(us101.lanes) == len(scenario.lanelet_network.lanelets)
    assert us101.num_agents == len(scenario.dynamic_obstacles)
    offset = np.asarray(us101.meta["offset"])
    pp = next(iter(problems.planning_problem_dict.values()))
    np.testing.assert_allclose(us101.ego_log[0, :2], np.asarray(pp.initial_state.position) - offset, atol=1e-6)
    # resampled to 0.25 s: row 4 (t = 1 s) is the recorded state at time step 10 (dt = 0.1 s)
    obs = scenario.dynamic_obstacles[0]
    st = obs.prediction.trajectory.state_at_time_step(10)
    np.testing.assert_allclose(us101.agent_log[0, 4, :2], np.asarray(st.position) - offset, atol=1e-6)
    assert us101.agents[0].controller == "log_idm"


def test_imported_scene_round_trips_and_drives(tmp_path, us101):
    from mpa.episodes.runner import run_episode
    from mpa.registry import make_agent
    from mpa.scene.io import save_scene

    folder = save_scene(us101, tmp_path / "us101")
    loaded = load_scene(folder)
    assert len(loaded.splats) == len(us101.splats) and len(loaded.ground_points) > 1000
    rec = run_episode(loaded, make_agent("route-follower"), seed=0)
    assert rec.meta["termination"] == "route_complete" and not rec.arrays.collision.any()
    # recordings end after ~3 s; the agents go on with IDM and stay on the road
    assert rec.arrays.agent_valid[-1].sum() > 0


def test_recorded_vehicle_as_ego():
    scene = import_commonroad(CR / "ZAM_Tutorial-1_2_T-1.xml", ego_obstacle=44)
    assert scene.num_agents == 2  # the other dynamic car + the static obstacle


def test_bad_commonroad_files_are_named(tmp_path):
    bad = tmp_path / "broken.xml"
    bad.write_text((CR / "ZAM_Tutorial-1_2_T-1.xml").read_text()[:5000])
    with pytest.raises(FormatError, match="broken.xml"):
        import_commonroad(bad)
    text = (CR / "ZAM_Tutorial-1_2_T-1.xml").read_text()
    start = text.index("<planningProblem")
    end = text.index("</planningProblem>") + len("</planningProblem>")
    nopp = tmp_path / "no_problem.xml"
    nopp.write_text(text[:start] + text[end:])
    with pytest.raises(FormatError) as err:
        import_commonroad(nopp)
    assert err.value.field == "planningProblem"
    with pytest.raises(FormatError) as err:
        import_commonroad(CR / "ZAM_Tutorial-1_2_T-1.xml", ego_obstacle=999)
    assert err.value.field == "dynamicObstacle[999]"


def test_cli_import_writes_a_whole_folder(tmp_path):
    out = tmp_path / "tut"
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "mpa.cli",
            "scenes",
            "import-commonroad",
            str(CR / "ZAM_Tutorial-1_2_T-1.xml"),
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["id"] == "ZAM_Tutorial-1_2_T-1"
    assert {p.name for p in out.iterdir()} == {"scene.json", "arrays.safetensors", "splats.ply"}
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp")]
