"""The short evaluation pipeline: outputs exist, the runs differ only in lambda."""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest

from darhp.cli import main as darhp_main
from darhp.planner.config import PlannerConfig
from darhp.sim.eval.mission import MissionConfig, run_mission
from darhp.sim.world.world import make_world

TRACKERS = ("KCF", "CSRT", "MIL", "CamShift", "ColorDetector", "Detector")


@pytest.fixture(scope="module")
def small_world():
    return make_world(seed=0, points=5000, duration_s=3.0)


def test_short_evaluation_writes_every_output(tmp_path, capsys, tiny_detector):
    out = tmp_path / "eval"
    argv = [
        "-q",
        "evaluate",
        "--duration",
        "2",
        "--points",
        "5000",
        "--fps",
        "5",
        "--width",
        "160",
        "--height",
        "120",
        "--out",
        str(out),
        "--detector-model",
        str(tiny_detector[1]),
        "--workers",
        "1",
        "--json",
    ]
    assert darhp_main(argv) == 0
    printed = json.loads(capsys.readouterr().out)
    runs = printed["runs"]
    assert [r["lambda"] for r in runs] == [0.0, PlannerConfig().lambda_detect]
    for r in runs:
        assert r["scene"] == "seed0"
        for key in (
            "travel_distance_m",
            "detectability_mean",
            "replans",
            "speed_max_m_s",
            "accel_max_m_s2",
            "replan_ms_median",
        ):
            assert np.isfinite(r[key]), key
        assert r["travel_distance_m"] > 0
        assert r["replans"] >= 1
        assert set(r["trackers"]) == set(TRACKERS)
        for t in r["trackers"].values():
            assert 0.0 <= t["mean_iou"] <= 1.0
            assert 0.0 <= t["frac_iou_ge_0_4"] <= 1.0
    assert json.loads((out / "results.json").read_text())["runs"] == runs
    md = (out / "results.md").read_text()
    assert "paper: DA-RHP" in md and "YOLOv3" in md and "not reproduced" in md
    for name in ("paths", "iou", "speed", "accel", "detectability"):
        assert (out / f"{name}_seed0.png").stat().st_size > 1000
    video = out / "footage_seed0.mp4"
    assert video.stat().st_size > 1000
    cap = cv2.VideoCapture(str(video))
    ok, img = cap.read()
    cap.release()
    assert ok and img.shape == (120, 2 * 160 + 4, 3)  # the two runs side by side


def test_runs_differ_only_in_lambda(small_world):
    cfg = MissionConfig(duration_s=2.0)
    base = PlannerConfig()
    a = run_mission(small_world, base, cfg, lambda_detect=0.0)
    b = run_mission(small_world, base, cfg, lambda_detect=20.0)
    again = run_mission(small_world, base, cfg, lambda_detect=0.0)
    assert a.config == b.config
    assert a.lambda_detect == 0.0 and b.lambda_detect == 20.0
    assert dataclasses.replace(b.planner_config, lambda_detect=0.0) == a.planner_config
    # same seed, world and config: a repeated run is identical, so lambda is the only cause
    np.testing.assert_array_equal(a.p_enu_m, again.p_enu_m)
    np.testing.assert_array_equal(a.actor_p_enu_m, b.actor_p_enu_m)
    np.testing.assert_array_equal(a.p_enu_m[0], b.p_enu_m[0])  # same start
    assert [r.lambda_detect for r in b.replans] == [20.0] * len(b.replans)
    assert [r.lambda_detect for r in a.replans] == [0.0] * len(a.replans)


def test_truth_fed_tracker_scores_one_on_real_footage(small_world):
    from darhp.sim.eval.evaluate import footage_detectability, render_footage
    from darhp.sim.eval.footage import FootageCamera
    from darhp.sim.eval.trackers import TruthTracker, run_tracker

    cfg = MissionConfig(duration_s=1.0, footage_fps=5.0, observations="noisy")
    log = run_mission(small_world, PlannerConfig(), cfg, lambda_detect=0.0)
    frames = render_footage(small_world, log, FootageCamera(width_px=160, height_px=120))
    assert len(frames) == 6
    # the drone starts on the view sphere looking at the actor: it is in every frame
    assert all(f.actor_box is not None for f in frames)
    res = run_tracker(TruthTracker([f.actor_box for f in frames]), frames)
    np.testing.assert_allclose(res.iou, 1.0)
    det, visible = footage_detectability(frames)
    assert visible == 1.0 and np.all(det > 0)


def test_win_rates_count_scenes_where_the_larger_lambda_wins():
    from darhp.sim.eval.evaluate import win_rates

    def run(scene, lam, kcf, det, dist):
        return {
            "scene": scene,
            "lambda": lam,
            "detectability_mean": det,
            "travel_distance_m": dist,
            "trackers": {"KCF": {"mean_iou": kcf}},
        }

    runs = [
        run("a", 0.0, 0.2, 1.0, 10.0),
        run("a", 20.0, 0.5, 2.0, 12.0),  # DA wins
        run("b", 0.0, 0.6, 1.0, 10.0),
        run("b", 20.0, 0.1, 0.5, 15.0),  # DA loses
        run("c", 0.0, 0.3, 1.0, 10.0),
        run("c", 20.0, 0.3, 1.5, 13.0),  # tie on KCF
    ]
    w = win_rates(runs, [0.0, 20.0])
    assert w["scenes"] == 3
    assert w["mean_iou"]["KCF"] == pytest.approx((1 + 0 + 0.5) / 3)
    assert w["detectability_mean"] == pytest.approx(2 / 3)
    assert w["travel_ratio_mean"] == pytest.approx((1.2 + 1.5 + 1.3) / 3)
