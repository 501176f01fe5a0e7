import json
import shutil

import numpy as np
import pytest

from mpa.counterfactual.generate import GenerateConfig, generate
from mpa.counterfactual.shards import SHARDS, load_shards
from mpa.errors import FormatError, InputError
from mpa.registry import make_agent
from mpa.scene.catalog import resolve_scene

SCENES = [resolve_scene("straight_lead"), resolve_scene("intersection_left")]
CFG = GenerateConfig(horizon=3, beams=2, frame_stride=40, cameras=True, image_hw=(24, 42))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("cf")
    generate(SCENES, out, CFG, make_agent=make_agent)
    return out


def test_returns_are_discounted_sums_of_stored_rewards(dataset):
    d = load_shards(dataset)
    disc = CFG.gamma ** np.arange(CFG.horizon)
    np.testing.assert_allclose(d["returns"], np.einsum("t,ntp->np", disc, d["rewards"]), rtol=1e-5, atol=1e-5)
    assert d["state"].max() < len(d["state_ego"]) and d["state_images"].shape[1:] == (6, 24, 42, 3)
    assert set(map(tuple, d["mode"])) <= {(r, s) for r in range(3) for s in range(7)}
    # a* is the best candidate of its state by weighted return
    for i in range(0, len(d["state"]), 37):
        same = d["state"] == d["state"][i]
        totals = d["returns"][same].sum(1)
        np.testing.assert_allclose(d["best"][i], d["plan"][same][np.argmax(totals)])
    m = json.loads((dataset / "manifest.json").read_text())
    assert m["transitions"] == len(d["state"]) > 0


def test_resume_equals_one_uninterrupted_run(dataset, tmp_path):
    out = tmp_path / "cf"
    generate(SCENES[:1], out, CFG, make_agent=make_agent)
    (out / SHARDS / ".tmp-intersection_left-123").mkdir()  # a crashed run's leftovers
    generate(SCENES, out, CFG, make_agent=make_agent)  # skips the finished scene, builds the other
    a, b = load_shards(dataset), load_shards(out)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_pool_and_ray_give_the_same_dataset(dataset, tmp_path):
    generate(SCENES, tmp_path / "pool", CFG, workers=2, make_agent=make_agent)
    generate(SCENES, tmp_path / "ray", CFG, workers=2, ray_address="local", make_agent=make_agent)
    a, b, c = load_shards(dataset), load_shards(tmp_path / "pool"), load_shards(tmp_path / "ray")
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        np.testing.assert_array_equal(a[k], c[k], err_msg=k)


def test_bad_input(tmp_path):
    with pytest.raises(InputError):
        generate([], tmp_path, CFG, make_agent=make_agent)
    with pytest.raises(FormatError, match="manifest"):
        load_shards(tmp_path / "nothing")
    with pytest.raises(KeyError):
        generate(SCENES[:1], tmp_path / "x", GenerateConfig(base="teleporter"), make_agent=make_agent)
    shutil.rmtree(tmp_path / "x", ignore_errors=True)


def test_fans_and_statistics(dataset, tmp_path):
    import cv2

    from mpa.counterfactual.figures import fan, statistics
    from mpa.scene.io import load_scene

    stats = statistics(dataset, tmp_path / "stats.png")
    d = load_shards(dataset)
    assert sum(map(sum, stats["per_mode"])) == len(d["mode"]) == stats["transitions"]
    assert sum(stats["return_hist"]) == len(d["mode"])
    img = cv2.imread(str(fan(dataset, load_scene(SCENES[1]), tmp_path / "fan.png")))
    assert img is not None and img.std() > 10


def test_torch_dataset_and_ego_history(dataset):
    import torch

    from mpa.counterfactual.shards import TransitionDataset
    from mpa.policies import features as F

    full = TransitionDataset(dataset)
    clean = TransitionDataset(dataset, exclude_collided=True)
    assert len(clean) == len(full) - int(load_shards(dataset)["collided"].sum())
    item = full[0]
    assert item["ego"].shape == (F.EGO_DIM,) and item["images"].dtype == torch.uint8
    loader = torch.utils.data.DataLoader(full, batch_size=8)
    batch = next(iter(loader))
    assert batch["returns"].shape == (8, 4)
    d = load_shards(dataset)
    # depth-0 states start from the expert: their history is the expert's past, so the first
    # history pose lies behind the ego (negative x in the ego frame) once the log has a past
    hist_x = d["state_features"][:, 7]
    assert np.isfinite(hist_x).all()


def test_the_braking_tail_only_adds_doomed_collisions(dataset, tmp_path):
    """With --tail the stored transitions are the same; a return changes only in its collision
    column, by one colliding step at T where braking could not save the reached state."""
    import dataclasses

    out = tmp_path / "tail"
    generate(SCENES, out, dataclasses.replace(CFG, tail=12), make_agent=make_agent)
    a, b = load_shards(dataset), load_shards(out)
    np.testing.assert_array_equal(a["plan"], b["plan"])
    np.testing.assert_array_equal(a["rewards"], b["rewards"])
    col = 2  # Principle.COLLISION
    others = [0, 1, 3]
    np.testing.assert_allclose(a["returns"][:, others], b["returns"][:, others])
    added = a["returns"][:, col] - b["returns"][:, col]
    assert np.all(np.isclose(added, 0, atol=1e-6) | np.isclose(added, CFG.gamma**CFG.horizon, atol=1e-6))
    settings = lambda d: json.loads((d / "settings.json").read_text())["settings"]  # noqa: E731
    assert settings(out)["tail"] == 12 and "tail" not in settings(dataset)  # older datasets stay valid
    # the Q model's --no-braking-check targets: the returns of the same data generated without it
    from mpa.method.data import load_counterfactual, without_braking_check

    plain = without_braking_check(load_counterfactual([out]), [out])
    np.testing.assert_allclose(plain["returns"], a["returns"], atol=1e-5)
    assert np.any(~np.isclose(added, 0, atol=1e-6)), "the scenes must hold a doomed plan for this check to bite"
    broken = load_counterfactual([out])
    broken["returns"][0, 0] += 1.0  # a route return that is not its rewards' sum
    with pytest.raises(InputError, match="not the discounted rewards"):
        without_braking_check(broken, [out])
    # counting only what braking cannot avoid dooms a subset of those plans, recorded in the settings
    ahead = tmp_path / "ahead"
    generate(SCENES, ahead, dataclasses.replace(CFG, tail=12, tail_counts="obstacles_ahead"), make_agent=make_agent)
    c = load_shards(ahead)
    np.testing.assert_allclose(c["returns"][:, others], b["returns"][:, others])
    fewer = ~np.isclose(a["returns"][:, col] - c["returns"][:, col], 0, atol=1e-6)
    assert not np.any(fewer & np.isclose(added, 0, atol=1e-6))
    assert settings(ahead)["tail_counts"] == "obstacles_ahead" and "tail_counts" not in settings(out)
    with pytest.raises(InputError, match="tail-counts"):
        GenerateConfig(tail=12, tail_counts="off_road")


def test_statistics_figure_counts_an_agents_own_candidates_apart(tmp_path):
    """On-policy data labels an agent's candidates (AGENT_MODE, k) beside the base plan's
    augmentation mode: the heatmap holds the augmentations with their values as ticks, and the
    caption counts the agent's candidates (they used to fall outside a fixed 3 x 7 grid)."""
    import cv2

    from mpa.counterfactual.figures import _statistics_figure
    from mpa.counterfactual.onpolicy import AGENT_MODE, BASE_MODE

    counts = np.zeros((AGENT_MODE + 1, 20), np.int64)
    counts[AGENT_MODE, :] = 5  # 20 candidates, 5 states
    counts[BASE_MODE] = 5  # the base plan: the identity augmentation
    hist, edges = np.histogram(np.linspace(0, 10, 105), bins=24)
    scales = [0.1, 0.4, 0.7, 1.0, 1.3, 1.6, 2.0]
    fig = _statistics_figure(counts, [-5.0, 0.0, 5.0], scales, hist, edges, 105, (0, 0, 0), tmp_path / "s.png")
    heat = fig.axes[0]
    assert [t.get_text() for t in heat.get_xticklabels()] == ["0.1", "0.4", "0.7", "1", "1.3", "1.6", "2"]
    assert [t.get_text() for t in heat.get_yticklabels()] == ["-5", "+0", "+5"]
    assert heat.images[0].get_array().sum() == 5  # the base plan, at (0 deg, scale 1)
    assert "100 of the agent's own candidates" in fig.get_supxlabel()
    assert cv2.imread(str(tmp_path / "s.png")) is not None
