import json

import numpy as np
import pytest

from mpa.agents.route_follower import RouteFollower
from mpa.config import SimConfig
from mpa.episodes.runner import run_episode
from mpa.errors import FormatError, InputError
from mpa.registry import make_agent
from mpa.scene.io import load_scene, save_scene
from mpa.sim.engine import Engine
from mpa.suite.generator import LAYOUTS, build_scene
from tests.conftest import REPO


def test_generator_is_deterministic():
    a, b = build_scene(7, "B", "merge"), build_scene(7, "B", "merge")
    assert a.id == b.id
    np.testing.assert_array_equal(a.ego_log, b.ego_log)
    np.testing.assert_array_equal(a.agent_log, b.agent_log)
    np.testing.assert_array_equal(a.splats.means, b.splats.means)
    c = build_scene(8, "B", "merge")
    assert not np.array_equal(a.splats.means[:100], c.splats.means[:100])


def test_towns_drive_on_opposite_sides():
    for town, sign in (("A", 1.0), ("B", -1.0)):  # A keeps left (y > 0 heading +x), B keeps right
        s = build_scene(3, town, "straight")
        assert np.sign(np.median(s.route[:, 1])) == sign
        assert s.town == town and s.lanes[0].width == (3.2 if town == "A" else 3.7)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_each_layout_builds_with_splat_derived_geometry(layout, tmp_path):
    s = build_scene(11, "A", layout)
    folder = save_scene(s, tmp_path / s.id)
    loaded = load_scene(folder)
    assert len(loaded.ground_points) > 1000 and len(loaded.obstacle_points) > 1000
    assert loaded.meta["layout"] == layout
    rec = run_episode(loaded, make_agent("route-follower"), seed=0)
    assert rec.meta["termination"] == "route_complete" and not rec.arrays.collision.any()


def test_ego_driving_into_a_building_is_a_static_collision():
    from mpa.render.splats import Semantic

    s = build_scene(3, "B", "straight")
    eng = Engine(s, SimConfig(traffic_jitter=0.0, off_route_distance=50.0))
    walls = s.splats.means[(s.splats.semantic == Semantic.BUILDING) & (s.splats.means[:, 2] < 1.0)]
    walls = walls[walls[:, 1] < 0]

    # a point in the middle of a façade (walls on both sides of it)
    def inside_a_facade(p):
        return len(np.unique(np.round(walls[np.abs(walls[:, 0] - p[0]) < 1.2, 0], 2))) >= 11  # 0.2 m spacing

    mid = [p for p in walls[np.argsort(np.abs(walls[:, 0] - 60.0))][:400] if inside_a_facade(p)]
    target = mid[0]
    st = eng.reset(1)
    st = st.replace(ego=np.array([[target[0], target[1] + 4.0, -np.pi / 2, 4.0, 0.0]]), progress=np.array([60.0]))
    hit = False
    for _ in range(8):
        st, out = eng.step(st, np.zeros((1, 2)))
        hit |= bool(out.collision_static[0])
    assert hit


def test_bad_generator_arguments():
    with pytest.raises(InputError):
        build_scene(0, "C")
    with pytest.raises(InputError):
        build_scene(0, "A", "spiral")
    with pytest.raises(InputError):
        build_scene(0, "A", safety="meteor")


def test_route_leaving_the_drivable_area_is_rejected(tmp_path):
    from safetensors.numpy import load_file, save_file

    from mpa.scene.builders import BUILDERS

    folder = save_scene(BUILDERS["straight_lead"](steps=20), tmp_path / "s")
    arrays = load_file(str(folder / "arrays.safetensors"))
    arrays["route"][50, 1] = 40.0
    save_file(arrays, str(folder / "arrays.safetensors"))
    with pytest.raises(FormatError) as err:
        load_scene(folder)
    assert err.value.field == "route[50]"


@pytest.fixture(scope="session")
def default_suite(tmp_path_factory):
    from mpa.suite import build as suite

    out = tmp_path_factory.mktemp("suite")
    results = suite.build_jobs(suite.suite_jobs("default", 0), out, workers=2)
    return out, results


@pytest.mark.slow
def test_default_suite_matches_the_manifest_and_is_feasible(default_suite):
    out, results = default_suite
    manifest = json.loads((REPO / "scenes" / "manifest.json").read_text())
    listed = {e["id"] for e in manifest["scenes"] if e["split"] not in ("demo", "in_domain")}
    assert {r["id"] for r in results} == listed
    for r in results:
        scene = load_scene(out / r["id"])
        rec = run_episode(scene, make_agent("route-follower"), seed=0)
        assert rec.meta["termination"] == "route_complete", r["id"]
        assert rec.meta["metrics"]["rc"] == 100.0 and not rec.arrays.collision.any(), r["id"]
        if r["safety"]:  # safety-critical and adversarial validation scenes: a real conflict
            naive = run_episode(scene, RouteFollower(ignore_agents=True), seed=0)
            assert naive.meta["termination"] == "collision_agent", r["id"]


def test_presets_have_the_paper_split_sizes():
    from mpa.suite.build import PRESETS, suite_jobs

    for name, sizes in PRESETS.items():
        jobs = suite_jobs(name, 0)
        counts = {s: sum(j.split == s for j in jobs) for s in ("train", "unseen", "safety_critical")}
        assert counts == {k: sizes[k] for k in counts}
        assert {j.town for j in jobs if j.split == "safety_critical"} == {"A", "B"}
    assert {k: PRESETS["paper"][k] for k in ("train", "in_domain", "unseen", "safety_critical")} == {
        "train": 290,
        "in_domain": 70,
        "unseen": 70,
        "safety_critical": 10,
    }


def test_the_validation_split_is_in_the_training_town_and_disjoint_from_every_other_split():
    from mpa.suite.build import PRESETS, suite_jobs
    from mpa.suite.generator import LAYOUTS, SAFETY_KINDS

    for name, sizes in PRESETS.items():
        jobs = suite_jobs(name, 0)
        val = [j for j in jobs if j.split == "validation"]
        assert len(val) == sizes["validation"] + sizes["validation_adversarial"]
        assert {j.town for j in val} == {"A"}  # the town the models train in
        nominal, adversarial = [j for j in val if j.safety is None], [j for j in val if j.safety]
        assert {j.layout for j in nominal} == set(LAYOUTS[: len(nominal)])  # every layout (default: 6 of 6)
        assert {j.safety for j in adversarial} == set(SAFETY_KINDS[: len(adversarial)])
        others = {j.seed for j in jobs if j.split != "validation"}
        assert not others & {j.seed for j in val} and len({j.seed for j in jobs}) == len(jobs)
        # growing the validation split leaves every other split's scenes as they were
        bigger = dict(sizes, validation=sizes["validation"] + 3)
        PRESETS["_grown"] = bigger
        try:
            grown = suite_jobs("_grown", 0)
        finally:
            del PRESETS["_grown"]
        assert [j for j in grown if j.split != "validation"] == [j for j in jobs if j.split != "validation"]
    manifest = json.loads((REPO / "scenes" / "manifest.json").read_text())
    listed = {}
    for e in manifest["scenes"]:
        listed.setdefault(e["split"], set()).add(e["id"])
    assert listed["validation"] and not listed["validation"] & set().union(
        *(ids for split, ids in listed.items() if split != "validation")
    )


def test_the_adversarial_training_split_is_in_the_training_town_and_disjoint_from_every_other_split():
    """train_adversarial: the five adversary kinds in town A, for the models' data; growing it (or
    the safety-critical split, 30 scenes over both towns) leaves every other split as it was."""
    from mpa.suite.build import PRESETS, suite_jobs
    from mpa.suite.generator import SAFETY_KINDS

    for name, sizes in PRESETS.items():
        jobs = suite_jobs(name, 0)
        adv = [j for j in jobs if j.split == "train_adversarial"]
        assert len(adv) == sizes["train_adversarial"] and {j.town for j in adv} == {"A"}
        assert {j.safety for j in adv} == set(SAFETY_KINDS) and all(j.layout is None for j in adv)
        assert not {j.seed for j in adv} & {j.seed for j in jobs if j.split != "train_adversarial"}
        for split in ("train_adversarial", "safety_critical"):
            PRESETS["_grown"] = dict(sizes, **{split: sizes[split] + 4})
            try:
                grown = suite_jobs("_grown", 0)
            finally:
                del PRESETS["_grown"]
            assert [j for j in grown if j.split != split] == [j for j in jobs if j.split != split]
            assert [j for j in grown if j.split == split][: sizes[split]] == [j for j in jobs if j.split == split]
    assert PRESETS["default"]["safety_critical"] >= 30
    sc = [j for j in suite_jobs("default", 0) if j.split == "safety_critical"]
    for town in "AB":  # every kind in both towns
        assert {j.safety for j in sc if j.town == town} == set(SAFETY_KINDS)


def test_cli_build_count_writes_scenes_and_a_manifest(tmp_path):
    import subprocess
    import sys

    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "mpa.cli",
            "scenes",
            "build",
            "--out",
            str(tmp_path),
            "--count",
            "2",
            "--town",
            "B",
            "--safety-critical",
            "--seed",
            "4",
            "--workers",
            "1",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert [e["split"] for e in manifest["scenes"]] == ["safety_critical"] * 2
    for e in manifest["scenes"]:
        assert load_scene(tmp_path / e["path"]).meta["safety"] in ("sudden_brake", "cut_in")
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp")]
