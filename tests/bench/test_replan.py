"""``darhp bench replan`` runs and prints the documented JSON (a smoke test: no timing asserted)."""

from __future__ import annotations

import json

import numpy as np

from darhp.cli import main
from darhp.sim.world.synthetic import snow_yard, white_actor


def test_bench_replan_prints_stage_statistics(capsys):
    # --no-pin: do not pin the test process to one core
    rc = main(
        [
            "bench",
            "replan",
            "--json",
            "--points",
            "20000",
            "--replans",
            "3",
            "--warmup",
            "1",
            "--actor-points",
            "500",
            "--resolution",
            "32x24",
            "--no-pin",
        ]
    )
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["resolution"] == "32x24" and out["viewpoints_per_step"] == 8 and out["n_steps"] == 4
    (run,) = out["runs"]
    assert (
        run["background_points"] == 20000
        and run["timed_replans"] == 3
        and run["failed_replans"] == 0
    )
    assert len(run["warmup_replans_ms"]) == 1
    for stage in ("render_score", "dag", "qp", "total"):
        s = run["stages_ms"][stage]
        assert 0.0 < s["median"] <= s["p95"] <= s["max"]
    assert run["map_prepare_ms"] > 0 and run["map_prepare_cpu_ms"] > 0
    lods = run["render_lods_ms"]  # the two parts of prepare_map, timed apart
    assert lods["wall"] > 0 and lods["lod0_points"] <= 20000 <= lods["stored_points"]
    assert run["map_prepare_ms"] >= lods["wall"]
    assert out["target_total_median_ms"] == {"200000": 6.0, "1000000": 8.0, "5000000": 30.0}
    assert run["targets"] == {
        "total_median_ms": None,
        "map_prepare_ms": None,
    }  # none for 20k points
    # issue 7: the clearance checks of each replan and the field's build are measured
    assert out["clearance_m"] == 1.0 and out["target_clearance_checks_median_ms_at_200k"] == 3.0
    field = run["clearance_field"]
    assert field["build_ms"] > 0 and field["nbytes"] > 0 and len(field["shape"]) == 3
    s = run["stages_ms"]["clearance_checks"]
    assert 0.0 < s["median"] <= s["max"]
    assert sum(run["safety_status"].values()) == run["timed_replans"]
    assert set(run["safety_status"]) <= {"clear", "repaired", "hold"}


def test_bench_replan_scaling_table_covers_the_grid(capsys):
    rc = main(
        [
            "bench",
            "replan",
            "--json",
            "--scaling",
            "--points",
            "20000",
            "--replans",
            "2",
            "--warmup",
            "0",
            "--actor-points",
            "300",
            "--resolution",
            "32x24",
            "--no-pin",
        ]
    )
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["benchmark"] == "replan_scaling" and out["replans_per_cell"] == 2
    rows = out["rows"]
    assert {(r["views_per_sphere"], r["n_steps"]) for r in rows} == {
        (v, n) for v in (8, 16, 32) for n in (4, 8)
    }
    for r in rows:
        assert r["points"] == 20000 and r["failed_replans"] == 0
        assert r["stages_median_ms"]["total"] > 0 and r["views_scored_mean"] > 0
    # more candidates per sphere and more steps: more views rendered
    by = {(r["views_per_sphere"], r["n_steps"]): r["views_scored_mean"] for r in rows}
    assert by[(32, 8)] > by[(8, 4)]


def test_bench_scene_has_the_requested_size_and_colours():
    bg = snow_yard(10_000, seed=1)
    assert len(bg) == 10_000
    lo, hi = bg.bounds()
    assert np.all(lo[:2] >= -30.5) and np.all(hi[:2] <= 30.5)
    reds = (bg.rgb[:, 0].astype(int) - bg.rgb[:, 2]) > 60  # brick
    whites = bg.rgb.min(axis=1) >= 220  # snow
    assert reds.mean() > 0.15 and whites.mean() > 0.4
    actor = white_actor(800, seed=1)
    assert len(actor) == 800 and actor.xyz[:, 2].max() <= 1.75


def test_bench_replan_rounds_pool_the_replans_and_report_the_spread(capsys):
    rc = main(
        [
            "bench",
            "replan",
            "--json",
            "--points",
            "20000",
            "--replans",
            "2",
            "--warmup",
            "0",
            "--rounds",
            "3",
            "--actor-points",
            "300",
            "--resolution",
            "32x24",
            "--no-pin",
        ]
    )
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["rounds"] == 3 and out["replans_per_round"] == 2
    assert "--rounds 3" in out["command"]
    (run,) = out["runs"]
    assert run["timed_replans"] == 6  # every round's replans pooled
    rounds = run["rounds"]
    assert rounds["count"] == 3 and len(rounds["loadavg_1m"]) == 3
    assert len(rounds["map_prepare_cpu_ms"]) == 3 and len(rounds["calibration_ms"]) == 3
    # the pooled median lies within the round medians, the spread is their range
    for stage in ("render_score", "qp", "total"):
        per_round = rounds["stage_medians_ms"][stage]
        assert len(per_round) == 3
        pooled = run["stages_ms"][stage]["median"]
        assert min(per_round) - 1e-3 <= pooled <= max(per_round) + 1e-3
        spread = 100.0 * (max(per_round) - min(per_round)) / pooled
        assert abs(rounds["stage_spread_pct"][stage] - spread) <= 0.1 + 1e-3 * spread
    # the preparation: the median over the rounds
    assert abs(run["map_prepare_cpu_ms"] - sorted(rounds["map_prepare_cpu_ms"])[1]) < 0.1
    assert set(run["goals_met"]) == {
        "dag_median_ms",
        "qp_median_ms",
        "yaw_median_ms",
        "predict_median_ms",
    }
    assert main(["bench", "replan", "--json", "--rounds", "0", "--no-pin"]) == 2


def test_pin_one_core_refuses_a_cpu_it_may_not_use():
    import os

    import pytest

    from darhp.bench.util import pin_one_core, steal_percent

    if not hasattr(os, "sched_setaffinity"):
        pytest.skip("no sched_setaffinity")
    before = os.sched_getaffinity(0)
    try:
        with pytest.raises(ValueError, match="not available"):
            pin_one_core(cpu=max(before) + 1000)
        assert pin_one_core(cpu=min(before)) == [min(before)]
    finally:
        os.sched_setaffinity(0, before)
    assert steal_percent([1, 0, 1, 6, 0, 0, 0, 2], [2, 0, 2, 10, 0, 0, 0, 4]) == 25.0
    assert steal_percent(None, [0] * 8) is None
