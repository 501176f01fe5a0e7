import numpy as np
from shapely.geometry import Polygon

from mpa._points_kernel import PointGrid, cell_occupancy, count_in_boxes
from mpa.geometry import box_corners, boxes_overlap, ego_to_world, points_in_boxes_count, world_to_ego


def test_frames_round_trip():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(4, 6, 2))
    pose = rng.normal(size=(4, 3))
    np.testing.assert_allclose(world_to_ego(ego_to_world(pts, pose), pose), pts, atol=1e-12)


def test_box_overlap_matches_shapely():
    rng = np.random.default_rng(1)
    a = np.column_stack(
        [rng.uniform(-5, 5, (400, 2)), rng.uniform(-3, 3, 400), rng.uniform(1, 5, 400), rng.uniform(1, 3, 400)]
    )
    b = np.column_stack(
        [rng.uniform(-5, 5, (400, 2)), rng.uniform(-3, 3, 400), rng.uniform(1, 5, 400), rng.uniform(1, 3, 400)]
    )
    ours = boxes_overlap(a, b)
    ref = [Polygon(box_corners(x)).intersects(Polygon(box_corners(y))) for x, y in zip(a, b)]
    np.testing.assert_array_equal(ours, ref)
    assert 50 < ours.sum() < 350  # both outcomes are exercised


def test_touching_boxes_overlap_like_shapely():
    a = np.array([0.0, 0.0, 0.0, 2.0, 2.0])
    b = np.array([2.0, 0.0, 0.0, 2.0, 2.0])
    assert boxes_overlap(a, b) and Polygon(box_corners(a)).intersects(Polygon(box_corners(b)))


def test_compiled_point_counts_match_brute_force():
    rng = np.random.default_rng(2)
    pts = np.column_stack([rng.uniform(-20, 20, (5000, 2)), rng.uniform(0, 3, 5000)])
    boxes = np.column_stack(
        [
            rng.uniform(-22, 22, (300, 2)),
            np.zeros(300),
            np.full(300, 1.6),
            np.full(300, 3.0),
            np.full(300, 1.5),
            rng.uniform(-3, 3, 300),
        ]
    )
    brute = []
    for b in boxes:  # the obvious loop
        c, s = np.cos(b[6]), np.sin(b[6])
        lx = c * (pts[:, 0] - b[0]) + s * (pts[:, 1] - b[1])
        ly = -s * (pts[:, 0] - b[0]) + c * (pts[:, 1] - b[1])
        brute.append(int(((np.abs(lx) < 1.5) & (np.abs(ly) < 0.8) & (pts[:, 2] > 0) & (pts[:, 2] < 1.5)).sum()))
    np.testing.assert_array_equal(count_in_boxes(PointGrid.build(pts), boxes), brute)
    np.testing.assert_array_equal(points_in_boxes_count(pts, boxes), brute)
    assert max(brute) > 10


def test_cell_occupancy_matches_brute_force():
    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(-10, 10, (800, 2)), np.zeros(800)])
    poses = np.column_stack([rng.uniform(-10, 10, (200, 2)), rng.uniform(-3, 3, 200)])
    occ = cell_occupancy(PointGrid.build(pts), poses, np.full(200, 3.0), np.full(200, 1.6), 2, 2)
    for i, (x, y, yaw) in enumerate(poses):
        c, s = np.cos(yaw), np.sin(yaw)
        lx = c * (pts[:, 0] - x) + s * (pts[:, 1] - y)
        ly = -s * (pts[:, 0] - x) + c * (pts[:, 1] - y)
        xb, yb = np.linspace(-1.5, 1.5, 3), np.linspace(-0.8, 0.8, 3)
        for a in range(2):
            for b in range(2):
                want = ((xb[a] < lx) & (lx < xb[a + 1]) & (yb[b] < ly) & (ly < yb[b + 1])).any()
                assert occ[i, a * 2 + b] == want
    assert 0 < occ.mean() < 1


def test_the_two_box_layouts_are_named_once():
    """HUGSIM's (x, y, z, w, l, h, yaw) and the planar (x, y, yaw, l, w), converted by name."""
    from mpa.geometry import Box, PlanarBox, hugsim_boxes, planar_boxes, planar_of

    b7 = hugsim_boxes(1.0, 2.0, 0.0, 1.6, 3.0, 1.5, 0.3)
    np.testing.assert_array_equal(b7, [1.0, 2.0, 0.0, 1.6, 3.0, 1.5, 0.3])
    np.testing.assert_array_equal(planar_of(b7), [1.0, 2.0, 0.3, 3.0, 1.6])
    np.testing.assert_array_equal(planar_of(b7), planar_boxes(1.0, 2.0, 0.3, 3.0, 1.6))
    assert (Box.W, Box.L, Box.YAW) == (3, 4, 6) and (PlanarBox.YAW, PlanarBox.L, PlanarBox.W) == (2, 3, 4)
    many = hugsim_boxes(np.arange(3)[:, None], 0.0, 0.0, 2.0, 4.0, 1.0, np.zeros((3, 2)))  # broadcasting
    assert many.shape == (3, 2, 7) and planar_of(many).shape == (3, 2, 5)
