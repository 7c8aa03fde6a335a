"""Trackers and IOU on synthetic footage with known boxes."""

from __future__ import annotations

import numpy as np
import pytest

from darhp.sim.eval.trackers import (
    TRACKER_NAMES,
    ColorDetector,
    TruthTracker,
    iou,
    make_tracker,
    run_tracker,
    run_trackers,
)


def test_iou_analytic_values():
    assert iou((0, 0, 10, 10), (0, 0, 10, 10)) == pytest.approx(1.0)
    # half overlap along x: intersection 50, union 150
    assert iou((0, 0, 10, 10), (5, 0, 10, 10)) == pytest.approx(50 / 150)
    # contained box: 4 / 100
    assert iou((0, 0, 10, 10), (3, 3, 2, 2)) == pytest.approx(0.04)
    assert iou((0, 0, 10, 10), (10, 0, 5, 5)) == 0.0  # touching edges share no area
    assert iou(None, (0, 0, 1, 1)) == 0.0
    assert iou((0, 0, 0, 5), (0, 0, 1, 1)) == 0.0


def test_iou_matches_pixel_count():
    rng = np.random.default_rng(1)
    for _ in range(50):
        a = tuple(int(v) for v in rng.integers(0, 30, 2)) + tuple(
            int(v) for v in rng.integers(1, 20, 2)
        )
        b = tuple(int(v) for v in rng.integers(0, 30, 2)) + tuple(
            int(v) for v in rng.integers(1, 20, 2)
        )
        ma = np.zeros((60, 60), bool)
        mb = np.zeros((60, 60), bool)
        ma[a[1] : a[1] + a[3], a[0] : a[0] + a[2]] = True
        mb[b[1] : b[1] + b[3], b[0] : b[0] + b[2]] = True
        brute = (ma & mb).sum() / (ma | mb).sum()
        assert iou(a, b) == pytest.approx(brute)


def test_tracker_fed_truth_has_iou_one(moving_rectangle):
    frames = moving_rectangle(20)
    res = run_tracker(TruthTracker([f.actor_box for f in frames]), frames)
    assert res.init_frame == 0
    np.testing.assert_allclose(res.iou, 1.0)
    assert res.mean_iou == pytest.approx(1.0)
    assert res.frac_iou_ge(0.4) == 1.0


@pytest.mark.parametrize("name", ["KCF", "CSRT"])
def test_correlation_trackers_follow_easy_target(moving_rectangle, name):
    frames = moving_rectangle(40)
    res = run_tracker(make_tracker(name), frames)
    assert res.errors == 0
    assert res.mean_iou > 0.5
    assert res.frac_iou_ge(0.4) > 0.9


def test_all_trackers_run_and_colour_detector_finds_distinct_target(moving_rectangle):
    frames = moving_rectangle(15)
    results = run_trackers(frames)
    assert set(results) == set(TRACKER_NAMES)
    for r in results.values():
        assert r.iou.shape == (15,)
        assert np.all((r.iou >= 0) & (r.iou <= 1))
    # a solid red box on a blue-green texture: the colour blob is the box (up to the
    # opening's 1-pixel erosion at corners)
    assert results["ColorDetector"].mean_iou > 0.9


def test_colour_detector_reports_nothing_when_target_leaves(moving_rectangle):
    frames = moving_rectangle(2)
    det = ColorDetector()
    det.init(frames[0].rgb, frames[0].actor_box)
    empty = frames[0].rgb.copy()
    x, y, w, h = frames[0].actor_box
    empty[y : y + h, x : x + w] = empty[0:h, 0:w]  # paint background over the target
    assert det.update(empty) is None


def test_frames_without_truth_are_not_scored_and_init_waits_for_actor(moving_rectangle):
    frames = moving_rectangle(6)
    hidden = [type(f)(f.rgb, f.actor_mask, None) for f in frames[:2]] + frames[2:]
    res = run_tracker(make_tracker("KCF"), hidden)
    assert res.init_frame == 2
    assert np.all(np.isnan(res.iou[:2]))
    assert np.all(np.isfinite(res.iou[2:]))


def test_unknown_tracker_name():
    with pytest.raises(ValueError, match="unknown tracker"):
        make_tracker("YOLOv3")


def test_backprojection_matches_per_pixel_lookup():
    from darhp.sim.eval.trackers import ColorModelParams, _backproject, _ratio_histogram

    p = ColorModelParams(bins_per_channel=8)
    rgb = np.random.default_rng(3).integers(0, 256, (12, 16, 3), dtype=np.uint8)
    hist = _ratio_histogram(rgb, (2, 3, 5, 4), p)
    assert hist.shape == (8**3,) and hist.max() == 255
    bp = _backproject(rgb, hist, p)
    for r in range(12):
        for c in range(16):
            i, j, k = (int(v) // 32 for v in rgb[r, c])
            assert bp[r, c] == hist[(i * 8 + j) * 8 + k]
    # bins present only outside the box score 0; each box pixel's bin scores > 0
    assert np.all(bp[3:7, 2:7] > 0)


@pytest.mark.parametrize("name", ["CSRT", "MIL"])
@pytest.mark.parametrize("box", [(10, 10, 1, 1), (10, 10, 4, 4), (10, 10, 1, 30)])
def test_a_tracker_that_cannot_start_on_a_tiny_box_is_lost_not_raised(moving_rectangle, name, box):
    """Tiny initial boxes (an actor all but hidden at the edge of a wall, as in a held-out
    harness clip) make CSRT raise inside OpenCV on a 1-px side and MIL never return on
    4 x 4 or 1 x 30 px: the track is then lost, counted in ``errors``, with no box and IOU 0
    on the later frames, and the run goes on."""
    import dataclasses

    frames = [dataclasses.replace(f, actor_box=box) for f in moving_rectangle(6)]
    res = run_tracker(make_tracker(name), frames)
    too_small = min(box[2:]) < (2 if name == "CSRT" else 5)
    assert res.init_frame == 0 and res.iou[0] == 1.0  # the init frame is scored as given
    if too_small:
        assert res.errors == 1 and all(b is None for b in res.boxes[1:])
        np.testing.assert_array_equal(res.iou[1:], 0.0)
    else:
        assert res.errors == 0 and res.boxes[1] is not None
