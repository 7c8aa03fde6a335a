"""Report helpers write readable files."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np

from darhp.sim.eval import report


def test_write_mp4_round_trip(tmp_path):
    frames = [np.full((48, 64, 3), i * 20, np.uint8) for i in range(6)]
    n = report.write_mp4(tmp_path / "a.mp4", frames, fps=10)
    assert n == 6
    cap = cv2.VideoCapture(str(tmp_path / "a.mp4"))
    count = 0
    while True:
        ok, img = cap.read()
        if not ok:
            break
        assert img.shape == (48, 64, 3)
        count += 1
    cap.release()
    assert count == 6


def test_draw_boxes_marks_pixels_and_keeps_input():
    img = np.zeros((50, 60, 3), np.uint8)
    out = report.draw_boxes(img, {"truth": (10, 10, 20, 20), "KCF": None}, legend=False)
    assert img.sum() == 0
    assert tuple(out[10, 15]) == (255, 255, 255)  # top edge of the truth box
    assert out[20, 20].sum() == 0  # inside stays untouched


def test_plots_and_tables(tmp_path):
    t = np.linspace(0, 5, 20)
    p = np.stack([t, np.sin(t), np.ones_like(t)], axis=1)
    xyz = np.random.default_rng(0).uniform(-5, 5, (500, 3))
    rgb = np.random.default_rng(1).integers(0, 255, (500, 3), dtype=np.uint8)
    files = [
        report.plot_topdown(
            tmp_path / "top.png",
            {"a": p, "b": p + 1},
            background_xyz=xyz,
            background_rgb=rgb,
            actor_enu_m=p * 0.5,
        ),
        report.plot_series(tmp_path / "s.png", {"x": (t, t)}, ylabel="v", title="t"),
        report.plot_panels(
            tmp_path / "p.png",
            {"KCF": {"a": (t, t)}, "MIL": {"a": (t, t)}, "CSRT": {}},
            ylabel="iou",
            title="iou",
        ),
    ]
    for f in files:
        assert f.stat().st_size > 1000
    md = report.markdown_table(["name", "v"], [["a", 0.12345], ["b", float("nan")]])
    assert md.splitlines()[2] == "| a | 0.123 |"
    assert "| b | - |" in md
    report.write_json(tmp_path / "x.json", {"a": np.float64(1.5), "b": np.arange(3), "c": math.inf})
    assert json.loads((tmp_path / "x.json").read_text()) == {"a": 1.5, "b": [0, 1, 2], "c": None}
