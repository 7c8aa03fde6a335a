"""``darhp bench qp`` runs and its answers agree with the reference (no timing asserted)."""

from __future__ import annotations

import json

import pytest

from darhp.cli import main


def test_bench_qp_solvers_agree_with_the_reference(capsys):
    for peer in ("osqp", "piqp", "daqp", "quadprog", "clarabel"):  # the 'bench' extra
        pytest.importorskip(peer)
    rc = main(
        [
            "bench",
            "qp",
            "--json",
            "--points",
            "5000",
            "--replans",
            "6",
            "--corners",
            "2",
            "--repeats",
            "1",
            "--no-pin",
        ]
    )
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    cats = out["categories"]
    assert set(cats) == {"free", "limits", "halfspaces"}
    assert sum(c["problems"] for c in cats.values()) >= 6  # every replan smooths at least once
    assert cats["halfspaces"]["problems"] >= 1  # the corner turns need a repair re-solve
    for name, cat in cats.items():
        if not cat["problems"]:
            continue
        methods = cat["methods"]
        for m in ("planner", "proxsuite_per_call", "daqp", "piqp"):
            r = methods[m]
            assert r["failed"] == 0 and r["time_us"]["median"] > 0
            # ProxSuite / the planner solve to 1e-7 on problems of condition ~1e8: 1e-5 on coefficients
            assert r["max_abs_dx"] < 1e-4, (name, m, r)
            assert r["max_rel_dobjective"] < 1e-6, (name, m, r)
        if name == "free":  # the closed form is exact: no iterations, at the reference to rounding
            assert methods["planner"]["iterations"]["max"] == 0
            assert methods["planner"]["max_abs_dx"] < 1e-8
    assert out["table"]["rows"] and len(out["table"]["columns"]) == len(out["table"]["rows"][0])
