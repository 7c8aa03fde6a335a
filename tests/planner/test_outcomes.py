"""Outcomes are str enums: they compare as members, print and serialise as their values."""

from __future__ import annotations

import json

from darhp.planner.outcomes import Constraint, Note, ReasonPiece, Safety, Trigger, reason_text


def test_outcomes_print_and_serialise_as_their_stable_values():
    assert str(Safety.HOLD) == "hold" and f"{Constraint.R_MAX}" == "r_max"
    assert f"{Trigger.PLAN_AGE:>10}" == "  plan_age"
    assert json.dumps({Constraint.QP: 1, "s": Safety.CLEAR}) == '{"qp": 1, "s": "clear"}'
    assert Safety("repaired") is Safety.REPAIRED  # read back from JSON


def test_values_are_unique_identifiers():
    for enum in (Trigger, Note, Safety, Constraint):
        values = [m.value for m in enum]
        assert len(set(values)) == len(values)
        assert all(v.isidentifier() and v == v.lower() for v in values)


def test_a_forced_replan_says_so():
    import numpy as np

    from darhp.planner import Pose, RecedingHorizonPlanner, StampedPose, VehicleState
    from darhp.planner.config import PlannerConfig

    rhp = RecedingHorizonPlanner(PlannerConfig())
    hist = [
        StampedPose(0.1 * k, Pose.from_xyz_yaw(np.array([0.1 * k, 0.0, 0.0]), 0.0))
        for k in range(5)
    ]
    start = VehicleState(np.array([-5.0, 0.0, 3.0]), np.zeros(3), np.zeros(3), 0.0)
    res = rhp.replan(hist, 0.4, start)
    assert res.replanned and res.triggers == (Trigger.FORCED,)
    again = rhp.step(hist, 0.4, start)  # nothing new: no trigger, no replan
    assert not again.replanned and again.triggers == ()


def test_the_reason_is_built_from_the_report_pieces():
    import numpy as np

    from darhp.planner import Pose, RecedingHorizonPlanner, StampedPose, VehicleState
    from darhp.planner.config import PlannerConfig

    hist = [
        StampedPose(0.1 * k, Pose.from_xyz_yaw(np.array([0.1 * k, 0.0, 0.0]), 0.0))
        for k in range(5)
    ]
    start = VehicleState(np.array([-5.0, 0.0, 3.0]), np.zeros(3), np.zeros(3), 0.0)
    res = RecedingHorizonPlanner(PlannerConfig()).step(hist, 0.4, start)
    assert res.plan is not None
    report = res.plan.report
    # no plan and no map: one trigger, one note, each with its own sentence
    assert [p.kind for p in report.pieces] == [Trigger.NO_PLAN, Note.NO_MAP]
    assert report.triggers == res.triggers == (Trigger.NO_PLAN,)
    assert report.notes == res.notes == (Note.NO_MAP,)
    assert res.reason == report.reason == reason_text(report.pieces)
    assert reason_text((ReasonPiece(Trigger.FORCED, "a"), ReasonPiece(Note.HOLD, "b"))) == "a; b"
