"""``darhp demo`` end to end: simulated vehicle over UDP, world over zenoh, ``darhp run`` as a
child process flying it through MAVSDK, and the report."""

from __future__ import annotations

import json

import pytest
import tomllib

from darhp.cli import main as darhp_main
from darhp.planner.config import PlannerConfig
from darhp.sim.eval.demo import METRIC_KEYS


@pytest.mark.timeout(240)
def test_short_demo_end_to_end(tmp_path):
    out = tmp_path / "report"
    argv = [
        "-q",
        "demo",
        "--duration",
        "6",
        "--points",
        "20000",
        "--width",
        "160",
        "--height",
        "120",
        "--fps",
        "5",
        "--out",
        str(out),
    ]
    assert darhp_main(argv) == 0  # 0 only when darhp run exited 0 after SIGTERM
    metrics = json.loads((out / "metrics.json").read_text())
    for key in METRIC_KEYS:
        assert key in metrics, key
    assert metrics["lambda"] == PlannerConfig().lambda_detect  # the planner config's default
    assert metrics["service_exit_code"] == 0
    assert metrics["offboard_frac"] == 1.0  # OFFBOARD for the whole mission window
    assert metrics["replans"] >= 1
    assert metrics["travel_distance_m"] > 1.0  # the actor walks, the drone follows
    # the service streams at 50 Hz; the status-based rate is measured over the window
    assert 40.0 < metrics["setpoint_rate_hz"] < 60.0
    assert 3.0 < metrics["mean_distance_to_actor_m"] < 7.0  # r_d = 5 m
    assert metrics["geofence_violations"] == 0
    # issue 7: the flown path keeps the planner's clearance from the map (exact field)
    assert metrics["min_distance_to_map_m"] >= 0.9 and metrics["frac_within_clearance"] < 0.02
    for name in (
        "paths.png",
        "detectability.png",
        "speed.png",
        "accel.png",
        "footage.mp4",
        "service.log",
        "status.jsonl",
    ):
        assert (out / name).stat().st_size > 0, name
    cfg = tomllib.loads((out / "darhp-demo.toml").read_text())
    assert cfg["planner"]["lambda_detect"] == PlannerConfig().lambda_detect
    assert cfg["vehicle"]["address"].startswith("udpin://127.0.0.1:")
