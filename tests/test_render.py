import numpy as np
import pytest

from mpa.errors import FormatError
from mpa.render.cameras import CameraSpec, camera_from_spec, rig_cameras
from mpa.render.rasterizer import NEAR, SplatRenderer
from mpa.render.reference import render_reference
from mpa.render.splats import GaussianCloud, Semantic, read_ply, write_ply


def cloud_of(means, scales, colors, opacity, semantic, quats=None):
    n = len(means)
    if quats is None:
        quats = np.tile([1.0, 0, 0, 0], (n, 1))
    return GaussianCloud(
        np.asarray(means, float),
        np.asarray(scales, float),
        np.asarray(quats, float),
        np.asarray(opacity, float),
        np.asarray(colors, float),
        np.asarray(semantic, np.uint8),
    )


def random_cloud(rng, n=60):
    means = np.column_stack([rng.uniform(3, 15, n), rng.uniform(-4, 4, n), rng.uniform(0, 3, n)])
    q = rng.normal(size=(n, 4))
    return cloud_of(
        means,
        rng.uniform(0.05, 0.8, (n, 3)),
        rng.uniform(0, 1, (n, 3)),
        rng.uniform(0.05, 1.0, n),
        rng.integers(0, 10, n),
        q / np.linalg.norm(q, axis=1, keepdims=True),
    )


FRONT = CameraSpec("F", 0.0, 65.0, 0.0, 0.0, 1.5)


def test_tile_rasterizer_matches_per_pixel_reference():
    rng = np.random.default_rng(0)
    for trial in range(3):
        cloud = random_cloud(rng)
        cam = camera_from_spec(FRONT, np.array([0.0, 0.0, 0.3 * trial]), 24, 40)
        fast = SplatRenderer(cloud).render(cam)
        ref = render_reference(cam, cloud)
        assert np.abs(fast.rgb.astype(int) - ref.rgb.astype(int)).max() <= 1
        np.testing.assert_allclose(fast.depth, ref.depth, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(fast.alpha, ref.alpha, atol=1e-5)
        assert (fast.semantic == ref.semantic).mean() > 0.999
        assert fast.alpha.max() > 0.5  # the scene is actually visible


def test_saturated_pixels_are_skipped_without_changing_the_image():
    """Opaque splats in front saturate ragged parts of the tiles (the rasterizer then visits only
    each tile row's span of unfinished pixels); the splats behind them and beside them must
    still land exactly as in the per-pixel reference."""
    rng = np.random.default_rng(7)
    nf, n_back = 90, 120
    front = np.column_stack([rng.uniform(4, 6, nf), rng.uniform(-2.5, 2.5, nf), rng.uniform(0.5, 2.5, nf)])
    back = np.column_stack([rng.uniform(9, 14, n_back), rng.uniform(-6, 6, n_back), rng.uniform(-1, 4, n_back)])
    means = np.vstack([front, back])
    scales = np.vstack([rng.uniform(0.1, 0.35, (nf, 3)), rng.uniform(0.05, 0.6, (n_back, 3))])
    opacity = np.r_[np.full(nf, 1.0), rng.uniform(0.2, 1.0, n_back)]
    n = nf + n_back
    cloud = cloud_of(means, scales, rng.uniform(0, 1, (n, 3)), opacity, rng.integers(0, 10, n))
    cam = camera_from_spec(FRONT, np.zeros(3), 32, 48)
    fast = SplatRenderer(cloud).render(cam)
    ref = render_reference(cam, cloud)
    saturated = ref.alpha > 1 - 1e-3
    ragged_rows = (saturated.any(1) & ~saturated.all(1)).sum()
    assert 0.1 < saturated.mean() < 0.9 and ragged_rows > 10  # the case the span skip is for
    assert np.abs(fast.rgb.astype(int) - ref.rgb.astype(int)).max() <= 1
    np.testing.assert_allclose(fast.alpha, ref.alpha, atol=1e-5)
    np.testing.assert_allclose(fast.depth, ref.depth, rtol=1e-4, atol=1e-4)
    assert (fast.semantic == ref.semantic).mean() > 0.999


def test_single_gaussian_lands_at_its_projected_pixel_in_the_right_camera():
    p = np.array([10.0, 10.0, 1.5])  # 45 degrees to the left of the ego at the origin, facing +x
    cloud = cloud_of([p], [[0.2] * 3], [[1.0, 0.0, 0.0]], [0.99], [Semantic.POLE])
    renderer = SplatRenderer(cloud)
    outs = renderer.render_rig(np.zeros(3), height=90, width=160)
    hits = {name: o.alpha.max() for name, o in outs.items()}
    assert hits["CAM_FRONT_LEFT"] > 0.9 and hits["CAM_FRONT_RIGHT"] < 1e-6 and hits["CAM_BACK"] < 1e-6
    cam = [c for c in rig_cameras(np.zeros(3), 90, 160) if c.name == "CAM_FRONT_LEFT"][0]
    (u, v), z = cam.project(p[None])[0][0], cam.project(p[None])[1][0]
    out = outs["CAM_FRONT_LEFT"]
    peak = np.unravel_index(np.argmax(out.alpha), out.alpha.shape)
    assert abs(peak[1] + 0.5 - u) <= 1.0 and abs(peak[0] + 0.5 - v) <= 1.0
    assert out.semantic[peak] == Semantic.POLE
    assert out.depth[peak] == pytest.approx(z, rel=1e-3)


def test_opaque_near_splat_hides_a_far_one():
    near = cloud_of([[5.0, 0.0, 1.5]], [[1.0, 1.0, 1.0]], [[0.0, 1.0, 0.0]], [0.99], [Semantic.VEHICLE])
    far = cloud_of([[20.0, 0.0, 1.5]], [[2.0, 2.0, 2.0]], [[1.0, 0.0, 0.0]], [0.99], [Semantic.BUILDING])
    cam = camera_from_spec(FRONT, np.zeros(3), 32, 48)
    out = SplatRenderer(GaussianCloud.concat([far, near])).render(cam)
    c = out.rgb[16, 24]
    assert c[1] > 200 and c[0] < 30
    assert out.semantic[16, 24] == Semantic.VEHICLE
    assert out.depth[16, 24] == pytest.approx(5.0, abs=0.3)  # alpha-weighted: the far splat adds ~1 %


def test_ply_round_trip_and_third_party_file_without_semantics(tmp_path):
    rng = np.random.default_rng(1)
    cloud = random_cloud(rng, 30)
    write_ply(tmp_path / "s.ply", cloud)
    back = read_ply(tmp_path / "s.ply")
    np.testing.assert_allclose(back.means, cloud.means, atol=1e-5)
    np.testing.assert_allclose(back.scales, cloud.scales, rtol=1e-5)
    np.testing.assert_allclose(back.opacity, cloud.opacity, atol=1e-5)
    np.testing.assert_allclose(back.colors, cloud.colors, atol=1e-5)
    np.testing.assert_array_equal(back.semantic, cloud.semantic)
    # strip the semantic property as other 3DGS tools write files
    from plyfile import PlyData, PlyElement

    v = PlyData.read(str(tmp_path / "s.ply"))["vertex"].data
    names = [n for n in v.dtype.names if n != "semantic"]
    from numpy.lib import recfunctions as rfn

    PlyData([PlyElement.describe(rfn.repack_fields(v[names]), "vertex")]).write(str(tmp_path / "third.ply"))
    other = read_ply(tmp_path / "third.ply")
    assert np.all(other.semantic == Semantic.UNKNOWN)
    cam = camera_from_spec(FRONT, np.zeros(3), 16, 24)
    assert SplatRenderer(other).render(cam).alpha.max() > 0


def test_malformed_ply_is_named(tmp_path):
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nend_header\n1\n")
    with pytest.raises(FormatError, match="bad.ply"):
        read_ply(tmp_path / "bad.ply")
    from plyfile import PlyData, PlyElement

    v = np.zeros(3, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    PlyData([PlyElement.describe(v, "vertex")]).write(str(tmp_path / "xyz.ply"))
    with pytest.raises(FormatError) as err:
        read_ply(tmp_path / "xyz.ply")
    assert err.value.field == "vertex.f_dc_0"


def test_a_frame_does_not_depend_on_the_frames_before():
    """The renderer keeps its kernel inputs in buffers across frames (static rows, then the
    frame's dynamic rows): a frame after one with more or fewer dynamic splats renders exactly
    as on a fresh renderer."""
    from mpa.render.cameras import NUSCENES_RIG

    rng = np.random.default_rng(4)
    static = random_cloud(rng, 80)
    many, few = random_cloud(rng, 300), random_cloud(rng, 5)
    pose = np.array([0.0, 0.0, 0.3])

    def rgb(renderer, dynamic):
        out = renderer.render_rig(pose, dynamic, 24, 40, NUSCENES_RIG)
        return np.stack([o.rgb for o in out.values()]), np.stack([o.depth for o in out.values()])

    used = SplatRenderer(static)
    rgb(used, many)  # grows the buffers
    for dynamic in (few, None, many):
        got, want = rgb(used, dynamic), rgb(SplatRenderer(static), dynamic)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
        assert (got[1] > 0).mean() > 0.05  # splats in view, not an empty sky
    assert np.array_equal(
        used.render(rig_cameras(pose, 24, 40)[0], few).rgb,
        SplatRenderer(static).render(rig_cameras(pose, 24, 40)[0], few).rgb,
    )


def test_frames_rendered_together_equal_frames_rendered_alone():
    """render_rigs draws every camera of several frames in one kernel call (the batched
    episodes' cameras): each frame's images are those of its own render_rig call."""
    rng = np.random.default_rng(5)
    static = random_cloud(rng, 120)
    frames = [(np.array([0.0, 0.0, 0.0]), random_cloud(rng, 40)), (np.array([1.0, -0.5, 2.0]), None)]
    frames.append((np.array([-2.0, 1.0, -1.0]), random_cloud(rng, 7)))
    together = SplatRenderer(static).render_rigs(frames, 24, 40)
    for (pose, dynamic), views in zip(frames, together):
        alone = SplatRenderer(static).render_rig(pose, dynamic, 24, 40)
        assert list(alone) == list(views)
        for name, view in views.items():
            for field in ("rgb", "depth", "semantic", "alpha"):
                assert np.array_equal(getattr(view, field), getattr(alone[name], field)), (name, field)
    assert any((v.depth > 0).any() for views in together for v in views.values())


def _spread_cloud(rng, n=3000):
    """Splats over a 160 m square, small to very large (some wider than a chunk), a cluster
    around the origin where the cameras stand (in front of and behind their near plane)."""
    far = np.column_stack([rng.uniform(-80, 80, (n, 2)), rng.uniform(-1, 8, n)])
    close = rng.normal(0, 0.6, (n // 10, 3)) + [0, 0, 1.5]
    means = np.vstack([far, close])
    m = len(means)
    scales = np.exp(rng.uniform(np.log(0.01), np.log(4.0), (m, 3)))
    q = rng.normal(size=(m, 4))
    return cloud_of(
        means,
        scales,
        rng.uniform(0, 1, (m, 3)),
        rng.uniform(0.02, 1.0, m),
        rng.integers(0, 10, m),
        q / np.linalg.norm(q, axis=1, keepdims=True),
    )


def _random_camera(rng, height=24, width=40):
    from scipy.spatial.transform import Rotation

    from mpa.render.cameras import Camera

    R = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
    position = np.r_[rng.uniform(-20, 20, 2), rng.uniform(0, 3)]
    f = width / 2 / np.tan(np.radians(rng.uniform(30, 120)) / 2)
    return Camera("random", R, -R @ position, f, f * rng.uniform(0.8, 1.2), width / 2, height / 2, width, height)


def test_chunk_culling_skips_only_splats_the_projection_culls_and_keeps_the_images():
    """Every splat the full projection keeps lies in a chunk the cull keeps (random cameras of
    any orientation, fields of view 30-120 degrees); rendering with and without the chunks
    gives the same images, bit for bit, for those cameras and for the rig."""
    from mpa.render import _raster_kernel as K
    from mpa.render.culling import SplatChunks
    from mpa.render.rasterizer import NEAR, packed_covariances

    rng = np.random.default_rng(3)
    cloud = _spread_cloud(rng)
    cov = packed_covariances(cloud)
    chunks = SplatChunks.build(cloud.means, cov)
    n = len(cloud)
    uv, depth, conic, radius = np.empty((n, 2)), np.empty(n), np.empty((n, 3)), np.empty(n, np.int64)
    culled = 0
    cameras = [_random_camera(rng) for _ in range(40)]
    for cam in cameras:
        view = (np.ascontiguousarray(cam.R), np.ascontiguousarray(cam.t), cam.fx, cam.fy, cam.cx, cam.cy)
        K.project(cloud.means, cov, *view, cam.width, cam.height, NEAR, uv, depth, conic, radius)
        kept = chunks.rows_in_view(*view, cam.width, cam.height, NEAR)
        assert set(np.flatnonzero(radius > 0)) <= set(kept)
        culled += n - len(kept)
    assert culled > 0.3 * n * len(cameras)  # the test would pass with no culling at all otherwise
    with_chunks, without = SplatRenderer(cloud), SplatRenderer(cloud, cull_chunks=False)
    for a, b in zip(with_chunks.render_views([(cameras, None)])[0], without.render_views([(cameras, None)])[0]):
        for field in ("rgb", "depth", "semantic", "alpha"):
            assert np.array_equal(getattr(a, field), getattr(b, field))
    dynamic = random_cloud(rng, 30)
    poses = [(np.r_[rng.uniform(-30, 30, 2), rng.uniform(-np.pi, np.pi)], dynamic) for _ in range(4)]
    for a, b in zip(with_chunks.render_rigs(poses, 24, 40), without.render_rigs(poses, 24, 40)):
        for name in a:
            assert np.array_equal(a[name].rgb, b[name].rgb) and np.array_equal(a[name].depth, b[name].depth)


def test_depth_order_by_bit_pattern_is_the_stable_order_of_the_depths():
    # the renderer sorts visible splats by their depths' bit patterns (a radix sort): for the
    # positive depths it sees (>= NEAR) that is the stable sort of the values, ties included
    rng = np.random.default_rng(0)
    depth = np.concatenate([rng.uniform(NEAR, 300.0, 5000), np.repeat(rng.uniform(NEAR, 5.0, 50), 20), [NEAR, 1e6]])
    rng.shuffle(depth)
    by_bits = np.argsort(depth.view(np.uint64), kind="stable")
    assert np.array_equal(by_bits, np.argsort(depth, kind="stable"))
