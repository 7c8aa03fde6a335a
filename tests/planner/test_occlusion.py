"""Tests of occlusion in planner.detectability: hidden views cost the maximum, partly
hidden ones are scored on their visible pixels, and the visible fraction of the compiled
pass equals brute-force counts from the numpy reference renderer (with and without map)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from darhp.planner.camera import CameraPose, PinholeCamera
from darhp.planner.cloud import RgbCloud
from darhp.planner.detectability import (
    DetectabilityParams,
    PreparedActor,
    ViewScores,
    detectability_cost,
    prepare_actor_cloud,
    score_view,
    score_viewpoints,
    score_viewpoints_detail,
)
from darhp.planner.geometry import Pose
from darhp.planner.render import LABEL_ACTOR, RenderParams, prepare_background, render_view
from darhp.planner.viewsphere import ViewSphereParams, view_spheres
from darhp.sim.world.synthetic import box_actor, patch_yard

TARGET_H = 0.9  # look-at height above the actor's feet (ViewSphereParams default)


def uncropped(**kw) -> DetectabilityParams:
    """The score on the scoring camera as given and without the size term: what these tests
    compare with ``render_view`` of that camera (the defaults crop and weigh by size)."""
    return DetectabilityParams(crop_factor=0.0, size_exponent=0.0, **kw)


def _wall_map(
    rng: np.random.Generator, wall_x_m: float, top_m: float, spacing_m: float = 0.08
) -> RgbCloud:
    """A red wall, the plane x = wall_x_m, 10 m wide (|y| <= 5), from the ground to top_m,
    sampled at about spacing_m, on a green ground square of 30 m (10 cm spacing)."""
    n_w = int(10.0 * top_m / spacing_m**2)
    wall = np.column_stack(
        [np.full(n_w, wall_x_m), rng.uniform(-5, 5, n_w), rng.uniform(0, top_m, n_w)]
    )
    g = rng.uniform(-15, 15, (90_000, 2))
    xyz = np.concatenate([wall, np.column_stack([g, np.zeros(len(g))])]).astype(np.float32)
    rgb = np.concatenate([np.tile([200, 40, 40], (n_w, 1)), np.tile([60, 140, 60], (len(g), 1))])
    return RgbCloud(xyz, rgb.astype(np.uint8))


def _eyes_facing(side: float, n: int = 5) -> np.ndarray:
    """N camera centres on the default view sphere (r_d 5 m, 25 deg elevation) of an actor
    at the origin, within +-20 deg of azimuth around the +x (side 1) or -x (side -1) axis."""
    el = np.radians(25.0)
    az = np.radians(np.linspace(-20, 20, n)) + (0.0 if side > 0 else np.pi)
    return np.column_stack(
        [
            5 * np.cos(el) * np.cos(az),
            5 * np.cos(el) * np.sin(az),
            TARGET_H + 5 * np.sin(el) * np.ones(n),
        ]
    )


@pytest.fixture(scope="module")
def actor() -> RgbCloud:
    return box_actor(np.random.default_rng(3), 2500)


def test_actor_fully_behind_a_wall_costs_exactly_the_maximum(actor):
    # wall at x = 2.5, 4 m tall; eyes on the +x side at z = 3.0 see over it only above
    # 3.0 - (3.0 - 4.0) * 4.53 / 2.0 = 5.3 m at the actor: all of it is hidden
    rng = np.random.default_rng(0)
    bg = prepare_background(_wall_map(rng, 2.5, 4.0), RenderParams())
    dp = uncropped()
    pose = Pose.from_xyz_yaw(np.zeros(3), 0.4)
    hidden, clear = _eyes_facing(+1), _eyes_facing(-1)
    d = score_viewpoints_detail(
        RenderParams().camera(), bg, actor, [pose, pose], [hidden, clear], dp
    )
    h, c = d
    assert np.all(h.unoccluded_px >= 12)  # the actor is in frame: ~15-25 px unoccluded
    assert np.all(h.actor_px < dp.min_actor_px)
    assert np.all(h.visible_fraction < 0.2)
    assert np.all(h.scores == 0.0)
    assert np.all(detectability_cost(h.scores) == 1.0)  # exactly the maximum cost
    # from the open side the same actor is visible and scores > 0 (cost < 1)
    assert np.all(c.actor_px >= 2 * dp.min_actor_px) and np.all(c.visible_fraction > 0.6)
    assert np.all(c.scores > 0.0) and np.all(detectability_cost(c.scores) < 1.0)
    # score_viewpoints returns the same scores
    plain = score_viewpoints(RenderParams().camera(), bg, actor, [pose, pose], [hidden, clear], dp)
    for a, b in zip(plain, d):
        np.testing.assert_array_equal(a, b.scores)


def test_min_actor_px_is_the_threshold(actor):
    """A view with exactly min_actor_px visible pixels keeps its score; one more required
    and it scores exactly 0."""
    rng = np.random.default_rng(1)
    bg = prepare_background(_wall_map(rng, 2.5, 2.3), RenderParams())  # head and shoulders show
    pose = Pose.from_xyz_yaw(np.zeros(3), 0.0)
    cam = RenderParams().camera()
    eyes = _eyes_facing(+1)
    d1 = score_viewpoints_detail(cam, bg, actor, [pose], [eyes], uncropped(min_actor_px=1))[0]
    assert np.all(d1.actor_px < d1.unoccluded_px) and np.any(d1.actor_px >= 2)  # partly hidden
    for j in np.nonzero(d1.actor_px >= 2)[0]:
        k = int(d1.actor_px[j])
        at = score_viewpoints_detail(
            cam, bg, actor, [pose], [eyes[j : j + 1]], uncropped(min_actor_px=k)
        )[0]
        above = score_viewpoints_detail(
            cam, bg, actor, [pose], [eyes[j : j + 1]], uncropped(min_actor_px=k + 1)
        )[0]
        assert at.scores[0] == d1.scores[j] and at.scores[0] > 0
        assert above.scores[0] == 0.0 and above.actor_px[0] == k


def test_half_hidden_actor_visible_fraction_matches_brute_force(actor):
    """Wall at x = 2.5 with its top at 2.05 m; from eyes at z = 3.01, 4.53 m out (2.03 m
    from the wall), the sight line over the top reaches the actor at 3.01 - 0.96 * 4.53 /
    2.03 = 0.87 m (0.7 m at 20 deg azimuth), about its middle, so roughly half the actor's
    pixels are hidden. The compiled pass's
    counts are compared with a brute-force count: numpy reference renders of the same view
    with and without the map (render_view downsamples the actor in the world frame, the
    planner in the body frame, so the points differ slightly: measured over 3 maps x 2 yaws
    x 5 views, |fraction difference| <= 0.034 and unoccluded counts within 4 px; asserted
    0.05 and 5 %). At 192x144 the actor covers 90-160 px, so one pixel is about 1 %."""
    rng = np.random.default_rng(2)
    params = RenderParams(width_px=192, height_px=144)
    bg = prepare_background(_wall_map(rng, 2.5, 2.05), params)
    cam = params.camera()
    pose = Pose.from_xyz_yaw(np.zeros(3), 0.3)
    eyes = _eyes_facing(+1)
    dp = DetectabilityParams(
        crop_factor=0.0, size_exponent=0.0, min_actor_px=5 * 9
    )  # the default scaled with the pixel count
    d = score_viewpoints_detail(cam, bg, actor, [pose], [eyes], dp)[0]
    world = actor.transformed(pose)
    for j, eye in enumerate(eyes):
        cp = CameraPose.look_at(eye, np.array([0.0, 0.0, TARGET_H]))
        full = render_view(cam, cp, bg, world, backend="numpy")
        bare = render_view(cam, cp, bg, world, backend="numpy", draw_background=False)
        n_vis = int(np.count_nonzero(full.label == LABEL_ACTOR))
        n_all = int(np.count_nonzero(bare.label == LABEL_ACTOR))
        assert n_all > 80 and 0.3 < n_vis / n_all < 0.7  # really half hidden
        assert d.visible_fraction[j] == pytest.approx(n_vis / n_all, abs=0.05)
        assert abs(int(d.unoccluded_px[j]) - n_all) <= 0.05 * n_all
        # scored on the visible pixels only: the score of that render (actor pixels after the
        # z-test), both well above 0
        assert d.scores[j] > 0 and score_view(full, dp) > 0


def test_visible_pixels_are_scored_exactly(actor):
    """With the actor not downsampled (the same points on both paths) the compiled pass and
    the numpy reference agree exactly on the counts, and its score is the variance ratio of
    the numpy render, whose actor pixels are only the visible ones."""
    rng = np.random.default_rng(5)
    params = RenderParams(actor_voxel_m=0.0)
    bg = prepare_background(_wall_map(rng, 2.5, 2.05), params)  # about half hidden from +x
    cam = params.camera()
    pose = Pose.from_xyz_yaw(np.zeros(3), 0.3)
    eyes = np.concatenate([_eyes_facing(+1, 3), _eyes_facing(-1, 2)])
    dp = uncropped(min_actor_px=1)
    d = score_viewpoints_detail(cam, bg, actor, [pose], [eyes], dp)[0]
    world = actor.transformed(pose)
    for j, eye in enumerate(eyes):
        cp = CameraPose.look_at(eye, np.array([0.0, 0.0, TARGET_H]))
        full = render_view(cam, cp, bg, world, backend="numpy")
        bare = render_view(cam, cp, bg, world, backend="numpy", draw_background=False)
        assert d.actor_px[j] == np.count_nonzero(full.label == LABEL_ACTOR)
        assert d.unoccluded_px[j] == np.count_nonzero(bare.label == LABEL_ACTOR)
        assert d.scores[j] == pytest.approx(score_view(full, dp), rel=1e-9, abs=1e-12)
    assert np.all(d.visible_fraction[:3] < 0.8) and np.all(d.visible_fraction[3:] > 0.6)


@pytest.fixture(scope="module")
def random_scene():
    rng = np.random.default_rng(11)
    return prepare_background(patch_yard(rng, 30_000, size_m=30.0), RenderParams()), rng


def test_numba_detail_equals_numpy_reference(random_scene, actor):
    bg, rng = random_scene
    vs = ViewSphereParams(n_azimuth=6, elevations_deg=(10.0, 40.0))
    poses = [
        Pose.from_xyz_yaw(np.r_[rng.uniform(-8, 8, 2), 0.0], rng.uniform(-3, 3)) for _ in range(3)
    ]
    layers = view_spheres(poses, vs)
    cam = PinholeCamera(64, 48)
    prep = prepare_actor_cloud(actor, bg)
    dp = uncropped()
    for weighted in (True, False):
        got = score_viewpoints_detail(cam, bg, prep, poses, layers, dp, weighted=weighted)
        ref = score_viewpoints_detail(
            cam,
            bg,
            prep,
            poses,
            layers,
            dp,
            weighted=weighted,
            backend="numpy",
        )
        for g, r in zip(got, ref):
            np.testing.assert_array_equal(g.actor_px, r.actor_px)
            np.testing.assert_array_equal(g.unoccluded_px, r.unoccluded_px)
            np.testing.assert_array_equal(g.visible_fraction, r.visible_fraction)
            np.testing.assert_allclose(g.scores, r.scores, rtol=1e-9, atol=1e-12)  # summation order
    flat = np.concatenate([g.visible_fraction for g in got])
    assert np.all((flat >= 0) & (flat <= 1))
    # the scene has houses and mounds: some views are partly hidden, none is empty
    assert np.all(np.concatenate([g.unoccluded_px for g in got]) > 0) and np.any(flat < 0.9)


@pytest.mark.parametrize(
    "dp",
    [DetectabilityParams(), DetectabilityParams(metric="window_weighted", min_actor_px=1)],
    ids=["default", "window_weighted"],
)
def test_numba_detail_equals_numpy_reference_with_crop_and_size(random_scene, actor, dp):
    """The default score (crop, size term) and a windowed one through the whole compiled
    pass (z-buffer scored in place, crop hidden test, fractions) against the numpy renders
    scored by ``score_view`` and the numpy hidden test."""
    bg, _ = random_scene
    rng = np.random.default_rng(2)  # 8 of the 20 views visible, some in part
    vs = ViewSphereParams(n_azimuth=5, elevations_deg=(20.0, 50.0))
    poses = [
        Pose.from_xyz_yaw(np.r_[rng.uniform(-8, 8, 2), 0.0], rng.uniform(-3, 3)) for _ in range(2)
    ]
    layers = view_spheres(poses, vs)
    prep = prepare_actor_cloud(actor, bg)
    cam = PinholeCamera(64, 48)
    got = score_viewpoints_detail(cam, bg, prep, poses, layers, dp)
    ref = score_viewpoints_detail(cam, bg, prep, poses, layers, dp, backend="numpy")
    for g, r in zip(got, ref):
        np.testing.assert_array_equal(g.actor_px, r.actor_px)
        np.testing.assert_array_equal(g.unoccluded_px, r.unoccluded_px)
        np.testing.assert_array_equal(g.visible_fraction, r.visible_fraction)
        np.testing.assert_allclose(g.scores, r.scores, rtol=1e-9, atol=1e-12)  # summation order
    assert np.count_nonzero(np.concatenate([g.scores for g in got])) >= 5


def test_absent_actor_has_nan_fraction_and_zero_score(random_scene):
    bg, _ = random_scene
    empty = PreparedActor(
        np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), np.zeros(0, np.float32)
    )
    eyes = np.array([[5.0, 0.0, 3.0], [0.0, 5.0, 2.0]])
    for backend in ("numba", "numpy"):
        d = score_viewpoints_detail(
            PinholeCamera(), bg, empty, [Pose.from_xyz_yaw(np.zeros(3))], [eyes], backend=backend
        )[0]  # type: ignore[arg-type]
        assert np.all(d.unoccluded_px == 0) and np.all(d.actor_px == 0)
        assert np.all(np.isnan(d.visible_fraction)) and np.all(d.scores == 0.0)
    v = ViewScores.from_counts(np.array([0.0, 2.0]), np.array([0, 3]), np.array([0, 4]))
    assert np.isnan(v.visible_fraction[0]) and v.visible_fraction[1] == 0.75 and len(v) == 2
    with pytest.raises(ValueError, match="read-only"):
        v.scores[0] = 1.0
    with pytest.raises(ValueError, match="backend"):
        score_viewpoints_detail(PinholeCamera(), bg, empty, [], [], backend="gl")  # type: ignore[arg-type]


def test_clear_views_clear_the_default_threshold(actor):
    """The measurement behind the default min_actor_px (see DetectabilityParams): over flat
    ground, every view of the default sphere (64x48, r_d 5 m, 25 deg) shows well over
    min_actor_px actor pixels, while the fully hidden views above leak at most a stray one."""
    rng = np.random.default_rng(4)
    g = rng.uniform(-30, 30, (60_000, 2))
    ground = RgbCloud(
        np.column_stack([g, np.zeros(len(g))]).astype(np.float32),
        np.tile(np.array([90, 140, 70], np.uint8), (len(g), 1)),
    )
    bg = prepare_background(ground, RenderParams())
    vs = ViewSphereParams()
    poses = [
        Pose.from_xyz_yaw(np.r_[rng.uniform(-10, 10, 2), 0.0], rng.uniform(-3, 3))
        for _ in range(12)
    ]
    d = score_viewpoints_detail(RenderParams().camera(), bg, actor, poses, view_spheres(poses, vs))
    vis = np.concatenate([x.actor_px for x in d])
    unocc = np.concatenate([x.unoccluded_px for x in d])
    # measured with this actor: visible 12-27 px, unoccluded 16-30 px (ground splats in
    # front of the feet hide a few)
    min_px = uncropped().min_actor_px
    assert vis.min() >= 2 * min_px and np.all(vis <= unocc)
    assert np.all(np.concatenate([x.scores for x in d]) > 0)
    hidden = dataclasses.replace(uncropped(), min_actor_px=1)
    bgw = prepare_background(_wall_map(rng, 2.5, 4.0), RenderParams())
    h = score_viewpoints_detail(
        RenderParams().camera(),
        bgw,
        actor,
        [Pose.from_xyz_yaw(np.zeros(3), 1.0)],
        [_eyes_facing(+1, 9)],
        hidden,
    )
    assert h[0].actor_px.max() <= 1
