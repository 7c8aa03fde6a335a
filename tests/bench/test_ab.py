"""darhp bench ab: the paired statistics, and two real workers taking turns."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from darhp.bench.ab import paired


def test_paired_statistics_equal_their_definition():
    rng = np.random.default_rng(3)
    a = [{"qp": float(x), "total": float(y)} for x, y in rng.uniform(0.2, 2.0, (41, 2))]
    b = [
        {"qp": 0.5 * p["qp"], "total": p["total"] * float(f)}
        for p, f in zip(a, rng.uniform(0.8, 1.3, 41))
    ]
    got = paired(a, b)
    assert got["qp"]["paired_ratio_median"] == 0.5 and got["qp"]["paired_ratio_q25"] == 0.5
    x = np.array([p["total"] for p in a])
    y = np.array([p["total"] for p in b])
    assert got["total"]["a_median_ms"] == round(float(np.median(x)), 4)
    assert got["total"]["b_median_ms"] == round(float(np.median(y)), 4)
    assert got["total"]["paired_ratio_median"] == round(float(np.median(y / x)), 3)
    assert got["total"]["paired_ratio_q75"] == round(float(np.percentile(y / x, 75)), 3)


SMALL = ["--points", "3000", "--replans", "5", "--rounds", "1", "--skip", "2", "--json"]


def test_two_workers_take_turns_on_the_same_workload():
    """A/A with this interpreter on a small map: every stage paired, the same commit."""
    out = subprocess.run(
        [sys.executable, "-m", "darhp", "bench", "ab", "--baseline", sys.executable, *SMALL],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout)
    assert res["pairs"] == 3 and res["a"] == res["b"]
    assert {"predict", "render_score", "dag", "qp", "total", "whole_call"} <= set(res["stages"])
    for st in res["stages"].values():
        assert st["a_median_ms"] > 0 and st["b_median_ms"] > 0
    whole, total = res["stages"]["whole_call"], res["stages"]["total"]
    assert whole["a_median_ms"] >= total["a_median_ms"]  # the call includes the stages
