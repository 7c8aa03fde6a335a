"""`darhp bench comms` runs end to end on a small cloud and reports every figure."""

from __future__ import annotations

from darhp.bench.comms import run


def test_bench_reports_all_measurements():
    r = run(points=2000, repeats=2)
    for name in (
        "decode_validate_cloud_ms",
        "decode_validate_pose_us",
        "latency_pose_ms",
        "latency_cloud_ms",
        "latency_cloud_decoded_ms",
        "store_offer_cloud_ms",
    ):
        assert r[name]["n"] >= 2 and r[name]["min"] > 0, name
    assert r["cloud_points"] == 2000 and r["cloud_bytes"] > 2000 * 16
