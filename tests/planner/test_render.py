"""Tests of planner.render: projection, culling, occlusion, closed surfaces, numba == numpy."""

from __future__ import annotations

import numpy as np
import pytest

from darhp.planner import _render_kernels as K
from darhp.planner.camera import CameraPose, PinholeCamera
from darhp.planner.cloud import RgbCloud
from darhp.planner.errors import InputError
from darhp.planner.geometry import Pose
from darhp.planner.render import (
    LABEL_ACTOR,
    LABEL_BACKGROUND,
    LABEL_EMPTY,
    RenderParams,
    prepare_background,
    render_view,
    select_blocks_numpy,
    splat_radii,
    voxel_downsample,
)
from darhp.sim.world.synthetic import box_actor, patch_yard

CAM = PinholeCamera(64, 48)


def _plane(rng, centre, u_axis, v_axis, size_u, size_v, n, rgb):
    """N random points (uniform) on a rectangle, one colour."""
    a = (rng.random((n, 1)) - 0.5) * size_u
    b = (rng.random((n, 1)) - 0.5) * size_v
    xyz = np.asarray(centre) + a * np.asarray(u_axis) + b * np.asarray(v_axis)
    return RgbCloud(xyz.astype(np.float32), np.tile(np.array(rgb, np.uint8), (n, 1)))


def test_single_point_lands_on_its_analytic_pixel():
    # One far point: an isolated point gets the capped spacing as radius (0.1 m here,
    # 0.1 * fx / 100 < 0.02 px at 100 m), so it covers exactly the pixel containing its
    # projection.
    pose = CameraPose.from_yaw_pitch(np.zeros(3), 0.0)  # looks east
    p_world = np.array([100.0, 12.0, -7.0])
    bg = prepare_background(
        RgbCloud(p_world[None].astype(np.float32), [[10, 20, 30]]),
        RenderParams(n_lod_levels=1, max_point_spacing_m=0.1, splat_scale=2.0),
    )
    for backend in ("numba", "numpy"):
        view = render_view(CAM, pose, bg, None, backend=backend)
        uv = CAM.project(pose.world_to_cam(np.asarray(bg.xyz[:1], np.float64)))[0]
        col, row = int(np.floor(uv[0])), int(np.floor(uv[1]))
        # east-looking camera: +y (north) is image left, -z (down) is image bottom
        assert col < CAM.cx and row > CAM.cy
        assert np.count_nonzero(view.label) == 1
        assert view.label[row, col] == LABEL_BACKGROUND
        assert tuple(view.rgb[row, col]) == (10, 20, 30)
        z = pose.world_to_cam(np.asarray(bg.xyz[:1], np.float64))[0, 2]
        assert view.depth_m[row, col] == pytest.approx(z, rel=1e-6)  # float32 storage
        assert np.isinf(view.depth_m[view.label == LABEL_EMPTY]).all()


def test_zero_radius_points_project_to_analytic_pixels():
    rng = np.random.default_rng(3)
    cam = PinholeCamera(80, 60)
    pose = CameraPose.look_at(np.array([0.0, 0.0, 2.0]), np.array([10.0, 3.0, 0.0]))
    world = (
        pose.eye_enu_m
        + (
            pose.R_world_cam
            @ np.column_stack(
                [rng.uniform(-8, 8, 200), rng.uniform(-6, 6, 200), rng.uniform(5, 20, 200)]
            ).T
        ).T
    )
    world = world.astype(np.float32)
    uv = cam.project(pose.world_to_cam(world.astype(np.float64)))
    n_keys = (60 + K.KEY_PAD) * (80 + K.KEY_PAD)
    no_map = prepare_background(
        RgbCloud(np.zeros((1, 3), np.float32), np.zeros((1, 3), np.uint8)), RenderParams()
    )
    for i in range(len(world)):
        depth = np.empty((60, 80), np.float32)
        img = np.empty((60, 80, 3), np.uint8)
        lab = np.empty((60, 80), np.uint8)
        drawn, n_actor, _ = K.render_one(
            no_map.xyz,
            no_map.rgb,
            no_map.radius_m,
            no_map.offsets,
            no_map.box_min,
            no_map.box_max,
            K.block_geometry(no_map.box_min, no_map.box_max, no_map.box_pad_m),
            no_map.chunk_offsets,
            no_map.chunk_start,
            no_map.chunk_sphere,
            no_map.level_voxel_m,
            world,
            np.full((len(world), 3), 7, np.uint8),
            np.zeros(len(world), np.float32),
            i,
            i + 1,
            pose.R_world_cam,
            pose.eye_enu_m,
            cam.fx,
            cam.fy,
            cam.cx,
            cam.cy,
            cam.cx / cam.fx,
            cam.cy / cam.fy,
            0.1,
            150.0,
            RenderParams().lod_array(cam),
            8.0,
            False,
            np.empty(n_keys, np.uint64),
            np.empty(len(world) + 1, np.int64),
            np.empty(n_keys, np.uint8),
            np.empty((2, len(no_map.chunk_sphere) + 1), np.int64),
            depth,
            img,
            lab,
        )
        assert n_actor == drawn
        inside = 0 <= uv[i, 0] < 80 and 0 <= uv[i, 1] < 60
        assert drawn == int(inside)
        if inside:
            assert lab[int(np.floor(uv[i, 1])), int(np.floor(uv[i, 0]))] == 2
            assert np.count_nonzero(lab) == 1
        else:
            assert np.count_nonzero(lab) == 0


def test_points_behind_camera_or_outside_image_are_culled():
    pose = CameraPose.from_yaw_pitch(np.zeros(3), 0.0)  # looks east (+x)
    behind = np.array(
        [[-5.0, 0.0, 0.0], [-50.0, 1.0, 1.0], [0.05, 0.0, 0.0]]
    )  # last: nearer than near_m
    outside = np.array(
        [[5.0, 50.0, 0.0], [5.0, 0.0, -40.0], [5.0, -50.0, 0.0]]
    )  # far off the 120x98 deg FOV
    for pts in (behind, outside):
        bg = prepare_background(
            RgbCloud(pts.astype(np.float32), np.full((3, 3), 200, np.uint8)),
            RenderParams(max_point_spacing_m=0.05),
        )
        for backend in ("numba", "numpy"):
            view = render_view(CAM, pose, bg, None, backend=backend)
            assert np.all(view.label == LABEL_EMPTY)
            assert np.all(np.isinf(view.depth_m))


def _wall_scene(rng, actor_x):
    """A dense red wall (plane x = 5, 6 m wide, 4 m tall) and a blue actor at x = actor_x."""
    wall = _plane(rng, [5.0, 0.0, 2.0], [0, 1, 0], [0, 0, 1], 6.0, 4.0, 20_000, (200, 30, 30))
    ground = _plane(rng, [10.0, 0.0, 0.0], [1, 0, 0], [0, 1, 0], 30.0, 30.0, 20_000, (60, 140, 60))
    bg = prepare_background(RgbCloud.concatenate([wall, ground]), RenderParams())
    actor = box_actor(rng, 2000).transformed(Pose.from_xyz_yaw(np.array([actor_x, 0.0, 0.0])))
    cam_pose = CameraPose.look_at(np.array([0.0, 0.0, 1.5]), np.array([actor_x, 0.0, 0.9]))
    return bg, actor, cam_pose


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_wall_between_camera_and_actor_hides_it(backend):
    rng = np.random.default_rng(0)
    bg, actor, cam_pose = _wall_scene(rng, actor_x=8.0)
    view = render_view(CAM, cam_pose, bg, actor, backend=backend)
    assert np.count_nonzero(view.label == LABEL_ACTOR) == 0
    # the wall covers the image centre
    assert view.label[24, 32] == LABEL_BACKGROUND and tuple(view.rgb[24, 32]) == (200, 30, 30)


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_actor_in_front_of_wall_is_visible_and_nearer(backend):
    rng = np.random.default_rng(0)
    bg, actor, cam_pose = _wall_scene(rng, actor_x=3.0)
    view = render_view(CAM, cam_pose, bg, actor, backend=backend)
    mask = view.label == LABEL_ACTOR
    # a 1.8 m x 0.5 m actor at 3 m seen by fx = 18.5 px/rad covers roughly 11 x 3 px
    assert mask.sum() >= 15
    assert mask[24, 32]
    assert np.all(view.depth_m[mask] < 3.4)
    wall_px = (view.label == LABEL_BACKGROUND) & (view.rgb[..., 0] == 200)
    assert wall_px.sum() > 100 and np.all(
        view.depth_m[wall_px] > 4.0
    )  # optical depth of the x = 5 wall: 4.4..5.1


@pytest.fixture(scope="module")
def near_far_scene():
    rng = np.random.default_rng(5)
    near = _plane(rng, [2.0, 0.0, 0.0], [0, 1, 0], [0, 0, 1], 6.0, 5.0, 5000, (250, 250, 0))
    far = _plane(rng, [30.0, 0.0, 0.0], [0, 1, 0], [0, 0, 1], 200.0, 150.0, 60_000, (0, 250, 0))
    return RgbCloud.concatenate([near, far])


@pytest.mark.parametrize("size", [(64, 48), (320, 240)])
def test_sparse_near_surface_is_closed(size, near_far_scene):
    # A near wall sampled at ~8 cm (about 3 px at 320x240 and 2 m) in front of a far
    # green plane: with 1-px splats most wall pixels would show the far plane; with
    # spacing-sized splats almost none may (the few leaks left are Poisson gaps larger
    # than twice the mean spacing, probability ~exp(-4) per splat before overlap).
    cam = PinholeCamera(*size)
    bg = prepare_background(near_far_scene, RenderParams())
    view = render_view(cam, CameraPose.from_yaw_pitch(np.zeros(3), 0.0), bg, None)
    # wall spans y in [-3, 3], z in [-2.5, 2.5] at x = 2: the projected interior, shrunk by 10 %
    half_w = 0.9 * 1.5 * cam.fx
    half_h = 0.9 * 1.25 * cam.fy
    cols = slice(int(cam.cx - half_w), int(cam.cx + half_w))
    rows = slice(int(cam.cy - half_h), int(cam.cy + half_h))
    inner = view.rgb[rows, cols]
    far_px = np.all(inner == (0, 250, 0), axis=-1)
    assert inner.shape[0] * inner.shape[1] > 1000
    # measured: 0 % at 64x48, 0.14 % at 320x240; with 1-px splats (splat_scale 0.01)
    # 19 % / 13 % far pixels plus 52 % / 81 % empty ones
    assert far_px.mean() < 0.005
    assert np.mean(view.label[rows, cols] == LABEL_EMPTY) < 0.001


def test_numba_kernel_matches_numpy_reference():
    rng = np.random.default_rng(11)
    bg_cloud = patch_yard(rng, 20_000, size_m=30.0)
    actor = box_actor(rng, 1500)
    for params in (RenderParams(), RenderParams(splat_scale=1.0, lod_factor=2.0, block_m=2.0)):
        bg = prepare_background(bg_cloud, params)
        for _ in range(6):
            a = Pose.from_xyz_yaw(np.r_[rng.uniform(-8, 8, 2), 0.0], rng.uniform(-3, 3))
            az, el = rng.uniform(0, 2 * np.pi), rng.uniform(0.1, 0.8)
            target = a.p_enu_m + np.array([0.0, 0.0, 0.9])
            eye = target + rng.uniform(3, 8) * np.array(
                [np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)]
            )
            cam = PinholeCamera(int(rng.choice([48, 64, 97])), int(rng.choice([36, 48, 61])))
            pose = CameraPose.look_at(eye, target)
            aw = actor.transformed(a)
            v1 = render_view(cam, pose, bg, aw, backend="numba")
            v2 = render_view(cam, pose, bg, aw, backend="numpy")
            np.testing.assert_array_equal(v1.label, v2.label)
            np.testing.assert_array_equal(v1.depth_m, v2.depth_m)
            np.testing.assert_array_equal(v1.rgb, v2.rgb)
            assert np.count_nonzero(v1.label == LABEL_BACKGROUND) > 100


def test_lod_selection_culls_behind_and_coarsens_with_distance():
    rng = np.random.default_rng(2)
    ground = _plane(
        rng, [0.0, 0.0, 0.0], [1, 0, 0], [0, 1, 0], 200.0, 200.0, 30_000, (100, 100, 100)
    )
    bg = prepare_background(ground, RenderParams())
    pose = CameraPose.from_yaw_pitch(np.array([0.0, 0.0, 2.0]), 0.0, -0.3)  # looks east, down
    levels = select_blocks_numpy(CAM, pose, bg)
    centres = 0.5 * (bg.box_min + bg.box_max)
    behind = centres[:, 0] < -10
    assert np.all(levels[behind] == -1)
    far = np.linalg.norm(centres[:, :2], axis=1) > 60
    near = (np.linalg.norm(centres[:, :2], axis=1) < 8) & (levels >= 0)
    assert near.any() and (far & (levels >= 0)).any()
    assert levels[near].max() < levels[far & (levels >= 0)].min()
    # every level keeps at most the points of the finer one
    sizes = [bg.level_size(lv) for lv in range(len(bg.level_voxel_m))]
    assert all(a >= b for a, b in zip(sizes, sizes[1:])) and sizes[-1] < sizes[0] / 5


def test_a_map_denser_than_max_map_points_is_coarsened_to_fit():
    # issue 12: preparation is linear in level 0's size; a 2M-point map must not take 38 s
    rng = np.random.default_rng(3)
    ground = _plane(rng, [0.0, 0.0, 0.0], [1, 0, 0], [0, 1, 0], 8.0, 8.0, 100_000, (90, 90, 90))
    full = prepare_background(ground, RenderParams())
    n0 = full.level_size(0)
    assert n0 == len(voxel_downsample(ground, 0.05))
    assert n0 > 20_000  # dense: nearly every 5 cm cell of the 8 m square holds a point
    small = prepare_background(ground, RenderParams(max_map_points=10_000))
    assert 5_000 < small.level_size(0) <= 10_000
    grown = small.level_voxel_m / full.level_voxel_m
    assert grown[0] > 1.0 and np.allclose(grown, grown[0])  # every level grew by one factor
    # a densely sampled 8 m square keeps about (8 / v)^2 points at voxel v: the factor is
    # about the square root of the excess
    assert grown[0] < 1.3 * np.sqrt(n0 / 10_000)
    # under the budget nothing changes
    same = prepare_background(ground, RenderParams(max_map_points=n0))
    np.testing.assert_array_equal(same.xyz, full.xyz)
    np.testing.assert_array_equal(same.level_voxel_m, full.level_voxel_m)


def test_bad_inputs_raise():
    with pytest.raises(InputError, match="block_m"):
        RenderParams(block_m=0.0)
    with pytest.raises(InputError, match="RgbCloud"):
        prepare_background(np.zeros((3, 3)), RenderParams())  # type: ignore[arg-type]
    bg = prepare_background(
        RgbCloud(np.ones((4, 3), np.float32), np.zeros((4, 3), np.uint8)), RenderParams()
    )
    with pytest.raises(InputError, match="backend"):
        render_view(CAM, CameraPose.from_yaw_pitch(np.zeros(3), 0.0), bg, None, backend="gl")  # type: ignore[arg-type]


def test_fast_voxel_downsample_equals_the_cloud_method():
    rng = np.random.default_rng(9)
    cloud = RgbCloud(
        rng.uniform(-5, 5, (20_000, 3)).astype(np.float32), rng.integers(0, 256, (20_000, 3))
    )
    for voxel in (0.1, 0.7):
        a, b = voxel_downsample(cloud, voxel), cloud.voxel_downsample(voxel)
        np.testing.assert_allclose(
            a.xyz, b.xyz, rtol=0, atol=1e-6
        )  # float32 rounding of the same sums
        assert (
            np.abs(a.rgb.astype(int) - b.rgb.astype(int)).max() <= 1
        )  # rint of equal means (ties)


@pytest.mark.parametrize("actor_x", [3.0, 8.0])
def test_render_without_background_is_the_unoccluded_actor(actor_x):
    """draw_background=False draws the actor alone: both backends agree, nothing but actor
    pixels, and the actor's pixels with the map are a subset of them (all of them in front
    of the wall at x = 5, none behind it)."""
    rng = np.random.default_rng(0)
    bg, actor, cam_pose = _wall_scene(rng, actor_x=actor_x)
    full = render_view(CAM, cam_pose, bg, actor)
    bare = [
        render_view(CAM, cam_pose, bg, actor, backend=b, draw_background=False)
        for b in ("numba", "numpy")
    ]
    for v in bare[1:]:
        np.testing.assert_array_equal(v.label, bare[0].label)
        np.testing.assert_array_equal(v.depth_m, bare[0].depth_m)
        np.testing.assert_array_equal(v.rgb, bare[0].rgb)
    mask = bare[0].label == LABEL_ACTOR
    assert np.all(bare[0].label[~mask] == LABEL_EMPTY) and mask.sum() >= 6
    seen = full.label == LABEL_ACTOR
    assert np.all(mask[seen])
    # in front of the wall the ground still hides a few pixels of the feet
    assert (seen.sum() >= 0.7 * mask.sum()) if actor_x < 5 else (seen.sum() == 0)


# --------------------------------------------------------------------------------------
# map preparation kernels against plain references (issue 14: LODs in one compiled pass)
# --------------------------------------------------------------------------------------


def _voxel_reference(cloud: RgbCloud, voxel: float) -> RgbCloud:
    """Voxel means with a dict: keys floor(xyz / float32(voxel)), float64 sums in input
    order, voxels in lexicographic key order, colours rounded half to even."""
    keys = np.floor(cloud.xyz / np.float32(voxel)).astype(np.int64)
    sums: dict[tuple[int, int, int], list[float]] = {}
    for key, p, c in zip(map(tuple, keys), cloud.xyz.astype(np.float64), cloud.rgb):
        acc = sums.setdefault(key, [0.0] * 7)
        for j in range(3):
            acc[j] += float(p[j])
            acc[3 + j] += float(c[j])
        acc[6] += 1
    order = sorted(sums)
    xyz = np.array([[sums[k][j] / sums[k][6] for j in range(3)] for k in order])
    rgb = np.rint(np.array([[sums[k][3 + j] / sums[k][6] for j in range(3)] for k in order]))
    return RgbCloud(xyz.astype(np.float32), rgb.astype(np.uint8))


def test_voxel_downsample_is_the_dict_reference_bit_for_bit():
    rng = np.random.default_rng(21)
    n = 4000
    xyz = rng.uniform(-3, 3, (n, 3)).astype(np.float32)
    xyz[: n // 4] = xyz[n // 4 : n // 2]  # duplicates
    xyz[::97] = np.round(xyz[::97] / 0.25) * 0.25  # points on voxel faces
    rgb = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    rgb[1::2] = rgb[::2] + 1  # pairs in one voxel whose mean is x.5 (ties to even)
    xyz[1::2] = xyz[::2]
    cloud = RgbCloud(xyz, rgb)
    for voxel in (0.05, 0.25, 1.3):
        got, want = voxel_downsample(cloud, voxel), _voxel_reference(cloud, voxel)
        np.testing.assert_array_equal(got.xyz, want.xyz)
        np.testing.assert_array_equal(got.rgb, want.rgb)
    with pytest.raises(InputError, match="too extended"):
        far = np.array([[0, 0, 0], [3e5, 0, 0]], np.float32)
        voxel_downsample(RgbCloud(far, np.zeros((2, 3), np.uint8)), 0.1)


def test_radix_argsort_is_a_stable_argsort():
    rng = np.random.default_rng(4)
    for bits in (1, 11, 12, 33, 62):
        keys = rng.integers(0, 2**bits, 5000, dtype=np.int64)
        keys[::3] = keys[1::3][: len(keys[::3])]  # ties
        np.testing.assert_array_equal(K.radix_argsort(keys, bits), np.argsort(keys, kind="stable"))


def _spacing_brute_force(xyz: np.ndarray, k: int, max_m: float) -> np.ndarray:
    """k-th smallest float32 squared distance to the other points, as splat_radii turns it
    into a spacing (max_m beyond max_m)."""
    d = xyz[:, None, :] - xyz[None, :, :]  # float32 differences
    d2 = (d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]) + d[..., 2] * d[..., 2]
    np.fill_diagonal(d2, np.inf)
    rk = np.sort(d2.astype(np.float64), axis=1)[:, k - 1]
    s = (np.sqrt(rk) * (1.0 / np.sqrt(k / np.pi))).astype(np.float32)
    return np.where(rk <= max_m * max_m, np.minimum(s, np.float32(max_m)), np.float32(max_m))


def test_splat_radii_are_the_brute_force_kth_neighbour():
    """The multi-pass grid search is exact: dense patches, sparse ground, lone points and
    duplicates, each k, against all-pairs distances."""
    rng = np.random.default_rng(8)
    dense = rng.uniform(0, 0.5, (600, 3)) * [1, 1, 0.02]
    sparse = rng.uniform(-4, 4, (500, 3)) * [1, 1, 0.05]
    lone = rng.uniform(-6, 6, (12, 3))
    dup = np.repeat(rng.uniform(1, 2, (5, 3)), 4, axis=0)
    wall = np.column_stack([np.full(300, 2.0), rng.uniform(-1, 1, 300), rng.uniform(0, 2, 300)])
    xyz = np.concatenate([dense, sparse, lone, dup, wall]).astype(np.float32)
    for k in (1, 3, 6, 8):
        for min_m, max_m in ((0.02, 0.6), (0.1, 0.35), (0.0, 1.5)):
            got = splat_radii(
                xyz, splat_scale=2.0, knn_k=k, max_spacing_m=max_m, min_spacing_m=min_m
            )
            want = (0.5 * 2.0 * _spacing_brute_force(xyz, k, max_m)).astype(np.float32)
            np.testing.assert_array_equal(got, want)
    # one pass that grids every point settles every query: those its 27 cells do not settle
    # search rings of cells further out (ring_search), with the brute-force answers
    want = _spacing_brute_force(xyz, 6, 0.6)
    full = np.full(len(xyz), np.nan, np.float32)
    assert K.knn_pass(xyz, np.ones(len(xyz), bool), 0.1, 6, 0.6, full, True) == len(xyz)
    np.testing.assert_array_equal(np.where(full < 0, np.float32(0.6), np.minimum(full, 0.6)), want)
    # without widening (the pilot's pass) some are left, and those settled agree
    narrow = np.full(len(xyz), np.nan, np.float32)
    todo = np.ones(len(xyz), bool)
    n_narrow = K.knn_pass(xyz, todo, 0.1, 6, 0.6, narrow, False)
    assert 0 < n_narrow < len(xyz) and np.isnan(narrow[todo]).all()
    np.testing.assert_array_equal(narrow[~todo], full[~todo])
    # a pass with few queries grids only the points around them: the same answers for the
    # queries it settles, the others left for a pass with larger cells
    few = np.zeros(len(xyz), bool)
    few[rng.choice(len(xyz), 7, replace=False)] = True
    assert 108 * few.sum() < len(xyz)  # the sparse-pass branch
    part = np.full(len(xyz), np.nan, np.float32)
    left = few.copy()
    K.knn_pass(xyz, left, 0.1, 6, 0.6, part, True)
    done = few & ~left
    assert done.any() and left.any()
    np.testing.assert_array_equal(part[done], full[done])
    assert np.isnan(part[~done]).all()
    with pytest.raises(InputError, match="knn_k"):
        RenderParams(knn_k=9)


def test_the_first_pass_pilot_changes_the_cost_not_the_radii(monkeypatch):
    """On a sparse cloud the pilot starts the search at a coarser cell; the radii are those
    of the search without it (itself tested against brute force above)."""
    import darhp.planner.render as render_mod

    rng = np.random.default_rng(14)
    ground = _plane(rng, [0.0, 0.0, 0.0], [1, 0, 0], [0, 1, 0], 60.0, 20.0, 40_000, (9, 9, 9))
    pts = voxel_downsample(ground, 0.05).xyz  # spacing ~0.17 m: sparse for 0.2 m cells
    assert render_mod._first_pass_settles_few(pts, 0.2, 6, 0.6)
    kw = dict(splat_scale=2.0, knn_k=6, max_spacing_m=0.6, min_spacing_m=0.05)
    with_pilot = splat_radii(pts, **kw)
    monkeypatch.setattr(render_mod, "_KNN_PILOT_MIN_POINTS", 10**12)
    np.testing.assert_array_equal(with_pilot, splat_radii(pts, **kw))


def test_prepared_blocks_are_the_sorted_reference():
    """Points grouped by level, then block (numbered in key order), voxel order kept inside;
    offsets, bounds and pads as a numpy reference computes them."""
    rng = np.random.default_rng(12)
    cloud = patch_yard(rng, 30_000, size_m=25.0)
    p = RenderParams(block_m=3.0, n_lod_levels=4)
    bg = prepare_background(cloud, p)
    levels = [voxel_downsample(cloud, p.base_voxel_m)]
    for lv in range(1, p.n_lod_levels):
        levels.append(voxel_downsample(levels[-1], p.base_voxel_m * 2**lv))
    all_xyz = np.concatenate([c.xyz for c in levels])
    keys = np.floor(all_xyz / np.float32(p.block_m)).astype(np.int64)
    _, block = np.unique(keys, axis=0, return_inverse=True)
    block = block.reshape(-1)
    level = np.repeat(np.arange(len(levels)), [len(c) for c in levels])
    order = np.lexsort((np.arange(len(level)), block, level))
    np.testing.assert_array_equal(bg.xyz, all_xyz[order])
    np.testing.assert_array_equal(bg.rgb, np.concatenate([c.rgb for c in levels])[order])
    n_blocks = int(block.max()) + 1
    for lv in range(len(levels)):
        counts = np.bincount(block[level == lv], minlength=n_blocks)
        np.testing.assert_array_equal(np.diff(bg.offsets[lv]), counts)
        assert bg.offsets[lv, 0] == np.count_nonzero(level < lv)
    b_sorted = block[order]
    for b in rng.choice(n_blocks, 20, replace=False):
        pts = bg.xyz[b_sorted == b].astype(np.float64)
        np.testing.assert_array_equal(bg.box_min[b], pts.min(axis=0))
        np.testing.assert_array_equal(bg.box_max[b], pts.max(axis=0))
        assert bg.box_pad_m[b] == bg.radius_m[b_sorted == b].max()


def test_block_grouping_by_table_and_by_radix_sort_agree():
    """organize_blocks numbers blocks with a dense key table (a compact map) or a radix sort
    of the keys (a sparse, extended one): both are the np.unique / lexsort reference, and
    xyz, rgb and radii move together."""
    rng = np.random.default_rng(29)
    n = 3000
    xyz = rng.uniform(-20, 20, (n, 3)).astype(np.float32)
    xyz[::50] *= 400  # a few far points: the keys span far more than the points
    rgb = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    rad = rng.uniform(0.01, 1.0, n).astype(np.float32)
    level_start = np.array([0, 1700, 2600, n], np.int64)
    level = np.repeat(np.arange(3), np.diff(level_start))
    for block_m, dense in ((2000.0, True), (0.5, False)):
        keys = np.floor(xyz / np.float32(block_m)).astype(np.int64)
        ix = keys - keys.min(axis=0)
        span = ix.max(axis=0) + 1
        flat = (ix[:, 0] * span[1] + ix[:, 1]) * span[2] + ix[:, 2]
        assert (2 ** int(flat.max()).bit_length() <= 4 * n + 4096) == dense  # the path taken
        _, block = np.unique(keys, axis=0, return_inverse=True)
        block = block.reshape(-1)
        order = np.lexsort((np.arange(n), block, level))
        got_xyz, got_rgb, got_rad, offsets, ok = K.organize_blocks(
            xyz, rgb, rad, level_start, np.float32(block_m)
        )
        assert ok
        np.testing.assert_array_equal(got_xyz, xyz[order])
        np.testing.assert_array_equal(got_rgb, rgb[order])
        np.testing.assert_array_equal(got_rad, rad[order])
        n_blocks = int(block.max()) + 1
        for lv in range(3):
            counts = np.bincount(block[level == lv], minlength=n_blocks)
            np.testing.assert_array_equal(np.diff(offsets[lv]), counts)
            assert offsets[lv, 0] == level_start[lv]
