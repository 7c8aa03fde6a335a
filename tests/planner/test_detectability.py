"""Tests of planner.detectability: the paper's formulas by brute force, metric properties,
the compiled scorer against the numpy one, and ranking at low vs high resolution."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy import stats

from darhp.planner import _render_kernels as K
from darhp.planner.camera import CameraPose, PinholeCamera
from darhp.planner.detectability import (
    DetectabilityParams,
    detectability_cost,
    look_at_rotations,
    prepare_actor_cloud,
    score_view,
    score_viewpoints,
    variance_ratio,
)
from darhp.planner.errors import InputError
from darhp.planner.geometry import Pose
from darhp.planner.render import (
    LABEL_ACTOR,
    LABEL_BACKGROUND,
    LABEL_EMPTY,
    RenderParams,
    prepare_background,
    render_view,
)
from darhp.planner.viewsphere import ViewSphereParams, view_sphere
from darhp.sim.world.synthetic import ACTOR_SHIRT_RGB, box_actor, patch_yard

BLUE = (40, 60, 220)
RED = (220, 40, 40)
GREEN = (40, 200, 60)


def brute_force_vr(img, target, valid, p: DetectabilityParams, weighted: bool) -> float:
    """The paper's R(I_s) written out literally, pixel by pixel, with Python containers."""
    H, W = target.shape
    B = p.bins_per_channel
    U_a = [(r, c) for r in range(H) for c in range(W) if valid[r, c] and target[r, c]]
    U_b = [(r, c) for r in range(H) for c in range(W) if valid[r, c] and not target[r, c]]

    def bin_of(rc):
        return tuple(int(ch) * B // 256 for ch in img[rc])

    def phi(colour_bin, U):  # |Q(c | U)| / |U|
        return sum(1 for u in U if bin_of(u) == colour_bin) / len(U)

    def I_l(u):
        q = bin_of(u)
        return math.log(max(phi(q, U_a), p.epsilon) / max(phi(q, U_b), p.epsilon))

    hmax = math.log(1 / p.epsilon)
    n = p.n_llr_bins

    def k_of(h):
        return min(max(int(math.floor((h + hmax) / (2 * hmax) * n)), 0), n - 1)

    centre = [-hmax + (i + 0.5) * 2 * hmax / n for i in range(n)]
    p_a = [0.0] * n
    for u in U_a:
        p_a[k_of(I_l(u))] += 1 / len(U_a)
    ra = sum(r for r, _ in U_a) / len(U_a)
    ca = sum(c for _, c in U_a) / len(U_a)
    d_c = p.d_c_for(W)

    def w(u):
        d = math.hypot(u[0] - ra, u[1] - ca)
        return p.w_max * (1 - d / d_c) + d / d_c if d <= d_c else 1.0

    weights = [w(u) if weighted else 1.0 for u in U_b]
    p_b = [0.0] * n
    for u, wu in zip(U_b, weights):
        p_b[k_of(I_l(u))] += wu / sum(weights)

    def var(prob):
        m = sum(pi * hi for pi, hi in zip(prob, centre))
        return sum(pi * (hi - m) ** 2 for pi, hi in zip(prob, centre))

    mix = [(x + y) / 2 for x, y in zip(p_a, p_b)]
    return var(mix) / (var(p_a) + var(p_b) + p.floor())


def random_labelled_image(rng, H=9, W=11):
    palette = np.array([BLUE, RED, GREEN, (200, 200, 200), (45, 65, 215)], np.uint8)
    img = palette[rng.integers(0, len(palette), (H, W))]
    img = np.clip(img.astype(int) + rng.integers(-20, 20, img.shape), 0, 255).astype(np.uint8)
    target = np.zeros((H, W), bool)
    r0, c0 = rng.integers(1, H - 4), rng.integers(1, W - 4)
    target[r0 : r0 + 3, c0 : c0 + 3] = True
    img[target] = np.clip(np.array(BLUE) + rng.integers(-30, 30, (9, 3)), 0, 255)
    valid = rng.random((H, W)) > 0.15
    valid[target] = True
    return img, target, valid


@pytest.mark.parametrize("weighted", [True, False])
@pytest.mark.parametrize("seed", range(4))
def test_variance_ratio_equals_brute_force(seed, weighted):
    rng = np.random.default_rng(seed)
    img, target, valid = random_labelled_image(rng)
    p = DetectabilityParams(
        bins_per_channel=int(rng.choice([4, 8, 16])),
        n_llr_bins=int(rng.choice([16, 64])),
        d_c_px=float(rng.uniform(2, 6)),
        w_max=float(rng.uniform(1.5, 6)),
    )
    got = variance_ratio(img, target, weighted=weighted, valid_mask=valid, params=p)
    want = brute_force_vr(img, target, valid, p, weighted)
    assert got == pytest.approx(want, rel=1e-12)  # same formula, only summation order differs


def compiled_score(img, label, p: DetectabilityParams, min_actor_px=1, weighted=None):
    """``K.score_keys`` on the z-buffer of a labelled image (each non-empty pixel won by a
    point of its colour, background or actor as ``label`` says; random depths), the way
    ``score_views`` calls it: (score, actor pixels, covered pixels)."""
    H, W = label.shape
    stride = W + K.KEY_PAD
    keys = np.full((H + K.KEY_PAD) * stride, K._NO_KEY, np.uint64)
    cover = np.zeros(len(keys), np.uint8)
    codes = np.empty(H * W, np.int64)
    depth = np.random.default_rng(0).uniform(1, 9, H * W).astype(np.float32).view(np.uint32)
    for r in range(H):
        for c in range(W):
            q = r * W + c
            if label[r, c] == LABEL_EMPTY:
                continue
            codes[q] = q if label[r, c] == LABEL_BACKGROUND else -2 - q
            keys[r * stride + c] = (np.uint64(depth[q]) << np.uint64(32)) | np.uint64(q)
            cover[r * stride + c] = label[r, c] == LABEL_ACTOR
    rgb = np.ascontiguousarray(img.reshape(-1, 3))
    B, n = p.bins_per_channel, p.n_llr_bins
    return K.score_keys(
        keys,
        codes,
        cover,
        rgb,
        rgb,
        W,
        H,
        B,
        p.epsilon,
        p.w_max,
        p.d_c_for(W),
        n,
        p.weighted if weighted is None else weighted,
        p.floor(),
        min_actor_px,
        p.window_factor if p.windowed else 0.0,
        p.d_c_actor_factor if p.actor_scaled_d_c else 0.0,
        np.empty(K.score_work_size(B, W, H), np.int64),
        np.empty(n),
        np.empty(n),
    )


@pytest.mark.parametrize("seed", range(6))
def test_numba_scorer_equals_numpy_variance_ratio(seed):
    """The compiled scorer reads the z-buffer (no image): against the numpy score of the
    image it stands for, and its pixel counts against the labels."""
    rng = np.random.default_rng(100 + seed)
    img, target, valid = random_labelled_image(rng, 24, 32)
    label = np.where(valid, np.where(target, LABEL_ACTOR, LABEL_BACKGROUND), LABEL_EMPTY).astype(
        np.uint8
    )
    p = DetectabilityParams(bins_per_channel=int(rng.choice([4, 8, 16])))
    for weighted in (True, False):
        want = variance_ratio(img, target, weighted=weighted, valid_mask=valid, params=p)
        got, n_a, n_cov = compiled_score(img, label, p, weighted=weighted)
        assert got == pytest.approx(want, rel=1e-12)  # summation order
        assert n_a == n_cov == np.count_nonzero(target & valid)
    # too few actor pixels: -1; no background pixel: -2
    n_a = int(np.count_nonzero(target & valid))
    assert compiled_score(img, label, p, min_actor_px=n_a + 1)[0] == -1.0
    only_actor = np.where(label == LABEL_BACKGROUND, LABEL_EMPTY, label).astype(np.uint8)
    assert compiled_score(img, only_actor, p)[0] == -2.0


def _actor_on(background_rgb, H=40, W=40, box=(16, 24, 18, 22)):
    img = np.empty((H, W, 3), np.uint8)
    img[:] = background_rgb
    target = np.zeros((H, W), bool)
    r0, r1, c0, c1 = box
    target[r0:r1, c0:c1] = True
    img[target] = BLUE
    return img, target


@pytest.mark.parametrize("seed", range(3))
def test_variance_ratio_decomposition(seed):
    """Var(h; (p_a + p_b)/2) = (V_a + V_b)/2 + (m_a - m_b)**2/4, so
    R = (V_a + V_b)/(2 (V_a + V_b + f)) + (m_a - m_b)**2 / (4 (V_a + V_b + f)):
    at most 1/2 when the classes' mean log-likelihoods coincide."""
    rng = np.random.default_rng(seed)
    img, target, valid = random_labelled_image(rng, 20, 20)
    p = DetectabilityParams()
    from darhp.planner.detectability import likelihood_image

    llr = likelihood_image(img, target, valid, p)
    k = np.clip(np.floor((llr + p.llr_max) / (2 * p.llr_max) * p.n_llr_bins), 0, p.n_llr_bins - 1)
    h = -p.llr_max + (k + 0.5) * p.llr_step  # binned values
    a, b = target & valid, ~target & valid
    va, vb = h[a].var(), h[b].var()
    ma, mb = h[a].mean(), h[b].mean()
    f = p.floor()
    want = (va + vb) / (2 * (va + vb + f)) + (ma - mb) ** 2 / (4 * (va + vb + f))
    assert variance_ratio(img, target, weighted=False, valid_mask=valid, params=p) == pytest.approx(
        want, rel=1e-10
    )


def test_distinct_colours_score_far_above_same_colours():
    rng = np.random.default_rng(0)
    distinct, t = _actor_on(RED)
    same, _ = _actor_on(BLUE)
    # mild noise so that neither image is degenerate
    noisy = [
        np.clip(x.astype(int) + rng.integers(-6, 7, x.shape), 0, 255).astype(np.uint8)
        for x in (distinct, same)
    ]
    for weighted in (True, False):
        r_distinct = variance_ratio(noisy[0], t, weighted=weighted)
        r_same = variance_ratio(noisy[1], t, weighted=weighted)
        # indistinguishable classes give R <= 1/2 (see test_variance_ratio_decomposition)
        assert r_same <= 0.5
        assert r_distinct > 100.0 * r_same


def test_confusing_pixels_near_actor_lower_weighted_score_only():
    near_img, t = _actor_on(RED)
    far_img = near_img.copy()
    # the same number (24) of actor-coloured background pixels, next to the actor or in a corner
    near_img[14:16, 16:22] = BLUE
    near_img[24:26, 16:22] = BLUE
    far_img[0:4, 0:6] = BLUE
    assert (
        np.all(near_img[~t] == BLUE, axis=-1).sum()
        == np.all(far_img[~t] == BLUE, axis=-1).sum()
        == 24
    )
    p = DetectabilityParams()
    unw_near = variance_ratio(near_img, t, weighted=False, params=p)
    unw_far = variance_ratio(far_img, t, weighted=False, params=p)
    w_near = variance_ratio(near_img, t, weighted=True, params=p)
    w_far = variance_ratio(far_img, t, weighted=True, params=p)
    assert unw_near == pytest.approx(unw_far, rel=1e-12)  # colour only: placement does not matter
    assert w_near < 0.8 * w_far
    # and the far-away confusion costs the weighted score nothing more than unweighted
    assert w_far >= unw_far * 0.99


def test_no_actor_or_no_background_raises():
    img, t = _actor_on(RED)
    with pytest.raises(ValueError, match="no actor pixels"):
        variance_ratio(img, np.zeros_like(t))
    with pytest.raises(ValueError, match="no background pixels"):
        variance_ratio(img, np.ones_like(t))
    with pytest.raises(ValueError, match="no background pixels"):
        variance_ratio(img, t, valid_mask=t)  # everything else empty
    with pytest.raises(InputError, match="expected"):
        variance_ratio(img[..., :2], t)


def test_empty_pixels_are_excluded():
    img, t = _actor_on(RED)
    img[0:10, 0:10] = GREEN
    valid = np.ones_like(t)
    junk = np.zeros((40, 15, 3), np.uint8) + np.array(
        BLUE, np.uint8
    )  # actor-coloured junk, masked out
    wide = np.concatenate([img, junk], axis=1)
    wide_t = np.concatenate([t, np.zeros((40, 15), bool)], axis=1)
    wide_v = np.concatenate([valid, np.zeros((40, 15), bool)], axis=1)
    p = DetectabilityParams(d_c_px=10.0)  # fixed d_c: the widths differ
    for weighted in (True, False):
        assert variance_ratio(
            wide, wide_t, valid_mask=wide_v, weighted=weighted, params=p
        ) == pytest.approx(variance_ratio(img, t, weighted=weighted, params=p), rel=1e-12)


def test_detectability_cost_positive_and_decreasing():
    s = np.array([0.0, 0.1, 1.0, 3.0, 10.0, 1e4])
    c = detectability_cost(s)
    assert np.all(c > 0) and np.all(np.diff(c) < 0)
    assert detectability_cost(0.0) == 1.0 and detectability_cost(1.0) == 0.5
    assert detectability_cost(2.0, scale=2.0) == 0.5


def test_compiled_look_at_rotations_equal_the_numpy_twin_bit_for_bit():
    """The scorer's rotations in one compiled pass against the numpy code they replaced, on
    random eyes and targets at scales from millimetres to hectometres, straight up and down,
    and a coincident eye, which both refuse."""
    from darhp.planner.detectability import look_at_rotations_numpy

    rng = np.random.default_rng(4)
    for trial in range(500):
        n = int(rng.integers(1, 40))
        eyes = rng.normal(0, 30, (n, 3))
        targets = eyes + rng.normal(0, 5, (n, 3)) * rng.choice([1e-3, 1.0, 100.0])
        if trial % 5 == 0:
            targets[0, :2] = eyes[0, :2]  # straight up or down
        np.testing.assert_array_equal(
            look_at_rotations(eyes, targets), look_at_rotations_numpy(eyes, targets)
        )
    eyes = rng.normal(0, 30, (3, 3))
    for fn in (look_at_rotations, look_at_rotations_numpy):
        with pytest.raises(InputError, match="coincides"):
            fn(eyes, eyes.copy())


def test_actor_at_poses_equals_pose_apply_bit_for_bit():
    """Every pose in one product (compiled rotations and offsets) against ``Pose.apply`` per
    pose, the arithmetic the numpy renders of the actor use."""
    from darhp.planner.detectability import actor_at_poses

    rng = np.random.default_rng(21)
    xyz = (rng.normal(0, 0.6, (1500, 3)) + np.array([0, 0, 0.9])).astype(np.float32)
    for n in (1, 4, 9):
        poses = []
        for _ in range(n):
            q = rng.normal(size=4)
            poses.append(Pose(rng.uniform(-40, 40, 3), q / np.linalg.norm(q)))
        got = actor_at_poses(xyz, poses)
        want = np.concatenate([pose.apply(xyz) for pose in poses])
        assert got.dtype == np.float32 and got.shape == (n * len(xyz), 3)
        assert np.array_equal(got, want)
    assert actor_at_poses(xyz, []).shape == (0, 3)


def test_view_setup_and_finish_views_equal_their_numpy_twins():
    """The per-view setup (targets, rotations, distances, pose index) and the crop's hidden
    test with the visible fractions, compiled, against the numpy code they replaced."""
    from darhp.planner.detectability import crop_hidden_threshold, look_at_rotations_numpy

    rng = np.random.default_rng(22)
    counts = np.array([3, 0, 5, 2], np.int64)
    centres = rng.uniform(-10, 10, (4, 3))
    eyes = np.repeat(centres, counts, axis=0) + rng.normal(0, 4, (counts.sum(), 3))
    ok, targets, R, dist, pose = K.view_setup(eyes, centres, counts)
    assert ok
    assert np.array_equal(targets, np.repeat(centres, counts, axis=0))
    assert np.array_equal(R, look_at_rotations_numpy(eyes, targets))
    assert np.array_equal(dist, np.linalg.norm(targets - eyes, axis=1))
    assert np.array_equal(pose, np.repeat(np.arange(4), counts))
    assert not K.view_setup(targets[:1].copy(), centres[:1], np.array([1], np.int64))[0]
    p = DetectabilityParams()
    n = 400
    unocc = rng.integers(0, 80, n)
    actor_px = np.minimum(rng.integers(0, 80, n), unocc)
    scores = rng.uniform(0, 3, n)
    for crop in (True, False):
        for min_px in (5, 17, 40):
            got, frac = K.finish_views(
                scores, actor_px, unocc, crop, float(min_px), p.crop_visible_fraction, 5.0
            )
            thr = crop_hidden_threshold(min_px, unocc, p)
            want = np.where(actor_px >= thr, scores, 0.0) if crop else scores
            assert np.array_equal(got, want)
            np.testing.assert_array_equal(
                frac, np.divide(actor_px, unocc, out=np.full(n, np.nan), where=unocc > 0)
            )


def test_look_at_rotations_match_camera_pose():
    rng = np.random.default_rng(1)
    eyes = rng.normal(size=(20, 3)) * 5
    targets = rng.normal(size=(20, 3))
    targets[0] = eyes[0] + np.array([0, 0, -2.0])  # straight down
    R = look_at_rotations(eyes, targets)
    for i in range(20):
        np.testing.assert_allclose(
            R[i], CameraPose.look_at(eyes[i], targets[i]).R_world_cam, atol=1e-15
        )


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(7)
    return patch_yard(rng, 100_000, size_m=60.0), box_actor(rng, 2500)


@pytest.fixture(scope="module")
def prepared(scene):
    """The scene's background prepared with the default RenderParams."""
    return prepare_background(scene[0], RenderParams())


def _horizon(rng, n_poses, vs: ViewSphereParams):
    poses = [
        Pose.from_xyz_yaw(np.r_[rng.uniform(-20, 20, 2), 0.0], rng.uniform(-3, 3))
        for _ in range(n_poses)
    ]
    return poses, [view_sphere(p.p_enu_m + np.array([0, 0, vs.target_height_m]), vs) for p in poses]


def test_score_view_on_a_render_and_absent_actor_scores_zero(scene, prepared):
    actor = scene[1]
    bg = prepared
    cam = PinholeCamera(64, 48)
    a = Pose.from_xyz_yaw(np.array([0.0, 0.0, 0.0]))
    pose = CameraPose.look_at(np.array([4.0, 1.0, 2.5]), np.array([0.0, 0.0, 0.9]))
    view = render_view(cam, pose, bg, actor.transformed(a))
    assert score_view(view) == pytest.approx(
        variance_ratio(view.rgb, view.actor_mask, valid_mask=view.valid_mask), rel=1e-15
    )
    away = CameraPose.look_at(np.array([4.0, 1.0, 2.5]), np.array([8.0, 2.0, 0.9]))  # actor behind
    assert score_view(render_view(cam, away, bg, actor.transformed(a))) == 0.0


def test_score_viewpoints_equals_render_then_score(scene, prepared):
    actor = scene[1]
    params = RenderParams(actor_voxel_m=0.0)  # render_view downsamples in the world frame
    bg = dataclasses.replace(prepared, params=params)
    cam = params.camera()
    vs = ViewSphereParams()
    rng = np.random.default_rng(3)
    poses, layers = _horizon(rng, 4, vs)
    dp = DetectabilityParams(crop_factor=0.0, size_exponent=0.0)  # the scoring camera as given
    for prepared in (actor, prepare_actor_cloud(actor, bg)):
        got = score_viewpoints(
            cam, bg, prepared, poses, layers, dp, target_height_m=vs.target_height_m
        )
        assert [len(g) for g in got] == [len(v) for v in layers]
        for i, pose in enumerate(poses):
            for j, eye in enumerate(layers[i]):
                view = render_view(
                    cam,
                    CameraPose.look_at(eye, pose.p_enu_m + np.array([0, 0, 0.9])),
                    bg,
                    actor.transformed(pose),
                )
                assert got[i][j] == pytest.approx(score_view(view, dp), rel=1e-9, abs=1e-12)
    flat = np.concatenate(got)
    assert np.all(flat >= 0) and np.count_nonzero(flat) > len(flat) // 2


def test_score_viewpoints_bad_input(scene, prepared):
    actor = scene[1]
    bg = prepared
    with pytest.raises(InputError, match="viewpoint sets"):
        score_viewpoints(
            PinholeCamera(), bg, actor, [Pose.from_xyz_yaw(np.zeros(3))], [], DetectabilityParams()
        )
    with pytest.raises(InputError, match="prepare_background"):
        score_viewpoints(PinholeCamera(), scene[0], actor, [], [])
    with pytest.raises(InputError, match="Pose"):
        score_viewpoints(PinholeCamera(), bg, actor, [np.zeros(3)], [np.zeros((1, 3))])
    with pytest.raises(InputError, match=r"expected \(M, 3\)"):
        score_viewpoints(
            PinholeCamera(), bg, actor, [Pose.from_xyz_yaw(np.zeros(3))], [np.zeros((2, 2))]
        )


def test_low_resolution_ranks_views_like_320x240(scene, prepared):
    """The planner scores at 64x48; its ranking of the candidates of each predicted pose must
    agree with a 320x240 render. Measured on this scene (32 poses x 16 views, weighted score,
    default RenderParams vs 320x240 with LOD by distance only): mean Spearman rho over poses
    0.94, Kendall tau 0.84, Spearman pooled over all 512 views 0.97; the best 64x48 view is
    among the best three at 320x240 for 94 % of the poses; choosing by 64x48 loses 0.24 m of
    equivalent travel (lambda = 20) per pose against the best view, a random choice 4.97 m.
    The thresholds leave some margin for the random scene."""
    bg_cloud, actor = scene
    vs = ViewSphereParams(n_azimuth=8, elevations_deg=(15.0, 35.0))
    rng = np.random.default_rng(21)
    poses, layers = _horizon(rng, 32, vs)
    dp = DetectabilityParams()
    lo_p = RenderParams()
    # reference: 5x the resolution, LOD by distance only, at most one pixel per voxel
    hi_p = RenderParams(width_px=320, height_px=240, lod_factor=1.0, lod_points_per_px=0.0)
    # the prepared map does not depend on the resolution (LOD is chosen per view)
    lo = score_viewpoints(lo_p.camera(), prepared, actor, poses, layers, dp)
    hi = score_viewpoints(hi_p.camera(), prepared, actor, poses, layers, dp)
    rhos, taus = [], []
    for a, b in zip(lo, hi):
        if np.ptp(b) > 0 and np.ptp(a) > 0:
            rhos.append(stats.spearmanr(a, b).statistic)
            taus.append(stats.kendalltau(a, b).statistic)
    pooled = stats.spearmanr(np.concatenate(lo), np.concatenate(hi)).statistic
    assert len(rhos) >= 25
    # the best low-resolution view is among the 3 best high-resolution views for most poses
    top = [np.argmax(a) in np.argsort(b)[-3:] for a, b in zip(lo, hi)]
    # what planning loses: lambda * (L(320x240 score of the 64x48 choice) - L(best)), metres,
    # against picking a view at random
    regret = np.mean(
        [
            20 * (detectability_cost(b[np.argmax(a)]) - detectability_cost(b.max()))
            for a, b in zip(lo, hi)
        ]
    )
    random_pick = np.mean(
        [20 * (np.mean(detectability_cost(b)) - detectability_cost(b.max())) for b in hi]
    )
    assert regret < 0.15 * random_pick
    assert np.mean(rhos) > 0.85 and np.mean(taus) > 0.7 and pooled > 0.9 and np.mean(top) > 0.8


def test_actor_coloured_surroundings_score_lower_in_a_render():
    """End to end: the same actor against actor-coloured walls scores far below against
    contrasting ones."""
    rng = np.random.default_rng(4)
    actor = box_actor(rng, 2500)

    def walls(rgb):
        pts = rng.uniform([-10, -10, 0], [10, 10, 0], (30_000, 3))
        back = rng.uniform([-6, 4, 0], [6, 4, 4], (20_000, 3))
        xyz = np.concatenate([pts, back]).astype(np.float32)
        col = np.clip(np.array(rgb) + rng.normal(0, 5, (len(xyz), 3)), 0, 255).astype(np.uint8)
        from darhp.planner.cloud import RgbCloud

        return prepare_background(RgbCloud(xyz, col), RenderParams())

    pose = Pose.from_xyz_yaw(np.zeros(3))
    eye = [np.array([[0.0, -5.0, 2.5]])]
    same = score_viewpoints(PinholeCamera(), walls(ACTOR_SHIRT_RGB), actor, [pose], eye)[0][0]
    contrast = score_viewpoints(PinholeCamera(), walls((200, 120, 40)), actor, [pose], eye)[0][0]
    assert contrast > 5 * same


def test_score_viewpoints_occluded_actor_scores_zero_and_empty_layers():
    rng = np.random.default_rng(8)
    from darhp.planner.cloud import RgbCloud

    ground = np.column_stack([rng.uniform(-15, 15, (40_000, 2)), np.zeros(40_000)])
    wall = np.column_stack(
        [np.full(20_000, 3.0), rng.uniform(-4, 4, 20_000), rng.uniform(0, 5, 20_000)]
    )
    xyz = np.concatenate([ground, wall]).astype(np.float32)
    rgb = np.concatenate([np.tile([60, 140, 60], (40_000, 1)), np.tile([200, 40, 40], (20_000, 1))])
    bg = prepare_background(RgbCloud(xyz, rgb), RenderParams())
    actor = box_actor(rng, 2000)
    pose = Pose.from_xyz_yaw(np.zeros(3))
    eyes = np.array([[6.0, 0.0, 2.0], [-5.0, 0.0, 2.0]])  # behind the wall at x = 3; in the open
    got = score_viewpoints(PinholeCamera(), bg, actor, [pose, pose], [eyes, np.zeros((0, 3))])
    assert got[0][0] == 0.0 and got[0][1] > 0.5
    assert got[1].shape == (0,)
