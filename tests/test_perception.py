"""The geometric BEV perception: its sampling grid is the rig's pinhole projection (by hand),
each camera feeds only the cells it sees, training learns the raster and round-trips, bad
checkpoints are refused, and a Q model holds it frozen as its scene encoder."""

import json
import math

import numpy as np
import pytest
import torch

from mpa.errors import FormatError, InputError
from mpa.policies.dataset import build_dataset
from mpa.policies.perception import (
    BEVPerception,
    PerceptionConfig,
    cell_centres,
    load_perception,
    sampling_grid,
    save_perception,
)
from mpa.policies.train import TrainConfig
from mpa.scene.catalog import resolve_scene
from tests.conftest import assert_refused, run_cli

CAMS = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK_RIGHT", "CAM_BACK")


def test_the_sampling_grid_is_the_pinhole_projection_worked_by_hand():
    cfg = PerceptionConfig(image_hw=(48, 84), bev_size=32, bev_res=1.5, heights=(0.0, 1.6))
    grid, seen = sampling_grid(cfg)
    n = cfg.bev_size
    assert grid.shape == (6, 2 * n, n, 2) and seen.shape == (6, 2, n, n)
    # CAM_FRONT: at x = 1.7 m, z = 1.5 m, facing forward, 65 deg wide: fx = 42 / tan(32.5 deg)
    fx = 42.0 / math.tan(math.radians(32.5))
    for row, col, k in ((2, 17, 0), (10, 12, 1), (14, 16, 0)):
        fwd = (0.75 * n - row - 0.5) * 1.5
        left = (n / 2 - col - 0.5) * 1.5
        z = (0.0, 1.6)[k]
        u = fx * -left / (fwd - 1.7) + 42.0  # right of the image is -left
        v = fx * (1.5 - z) / (fwd - 1.7) + 24.0  # down is below the camera
        assert seen[0, k, row, col]
        np.testing.assert_allclose(grid[0, k * n + row, col], [u / 84 * 2 - 1, v / 48 * 2 - 1], atol=1e-5)
    # the road 3.6 m ahead of the camera is below its image: v = fx * 1.5 / 3.55 + 24 > 48
    assert not seen[0, 0, 20, 16]
    # a cell 9 m behind the ego is not in front of the front camera; the back camera sees it
    behind = int(0.75 * n + 6)
    assert not seen[0, :, behind, n // 2].any() and seen[5, 0, behind, n // 2]
    assert (grid[0, behind, n // 2] == 2.0).all()  # unseen: outside grid_sample's -1..1
    from mpa.sim.observers import BEVRasterObserver

    fwd, left = cell_centres(n, 1.5)  # the raster's own cell centres, with the ego at the origin
    _, want_fwd, want_left = BEVRasterObserver(n, 1.5)._pixel_centres_world(np.zeros(3))
    np.testing.assert_allclose(fwd, want_fwd)
    np.testing.assert_allclose(left, want_left)
    assert fwd[0, 0] == pytest.approx(35.25) and left[0, 0] == pytest.approx(23.25)  # top left: ahead, left


def test_each_camera_changes_only_the_cells_it_sees():
    """The lift is geometric: the back camera's pixels reach only cells within the BEV CNN's
    reach (4 layers of 3 x 3: 4 cells) of a cell that camera sees; a learned-query lift mixes
    every camera into every cell."""
    torch.manual_seed(0)
    cfg = PerceptionConfig(image_hw=(24, 42), bev_size=16, bev_grid=4)
    model = BEVPerception(cfg).eval()
    images = torch.randint(0, 255, (1, 6, 24, 42, 3), dtype=torch.uint8)
    changed = images.clone()
    changed[0, CAMS.index("CAM_BACK")] = torch.randint(0, 255, (24, 42, 3), dtype=torch.uint8)
    with torch.no_grad():
        diff = (model(images)[1] - model(changed)[1]).abs().amax((0, 1)).numpy()  # (S, S)
    seen = model.seen[CAMS.index("CAM_BACK")].amax(0).numpy() > 0
    rows, cols = np.nonzero(seen)
    near = np.zeros_like(seen)
    for r, c in zip(rows, cols):
        near[max(r - 4, 0) : r + 5, max(c - 4, 0) : c + 5] = True
    assert diff[seen].max() > 1e-4  # what it sees changes
    assert diff[~near].max() < 1e-6  # far from everything it sees: nothing
    assert (~near).sum() > 0.3 * near.size  # and that region is large (the road ahead)


@pytest.fixture(scope="module")
def expert_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("expert")
    build_dataset([resolve_scene("straight_lead")], out / "train.zarr", (24, 42), stride=2)
    build_dataset([resolve_scene("intersection_left")], out / "val.zarr", (24, 42), stride=3)
    return out


def test_training_learns_the_raster_and_round_trips(expert_data, tmp_path):
    out = tmp_path / "perception"
    result = run_cli(
        "train", "perception", "--data", expert_data, "--out", out, "--epochs", 6, "--batch-size", 8, "--seed", 0
    )
    assert result.exit_code == 0, result.output
    history = json.loads((out / "history.json").read_text())
    assert history[-1]["bev"] < 0.7 * history[0]["bev"]  # the raster is learned
    assert all(math.isfinite(row["val_bce"]) for row in history)
    meta = json.loads((out / "config.json").read_text())
    assert meta["kind"] == "perception" and meta["config"]["image_hw"] == [24, 42]
    assert meta["training"]["provenance"]["data"][0]["zarr_sha256"]  # the expert data it learned from
    model = load_perception(out)
    again = load_perception(out)
    images = torch.randint(0, 255, (2, 6, 24, 42, 3), dtype=torch.uint8)
    with torch.no_grad():
        assert torch.equal(model(images)[1], again(images)[1])
    assert model.grid.shape == (6, 3 * 32, 32, 2)  # the geometry is rebuilt from the settings


def test_bad_perception_inputs_are_refused(expert_data, tmp_path):
    model = BEVPerception(PerceptionConfig(image_hw=(24, 42)))
    with pytest.raises(InputError, match=r"images must be \(B, 6, 24, 42, 3\)"):
        model(torch.zeros(1, 6, 48, 84, 3, dtype=torch.uint8))
    folder = save_perception(model, tmp_path / "p")
    meta = json.loads((folder / "config.json").read_text())
    meta["config"]["cameras"] = 5
    (folder / "config.json").write_text(json.dumps(meta))
    with pytest.raises(FormatError, match="config.cameras"):
        load_perception(folder)
    assert_refused(run_cli("train", "perception", "--data", tmp_path / "none", "--out", tmp_path / "o"), "train.zarr")
    (tmp_path / "o2").mkdir()
    (tmp_path / "o2" / "mine.txt").write_text("keep")
    assert_refused(run_cli("train", "perception", "--data", expert_data, "--out", tmp_path / "o2"), "o2")
    assert (tmp_path / "o2" / "mine.txt").read_text() == "keep"


def test_a_q_model_holds_the_perception_frozen(tmp_path):
    from mpa.counterfactual.generate import GenerateConfig, generate
    from mpa.method.checkpoint import load_model
    from mpa.method.train import train_value
    from mpa.registry import make_agent

    data = tmp_path / "cf"
    cfg = GenerateConfig(base="ad-mlp", horizon=2, beams=1, frame_stride=30, cameras=True, image_hw=(48, 84))
    generate([resolve_scene("straight_lead")], data, cfg, make_agent=make_agent)
    torch.manual_seed(1)
    perception = BEVPerception(PerceptionConfig())
    save_perception(perception, tmp_path / "perception")
    out = tmp_path / "value"
    train_value([data], out, TrainConfig(epochs=2, batch_size=16), encoder=tmp_path / "perception", device="cpu")
    q = load_model(out, "value", device="cpu")
    assert q.cfg.encoder == "perception"
    for k, v in perception.state_dict().items():  # frozen: the perception's weights, unchanged
        assert torch.equal(q.encoder.state_dict()[k], v), k
    images = torch.randint(0, 255, (2, 6, 48, 84, 3), dtype=torch.uint8)
    tokens, probabilities = q.scene(images)
    with torch.no_grad():
        want_tokens, logits = perception(images)
    torch.testing.assert_close(tokens, want_tokens)
    torch.testing.assert_close(probabilities, torch.sigmoid(logits))
    assert json.loads((out / "config.json").read_text())["training"]["encoder"] == str(tmp_path / "perception")
    small = tmp_path / "small"  # a perception of another raster than the Q model's settings allow
    save_perception(BEVPerception(PerceptionConfig(image_hw=(24, 42))), small)
    with pytest.raises(InputError):
        train_value([data], tmp_path / "v2", TrainConfig(epochs=1, batch_size=16), encoder=small, device="cpu")
