"""The score variants of planner.detectability (``[planner.detectability] metric``):
each against a pixel-by-pixel brute force, the compiled scorer against numpy, and the
properties the windowed variants promise (contrast right behind the actor wins whatever
the far background; content outside the window does not matter)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from darhp.planner.camera import PinholeCamera
from darhp.planner.detectability import (
    METRICS,
    DetectabilityParams,
    prepare_actor_cloud,
    scoring_camera,
    variance_ratio,
)
from darhp.planner.render import (
    LABEL_ACTOR,
    LABEL_BACKGROUND,
    LABEL_EMPTY,
    RenderParams,
    prepare_background,
)

from .test_detectability import compiled_score

WHITE = (235, 235, 232)
DARK = (70, 50, 35)
RED = (200, 40, 40)


def brute_force(img, target, valid, p: DetectabilityParams) -> float:
    """R of the variant ``p.metric`` written out pixel by pixel with Python containers,
    from the definitions in ``DetectabilityParams``' docstring."""
    H, W = target.shape
    B = p.bins_per_channel
    U_a = [(r, c) for r in range(H) for c in range(W) if valid[r, c] and target[r, c]]
    r0, r1 = min(r for r, _ in U_a), max(r for r, _ in U_a)
    c0, c1 = min(c for _, c in U_a), max(c for _, c in U_a)
    box_h, box_w = r1 - r0 + 1, c1 - c0 + 1

    def in_window(r, c):
        if p.metric not in ("window", "window_weighted"):
            return True
        return (
            abs(r - (r0 + r1) / 2) <= p.window_factor * box_h / 2
            and abs(c - (c0 + c1) / 2) <= p.window_factor * box_w / 2
        )

    U_b = [
        (r, c)
        for r in range(H)
        for c in range(W)
        if valid[r, c] and not target[r, c] and in_window(r, c)
    ]

    def bin_of(rc):
        return tuple(int(ch) * B // 256 for ch in img[rc])

    def phi(q, U):
        return sum(1 for u in U if bin_of(u) == q) / len(U)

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
    weighted = p.metric in ("paper", "window_weighted", "actor_scaled")
    d_c = (
        p.d_c_actor_factor * box_h
        if p.metric in ("window_weighted", "actor_scaled")
        else p.d_c_for(W)
    )

    def w(u):
        if not weighted:
            return 1.0
        d = math.hypot(u[0] - ra, u[1] - ca)
        return p.w_max * (1 - d / d_c) + d / d_c if d <= d_c else 1.0

    weights = [w(u) for u in U_b]
    p_b = [0.0] * n
    for u, wu in zip(U_b, weights):
        p_b[k_of(I_l(u))] += wu / sum(weights)

    def var(prob):
        m = sum(pi * hi for pi, hi in zip(prob, centre))
        return sum(pi * (hi - m) ** 2 for pi, hi in zip(prob, centre))

    mix = [(x + y) / 2 for x, y in zip(p_a, p_b)]
    return var(mix) / (var(p_a) + var(p_b) + p.floor())


def random_image(rng, H=14, W=16):
    palette = np.array([WHITE, DARK, RED, (40, 60, 220), (120, 160, 60)], np.uint8)
    img = palette[rng.integers(0, len(palette), (H, W))]
    img = np.clip(img.astype(int) + rng.integers(-25, 25, img.shape), 0, 255).astype(np.uint8)
    target = np.zeros((H, W), bool)
    h, w = int(rng.integers(2, 5)), int(rng.integers(1, 3))
    r0, c0 = int(rng.integers(1, H - h - 1)), int(rng.integers(1, W - w - 1))
    target[r0 : r0 + h, c0 : c0 + w] = True
    img[target] = np.clip(np.array(WHITE) + rng.integers(-30, 30, (h * w, 3)), 0, 255)
    valid = rng.random((H, W)) > 0.1
    valid[target] = True
    return img, target, valid


def _params(rng, metric):
    return DetectabilityParams(
        metric=metric,
        bins_per_channel=int(rng.choice([4, 8])),
        n_llr_bins=int(rng.choice([16, 64])),
        window_factor=float(rng.choice([1.5, 2.0, 3.0])),
        d_c_actor_factor=float(rng.choice([0.7, 1.5])),
        w_max=float(rng.choice([4.0, 16.0])),
    )


@pytest.mark.parametrize("metric", METRICS)
@pytest.mark.parametrize("seed", range(3))
def test_each_variant_equals_pixel_brute_force(metric, seed):
    rng = np.random.default_rng([seed, 5])
    img, target, valid = random_image(rng)
    p = _params(rng, metric)
    want = brute_force(img, target, valid, p)
    assert variance_ratio(img, target, valid_mask=valid, params=p) == pytest.approx(want, rel=1e-12)


@pytest.mark.parametrize("metric", METRICS)
@pytest.mark.parametrize("seed", range(3))
def test_compiled_scorer_equals_numpy_for_each_variant(metric, seed):
    rng = np.random.default_rng([seed, 6])
    H, W = 14, 16
    img, target, valid = random_image(rng, H, W)
    p = _params(rng, metric)
    label = np.where(valid, np.where(target, LABEL_ACTOR, LABEL_BACKGROUND), LABEL_EMPTY).astype(
        np.uint8
    )
    got = compiled_score(img, label, p)[0]
    assert got == pytest.approx(variance_ratio(img, target, valid_mask=valid, params=p), rel=1e-12)


def _scene(near_rgb, far_rgb, H=60, W=80, box=(24, 36, 37, 42), near_px=6):
    """A white actor (rows r0..r1, cols c0..c1) with ``near_rgb`` within ``near_px`` of its
    box and ``far_rgb`` everywhere else."""
    r0, r1, c0, c1 = box
    img = np.empty((H, W, 3), np.uint8)
    img[:] = far_rgb
    img[max(r0 - near_px, 0) : r1 + near_px + 1, max(c0 - near_px, 0) : c1 + near_px + 1] = near_rgb
    target = np.zeros((H, W), bool)
    target[r0 : r1 + 1, c0 : c1 + 1] = True
    img[target] = WHITE
    noise = np.random.default_rng(0).integers(-6, 7, img.shape)
    return np.clip(img.astype(int) + noise, 0, 255).astype(np.uint8), target


@pytest.mark.parametrize("metric", ["window", "window_weighted"])
@pytest.mark.parametrize("far", [WHITE, DARK, RED, (120, 160, 60)])
def test_contrasting_immediate_background_outranks_matching_whatever_the_far(metric, far):
    """White actor: dark right around it beats white right around it, for any far
    background of either view (the far backgrounds are varied independently)."""
    p = DetectabilityParams(metric=metric, window_factor=2.0)
    contrast = [
        variance_ratio(*_scene(DARK, f), params=p) for f in (WHITE, DARK, RED, (120, 160, 60))
    ]
    matching = variance_ratio(*_scene(WHITE, far), params=p)
    assert min(contrast) > 2.0 * matching


def test_paper_metric_is_swayed_by_far_background():
    """Why the windowed variants exist: with the paper's metric a matching immediate
    background over a contrasting far one scores above a contrasting immediate one over a
    matching far one (the far pixels outnumber the near ones)."""
    p = DetectabilityParams(metric="paper")
    assert variance_ratio(*_scene(WHITE, DARK), params=p) > variance_ratio(
        *_scene(DARK, WHITE), params=p
    )


@pytest.mark.parametrize("metric", ["window", "window_weighted"])
def test_windowed_score_ignores_content_outside_the_window(metric):
    rng = np.random.default_rng(3)
    p = DetectabilityParams(metric=metric, window_factor=2.5)
    img, target = _scene(DARK, WHITE)
    base = variance_ratio(img, target, params=p)
    r0, r1, c0, c1 = 24, 36, 37, 42
    rows, cols = np.indices(target.shape)
    hr, hc = 1.25 * (r1 - r0 + 1), 1.25 * (c1 - c0 + 1)
    outside = (np.abs(rows - (r0 + r1) / 2) > hr) | (np.abs(cols - (c0 + c1) / 2) > hc)
    for _ in range(5):
        other = img.copy()
        other[outside] = rng.integers(0, 256, (int(outside.sum()), 3))
        assert variance_ratio(other, target, params=p) == base
    # and content inside the window does matter
    inside = ~outside & ~target
    other = img.copy()
    other[inside] = WHITE
    assert variance_ratio(other, target, params=p) < 0.5 * base


def test_params_reject_bad_variant_settings():
    from darhp.planner.errors import InputError

    with pytest.raises(InputError, match="metric"):
        DetectabilityParams(metric="fancy")
    with pytest.raises(InputError, match="window_factor"):
        DetectabilityParams(window_factor=0.5)
    with pytest.raises(InputError, match="crop_factor"):
        DetectabilityParams(crop_factor=0.5)


def test_crop_camera_spans_the_actor_heights_asked_for():
    """The crop's vertical field of view covers crop_factor actor heights at the
    viewpoint's distance, and min_actor_px grows with its pixels per solid angle."""
    from darhp.sim.world.synthetic import box_actor, patch_yard

    rng = np.random.default_rng(1)
    bg = prepare_background(patch_yard(rng, 5000), RenderParams())
    actor = prepare_actor_cloud(box_actor(rng), bg)
    h = float(actor.xyz[:, 2].max() - actor.xyz[:, 2].min())
    p = DetectabilityParams(crop_factor=3.0, crop_px=40)
    base = PinholeCamera()
    eyes = np.array([[5.0, 0.0, 1.0], [0.0, 5.0, 1.0]])
    targets = np.zeros((2, 3))
    cam, min_px = scoring_camera(base, p, actor, eyes, targets)
    d = float(np.linalg.norm(eyes[0] - targets[0]))
    assert cam.width_px == cam.height_px == 40
    assert 2 * d * math.tan(cam.vfov_rad / 2) == pytest.approx(3.0 * h, rel=1e-9)
    assert min_px == round(p.min_actor_px * (cam.fx / base.fx) ** 2)
    assert scoring_camera(base, dataclasses.replace(p, crop_factor=0.0), actor, eyes, targets) == (
        base,
        p.min_actor_px,
    )


@pytest.mark.parametrize("crop", [0.0, 4.0])
def test_size_exponent_multiplies_the_score_by_the_visible_pixels_over_the_threshold(crop):
    """size_exponent gamma: score = R * (actor_px / min_actor_px) ** gamma on the same render
    (checked against the unsized score and the render's own pixel counts); hidden stays 0."""
    from darhp.planner.detectability import score_viewpoints_detail
    from darhp.planner.geometry import Pose
    from darhp.sim.world.synthetic import box_actor, patch_yard

    rng = np.random.default_rng(2)
    bg = prepare_background(patch_yard(rng, 20_000), RenderParams())
    actor = prepare_actor_cloud(box_actor(rng), bg)
    pose = Pose.from_xyz_yaw(np.zeros(3), 0.3)
    az = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    eyes = np.column_stack([5 * np.cos(az), 5 * np.sin(az), np.full(8, 2.5)])
    eyes[0] = [40.0, 0.0, -30.0]  # below the ground, looking up through it: hidden
    cam = RenderParams().camera()
    plain = DetectabilityParams(crop_factor=crop, size_exponent=0.0)
    sized = dataclasses.replace(plain, size_exponent=2.0)
    a = score_viewpoints_detail(cam, bg, actor, [pose], [eyes], plain)[0]
    b = score_viewpoints_detail(cam, bg, actor, [pose], [eyes], sized)[0]
    _, min_px = scoring_camera(cam, plain, actor, eyes, np.tile([0.0, 0.0, 0.9], (8, 1)))
    np.testing.assert_array_equal(a.actor_px, b.actor_px)
    np.testing.assert_allclose(b.scores, a.scores * (a.actor_px / min_px) ** 2.0, rtol=1e-12)
    assert (a.scores > 0).sum() >= 6 and len(set(a.actor_px.tolist())) > 2
    assert np.all((a.scores == 0) == (b.scores == 0))


def test_size_exponent_must_be_finite_and_not_negative():
    from darhp.planner.errors import InputError

    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(InputError, match="size_exponent"):
            DetectabilityParams(size_exponent=bad)


def test_crop_hidden_test_caps_the_solid_angle_threshold_at_half_the_footprint():
    """With a crop, a clear actor far away is visible (before the cap, every view beyond
    about 6.5 m was hidden: the crop's actor footprint is about constant while the
    solid-angle threshold grows with distance squared), a view with most of the actor
    behind a wall is hidden, and every view's hidden decision is the rule's brute force."""
    from darhp.planner.cloud import RgbCloud
    from darhp.planner.detectability import crop_hidden_threshold, score_viewpoints_detail
    from darhp.planner.geometry import Pose
    from darhp.sim.world.synthetic import box_actor, patch_yard

    rng = np.random.default_rng(5)
    yard = patch_yard(rng, 20_000)
    # a wall 1.6 m tall between the actor and the eyes on the +x side
    n = 20_000
    wall = np.column_stack(
        [np.full(n, 2.0), rng.uniform(-1.5, 1.5, n), rng.uniform(0.0, 1.6, n)]
    ).astype(np.float32)
    cloud = RgbCloud(
        np.concatenate([yard.xyz, wall]),
        np.concatenate([yard.rgb, np.full((n, 3), 90, np.uint8)]),
    )
    bg = prepare_background(cloud, RenderParams())
    actor = prepare_actor_cloud(box_actor(rng), bg)
    pose = Pose.from_xyz_yaw(np.zeros(3), 0.0)
    cam = RenderParams().camera()
    p = DetectabilityParams(crop_factor=4.0, size_exponent=0.0)
    for dist in (3.0, 5.0, 7.5, 9.0):
        el = math.radians(15.0)
        az = np.array([0.0, math.pi / 2, math.pi, 1.5 * math.pi])  # +x: behind the wall
        eyes = np.column_stack(
            [
                dist * math.cos(el) * np.cos(az),
                dist * math.cos(el) * np.sin(az),
                np.full(4, 0.9 + dist * math.sin(el)),
            ]
        )
        d = score_viewpoints_detail(cam, bg, actor, [pose], [eyes], p)[0]
        _, min_px = scoring_camera(cam, p, actor, eyes, np.tile([0.0, 0.0, 0.9], (4, 1)))
        need = np.maximum(np.minimum(min_px, np.ceil(0.5 * d.unoccluded_px)), p.min_actor_px)
        np.testing.assert_array_equal(d.scores > 0, d.actor_px >= need)
        np.testing.assert_array_equal(need, crop_hidden_threshold(min_px, d.unoccluded_px, p))
        assert d.visible_fraction[0] < 0.5
        if dist >= 7.5:  # the cap decides (closer, the solid-angle threshold is lower)
            assert d.scores[0] == 0  # mostly behind the wall: hidden
        assert np.all(d.scores[1:] > 0)  # clear views are visible at every distance
        if dist == 9.0:
            assert np.all(d.actor_px[1:] < min_px)  # the uncapped threshold would hide them
    with pytest.raises(Exception, match="crop_visible_fraction"):
        DetectabilityParams(crop_visible_fraction=0.0)
