"""Outcomes are str enums: they compare as members, print and serialise as their values."""

from __future__ import annotations

import json

from darhp.planner.outcomes import Constraint, Safety, Trigger


def test_outcomes_print_and_serialise_as_their_stable_values():
    assert str(Safety.HOLD) == "hold" and f"{Constraint.R_MAX}" == "r_max"
    assert f"{Trigger.PLAN_AGE:>10}" == "  plan_age"
    assert json.dumps({Constraint.QP: 1, "s": Safety.CLEAR}) == '{"qp": 1, "s": "clear"}'
    assert Safety("repaired") is Safety.REPAIRED  # read back from JSON


def test_values_are_unique_identifiers():
    for enum in (Trigger, Safety, Constraint):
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
