"""The trained actor detector: geometry and calibration against analytic or brute-force
answers, and a training smoke test (a few images, one mining round) that proves the
pipeline (render -> train -> calibrate -> save -> load -> detect), not the accuracy."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from darhp.sim.eval import detector as D
from darhp.sim.eval.trackers import iou, make_tracker, run_tracker
from darhp.sim.world import scene as scene_mod


@pytest.fixture(scope="module")
def tiny(tiny_detector):
    return tiny_detector


def test_detector_seeds_are_training_scenes_never_held_out_or_evaluated():
    train = set(D.TRAIN_SEEDS) | set(D.CALIBRATION_SEEDS)
    assert not train & set(D.TEST_SEEDS)
    # darhp evaluate flies seeds 0, 1, ... by default; --scenes 10 stays clear of them
    assert min(train) >= 100
    held = getattr(scene_mod, "HELD_OUT_SEEDS", None)
    if held is not None:
        assert not train & set(held)
        assert set(D.TEST_SEEDS) <= set(held)


def test_window_regression_round_trip_and_fill():
    p = D.DetectorParams()
    for box in [(10.0, 20.0, 12.0, 30.0), (5.0, 7.0, 30.0, 20.0)]:
        win = D._window_for_box(box, p)
        # the window has the detector's aspect and the box fills `fill` of its height or
        # (for a wide box) the box's width x aspect does
        assert win[2] / win[3] == pytest.approx(p.window_px[0] / p.window_px[1])
        assert max(box[3], box[2] * p.window_px[1] / p.window_px[0]) == pytest.approx(
            p.fill * win[3]
        )
        # same centre
        assert win[0] + win[2] / 2 == pytest.approx(box[0] + box[2] / 2)
        back = D._apply_regression(win, D._regression_target(win, box))
        assert back == pytest.approx(box)


def test_platt_fit_minimises_the_regularised_cross_entropy():
    rng = np.random.default_rng(3)
    s = np.concatenate([rng.normal(1.0, 1.0, 60), rng.normal(-1.0, 1.0, 90)])
    y = np.concatenate([np.ones(60, bool), np.zeros(90, bool)])
    a, b = D.fit_platt(s, y)
    t = np.where(y, 61 / 62, 1 / 92)

    def loss(a_, b_):
        p = 1 / (1 + np.exp(a_ * s + b_))
        return -np.sum(t * np.log(p) + (1 - t) * np.log(1 - p))

    grid = [
        (loss(a + da, b + db), da, db)
        for da in np.linspace(-0.3, 0.3, 31)
        for db in np.linspace(-0.3, 0.3, 31)
    ]
    best = min(grid)
    assert abs(best[1]) < 0.011 and abs(best[2]) < 0.011  # the grid's optimum is the fit
    assert a < 0  # higher score, more confident
    with pytest.raises(D.DetectorError, match="cannot calibrate"):
        D.fit_platt(s, np.ones_like(y))


def test_average_precision_against_the_hand_computed_curve():
    # confidences 0.9 R, 0.8 W, 0.7 R, 0.6 W for 3 objects: precision 1, 1/2, 2/3, 1/2 at
    # recall 1/3, 1/3, 2/3, 2/3; envelope: 1 on (0, 1/3], 2/3 on (1/3, 2/3], 0 beyond
    rec = [(0.9, True), (0.8, False), (0.7, True), (0.6, False)]
    assert D.average_precision(rec, 3) == pytest.approx(1 / 3 + (2 / 3) * (1 / 3))
    assert D.average_precision([], 3) == 0.0


def test_training_smoke_pipeline(tiny, tmp_path):
    model, path, imgs, cal = tiny
    info = model.info
    assert info["positive_images"] >= 4 and info["positive_windows"] >= 4 * 4
    assert len(info["rounds"]) == 2  # random negatives + one mining round
    assert info["rounds"][1]["negatives"] > info["rounds"][0]["negatives"]  # mining found some
    # the SVM (C = 0.01, strongly regularised) still tells most training windows apart
    # (a sign or label mix-up would give about 0 recall)
    assert info["rounds"][-1]["train_pos_recall"] > 0.75
    assert info["rounds"][-1]["train_neg_rejected"] > 0.9
    assert model.platt[0] < 0
    # the file round trip gives the same detections, as the evaluation's workers load it
    loaded = D.ActorDetector.load(path)
    for im in imgs[:2]:
        a = model.detect(im.rgb, min_confidence=0.0)
        b = loaded.detect(im.rgb, min_confidence=0.0)
        assert [(d.box, d.confidence) for d in a] == [(d.box, d.confidence) for d in b]
        assert all(0.0 <= d.confidence <= 1.0 for d in a)
        assert [d.confidence for d in a] == sorted((d.confidence for d in a), reverse=True)
    # on its own training images the detector's best window is the actor
    hits = []
    for im in imgs:
        if D._usable_box(im.box, im.rgb.shape, model.params):
            dets = model.detect(im.rgb, 0.0)
            hits.append(iou(dets[0].box, im.box) if dets else 0.0)
    assert np.mean(np.asarray(hits) >= 0.5) >= 0.5
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a model")
    with pytest.raises(D.DetectorError, match="cannot load"):
        D.ActorDetector.load(bad)


def test_detector_as_a_tracker_is_scored_on_every_frame(tiny):
    model, _, imgs, _ = tiny

    @dataclasses.dataclass
    class F:
        rgb: np.ndarray
        actor_box: tuple[int, int, int, int] | None

    frames = [F(im.rgb, im.box) for im in imgs[:3]]
    res = run_tracker(make_tracker("Detector", detector=model), frames)
    want = [iou(model.best_box(f.rgb), f.actor_box) if f.actor_box else math.nan for f in frames]
    # the first frame too is the detector's own output, not the given box
    np.testing.assert_allclose(res.iou, want)


def test_load_or_train_caches_by_recipe(tiny, tmp_path, monkeypatch):
    monkeypatch.setenv("DARHP_CACHE_DIR", str(tmp_path))
    calls = []

    def counting(spec, params=None, **kw):  # the smoke test trains for real
        calls.append(spec)
        return tiny[0]

    monkeypatch.setattr(D, "train_from_spec", counting)
    spec = D.TrainingSpec(
        images=3,
        calibration_images=3,
        train_seeds=D.TRAIN_SEEDS[:1],
        calibration_seeds=D.CALIBRATION_SEEDS[:1],
        kinds=("snow",),
    )
    params = tiny[0].params
    m1, p1, trained1 = D.load_or_train(spec, params)
    m2, p2, trained2 = D.load_or_train(spec, params)
    assert (trained1, trained2) == (True, False) and p1 == p2 and len(calls) == 1
    assert p1.parent == tmp_path / "detector" and p1.exists()
    np.testing.assert_array_equal(m1.weights, m2.weights)
    other = dataclasses.replace(spec, seed=1)
    assert D.model_path(other, params) != p1
