"""Failsafe decisions: target lost, no plan, hold point and yaw towards the last position."""

from __future__ import annotations

import math

import numpy as np
import pytest

from darhp.planner.outcomes import Note
from darhp.service.failsafe import (
    ChaseActivity,
    ChaseSituation,
    chase_activity,
    chase_mode,
    hold_point,
    yaw_towards,
)
from darhp.service.state_machine import FlightState as S


def _sit(
    last_obs: float | None, valid_until: float | None, now: float = 100.0, now_in: float = 50.0
) -> ChaseSituation:
    return ChaseSituation(
        now_s=now,
        last_observation_s=last_obs,
        plan_valid_until_input_s=valid_until,
        now_input_s=now_in,
    )


def test_chasing_with_fresh_observation_and_valid_plan() -> None:
    assert chase_mode(_sit(99.5, 52.0), 1.5)[0] is S.CHASING


def test_target_lost_after_timeout_even_with_a_plan() -> None:
    mode, why = chase_mode(_sit(98.0, 52.0), 1.5)
    assert mode is S.TARGET_LOST
    assert "2.0 s" in why
    assert chase_mode(_sit(None, 52.0), 1.5)[0] is S.TARGET_LOST


def test_planner_failure_keeps_last_plan_while_it_lasts_then_holds() -> None:
    # plan valid until input time 51: at 50.9 still chasing, at 51.1 hold
    assert chase_mode(_sit(99.9, 51.0, now_in=50.9), 1.5)[0] is S.CHASING
    mode, why = chase_mode(_sit(99.9, 51.0, now_in=51.1), 1.5)
    assert mode is S.NO_PLAN
    assert "ran out" in why
    assert chase_mode(_sit(99.9, None), 1.5)[0] is S.NO_PLAN


def test_the_chase_reason_tells_what_the_drone_really_does() -> None:
    # issue 12: the status said "chasing: following the plan" while the drone hovered
    base = dict(
        now_s=100.0,
        last_observation_s=99.9,
        plan_valid_until_input_s=52.0,
        now_input_s=50.0,
        plan_made_input_s=48.0,
        actor_distance_m=23.8,
    )
    cases = {
        ChaseActivity.HOVERING: ChaseSituation(
            **base, plan_safety="hold", plan_reason="no safe viewpoint"
        ),
        ChaseActivity.CATCHING_UP: ChaseSituation(
            **base, plan_safety="clear", plan_notes=(Note.CATCH_UP,)
        ),
        ChaseActivity.FOLLOWING_OLD_PLAN: ChaseSituation(
            **base,
            plan_safety="clear",
            failed_since_plan=7,
            last_error="r_max: 23.6 m from a reachable view",
        ),
        ChaseActivity.FOLLOWING: ChaseSituation(**base, plan_safety="clear"),
    }
    reasons = set()
    for activity, sit in cases.items():
        mode, why = chase_mode(sit, 1.5)
        assert mode is S.CHASING and chase_activity(sit) is activity
        assert why.startswith(activity.value) and "23.8 m" in why
        reasons.add(why)
    assert len(reasons) == 4


def test_hold_point_pushes_out_to_the_hold_distance() -> None:
    actor = np.array([2.0, 3.0, 0.0])
    p = hold_point(np.array([4.0, 3.0, 4.0]), actor, 5.0)  # 2 m east of the actor
    np.testing.assert_allclose(p, [7.0, 3.0, 4.0])
    far = np.array([10.0, 3.0, 4.0])
    np.testing.assert_array_equal(hold_point(far, actor, 5.0), far)
    above = hold_point(np.array([2.0, 3.0, 6.0]), actor, 5.0)
    assert math.hypot(above[0] - 2.0, above[1] - 3.0) == pytest.approx(5.0)
    assert above[2] == 6.0
    np.testing.assert_array_equal(hold_point(far, None, 5.0), far)


def test_yaw_towards() -> None:
    assert yaw_towards(np.zeros(3), np.array([0.0, 2.0, 5.0]), 0.3) == pytest.approx(math.pi / 2)
    assert yaw_towards(np.zeros(3), np.array([-1.0, 0.0, 0.0]), 0.3) == pytest.approx(math.pi)
    assert yaw_towards(np.zeros(3), np.array([0.1, 0.0, 0.0]), 0.3) == 0.3  # too close: keep yaw
    assert yaw_towards(np.zeros(3), None, -1.0) == -1.0


def test_the_target_lost_back_off_does_not_cross_the_map() -> None:
    from darhp.planner.clearance import build_clearance_field
    from darhp.service.failsafe import clear_hold_point

    # a wall 2 m east of the vehicle; backing off east (away from the actor) would cross it
    yy, zz = np.meshgrid(np.arange(-5, 5, 0.1), np.arange(0, 6, 0.1))
    wall = np.column_stack([np.full(yy.size, 2.0), yy.ravel(), zz.ravel()])
    field = build_clearance_field(wall)
    here = np.array([0.0, 0.0, 3.0])
    target = np.array([4.0, 0.0, 3.0])
    p, kept = clear_hold_point(here, target, field, 1.0)
    assert not kept and np.array_equal(p, here)
    p, kept = clear_hold_point(here, np.array([-3.0, 0.0, 3.0]), field, 1.0)  # away from the wall
    assert kept and np.array_equal(p, [-3.0, 0.0, 3.0])
    p, kept = clear_hold_point(here, target, None, 1.0)  # no map: nothing to check
    assert kept and np.array_equal(p, target)
