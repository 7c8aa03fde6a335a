"""Failsafe decisions while flying in OFFBOARD: pure functions of the current situation.

Positions are ENU map metres; times are monotonic seconds unless named ``*_input_s``
(the inputs' clock, see ``service.clock``).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..planner.outcomes import Note, Safety
from .state_machine import FlightState


@dataclass(frozen=True, slots=True)
class ChaseSituation:
    """What the supervisor knows each tick.

    Attributes
    ----------
    now_s : monotonic now.
    last_observation_s : monotonic receipt time of the latest actor observation (None: never).
    plan_valid_until_input_s : end of the current plan's trajectory in the input clock
        (None: no plan yet).
    now_input_s : now in the input clock.
    plan_made_input_s : when the plan being flown was made (its t0), input clock.
    plan_safety : its ``Plan.safety`` (``"hold"``: a braking hover, not a chase).
    plan_reason : its ``PlanReport.reason`` (for the status sentence).
    plan_notes : its ``PlanReport.notes`` (``planner.outcomes.Note``: a catch-up says so).
    failed_since_plan : planner steps that failed since that plan was made.
    last_error : the latest planner failure, if any.
    actor_distance_m : horizontal distance from the vehicle to the latest actor observation.
    """

    now_s: float
    last_observation_s: float | None
    plan_valid_until_input_s: float | None
    now_input_s: float
    plan_made_input_s: float | None = None
    plan_safety: str | None = None
    plan_reason: str = ""
    plan_notes: tuple[Note, ...] = ()
    failed_since_plan: int = 0
    last_error: str | None = None
    actor_distance_m: float | None = None


def chase_mode(s: ChaseSituation, target_lost_timeout_s: float) -> tuple[FlightState, str]:
    """Which OFFBOARD sub-state to fly, and why.

    - No observation for ``target_lost_timeout_s`` (or none ever) -> TARGET_LOST.
    - Otherwise, no plan or the last valid plan has run out -> NO_PLAN (hold).
    - Otherwise CHASING (a planner failure keeps the last valid plan until it runs out),
      and the reason says what the drone is really doing: hovering on the planner's hold
      plan, catching up, or flying an old plan while the planner keeps failing.
    """
    if s.last_observation_s is None:
        return FlightState.TARGET_LOST, "no actor observation received yet"
    silent_s = s.now_s - s.last_observation_s
    if silent_s > target_lost_timeout_s:
        return (
            FlightState.TARGET_LOST,
            f"no actor observation for {silent_s:.1f} s (> {target_lost_timeout_s:.1f} s)",
        )
    if s.plan_valid_until_input_s is None:
        return FlightState.NO_PLAN, "waiting for the first plan"
    if s.now_input_s > s.plan_valid_until_input_s:
        late = s.now_input_s - s.plan_valid_until_input_s
        return FlightState.NO_PLAN, f"last valid plan ran out {late:.1f} s ago"
    return FlightState.CHASING, _chasing_reason(s)


class ChaseActivity(enum.Enum):
    """What the drone really does while the state is CHASING (the status says it)."""

    FOLLOWING = "following the plan"
    FOLLOWING_OLD_PLAN = "following an old plan"  # the planner kept failing since it was made
    CATCHING_UP = "catching up"  # far from every reachable view, flying a clear path back
    HOVERING = "hovering"  # the planner's braking hold plan: no safe way on


def chase_activity(s: ChaseSituation) -> ChaseActivity:
    """Which ``ChaseActivity`` the plan being flown amounts to."""
    if s.plan_safety == Safety.HOLD:
        return ChaseActivity.HOVERING
    if Note.CATCH_UP in s.plan_notes or Note.EVERY_EDGE in s.plan_notes:
        return ChaseActivity.CATCHING_UP
    if s.failed_since_plan > 0:
        return ChaseActivity.FOLLOWING_OLD_PLAN
    return ChaseActivity.FOLLOWING


def _chasing_reason(s: ChaseSituation) -> str:
    act = chase_activity(s)
    away = "" if s.actor_distance_m is None else f"; actor {s.actor_distance_m:.1f} m away"
    failing = ""
    if s.failed_since_plan > 0:
        failing = f"; the planner failed {s.failed_since_plan} times since" + (
            f" ({s.last_error})" if s.last_error else ""
        )
    if act is ChaseActivity.HOVERING:
        return f"hovering: the planner has no safe way on, braking plan ({s.plan_reason}){failing}{away}"
    if act is ChaseActivity.CATCHING_UP:
        return f"catching up: far from every reachable view{failing}{away}"
    if act is ChaseActivity.FOLLOWING_OLD_PLAN:
        age = (
            ""
            if s.plan_made_input_s is None
            else f" made {s.now_input_s - s.plan_made_input_s:.1f} s ago"
        )
        return f"following an old plan{age}{failing}{away}"
    return f"following the plan{away}"


def hold_point(
    p_vehicle_enu_m: np.ndarray, p_actor_enu_m: np.ndarray | None, hold_distance_m: float
) -> np.ndarray:
    """Where to hold while the target is lost: here, or pushed out to ``hold_distance_m``.

    The vehicle keeps its altitude; if it is horizontally closer than ``hold_distance_m``
    to the actor's last known position, it moves straight away from it (along +x of the
    map if exactly above it) until the horizontal distance is ``hold_distance_m``.

    Parameters
    ----------
    p_vehicle_enu_m : (3,) vehicle position.
    p_actor_enu_m : (3,) last known actor position, or None.
    hold_distance_m : minimum horizontal distance to keep.

    Returns
    -------
    (3,) hold position, ENU metres.
    """
    p = np.asarray(p_vehicle_enu_m, dtype=np.float64).reshape(3).copy()
    if p_actor_enu_m is None:
        return p
    a = np.asarray(p_actor_enu_m, dtype=np.float64).reshape(3)
    d = p[:2] - a[:2]
    r = float(np.hypot(d[0], d[1]))
    if r >= hold_distance_m:
        return p
    direction = d / r if r > 1e-6 else np.array([1.0, 0.0])
    p[:2] = a[:2] + direction * hold_distance_m
    return p


def clear_hold_point(
    here_enu_m: np.ndarray, target_enu_m: np.ndarray, field: Any, clearance_m: float
) -> tuple[np.ndarray, bool]:
    """``target_enu_m`` if the straight move there from ``here_enu_m`` keeps ``clearance_m``
    from the map (``planner.clearance.pairs_clear``; a start already inside the margin may
    leave it), else ``here_enu_m``; and whether the target was kept. No field (no map, or
    clearance 0): the target as is."""
    here = np.asarray(here_enu_m, dtype=np.float64).reshape(3)
    target = np.asarray(target_enu_m, dtype=np.float64).reshape(3)
    if field is None or clearance_m <= 0 or np.allclose(here, target):
        return target, True
    from ..planner.clearance import segments_clear

    ok = bool(
        segments_clear(field, here[None, :], target[None, :], clearance_m, skip_blocked_start=True)[
            0, 0
        ]
    )
    return (target, True) if ok else (here.copy(), False)


def yaw_towards(
    p_from_enu_m: np.ndarray, p_to_enu_m: np.ndarray | None, fallback_yaw_rad: float
) -> float:
    """ENU heading (rad) from one point to another, or ``fallback_yaw_rad`` when too close or unknown."""
    if p_to_enu_m is None:
        return fallback_yaw_rad
    d = (
        np.asarray(p_to_enu_m, dtype=np.float64)[:2]
        - np.asarray(p_from_enu_m, dtype=np.float64)[:2]
    )
    if float(np.hypot(d[0], d[1])) < 0.3:
        return fallback_yaw_rad
    return math.atan2(float(d[1]), float(d[0]))
