"""What happened in a planner step, as types: triggers, notes, safety outcomes, constraints.

Each is a ``str`` enum whose value is the stable identifier used in JSON (status, replay-plan
output) and counters; code and tests compare members, never message wording. The human
sentences (``PlanReport.reason``, ``StepResult.reason``, ``Infeasibility.detail``) are built
from these plus the numbers of the moment: a reason is the ``ReasonPiece`` texts of its
triggers and notes, in order.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum


class _Outcome(str, Enum):
    """A ``str`` enum that prints as its value (``f"{x}"`` gives ``"clear"``, not the name)."""

    def __str__(self) -> str:
        return str(self.value)

    def __format__(self, spec: str) -> str:
        return format(str(self.value), spec)


class Trigger(_Outcome):
    """Why a step replanned (``StepResult.triggers``)."""

    NO_PLAN = "no_plan"  # no plan yet (start-up, or the last step found no safe plan)
    NEW_MAP = "new_map"
    MAP_CLEARED = "map_cleared"
    NEW_ACTOR_CLOUD = "new_actor_cloud"
    ACCUMULATED_ERROR = "accumulated_error"  # prediction error above replan_error_threshold_m
    PLAN_AGE = "plan_age"  # more than max_plan_age_fraction of the horizon used
    TIME_BACKWARDS = "time_backwards"  # now is before the plan's start
    FORCED = "forced"  # ``RecedingHorizonPlanner.replan`` (benchmarks, operator request)


class Note(_Outcome):
    """What happened on the way to a plan, beside its triggers (``PlanReport.notes``)."""

    STALE_OBSERVATIONS = "stale_observations"  # actor held at its last observed position
    PREDICTION_CLEANED = "prediction_cleaned"  # outliers, duplicates dropped; late ones sorted
    NO_MAP = "no_map"  # lambda 0: chasing without detectability
    NO_ACTOR_CLOUD = "no_actor_cloud"  # lambda 0: chasing without detectability
    PLAIN_CHASE = "plain_chase"  # lambda_detect = 0 in the config
    CLEARANCE_BLOCKED = "clearance_blocked"  # candidates or steps removed for the clearance
    R_MAX_RELAXED = "r_max_relaxed"  # no path within r_max; searched with the relaxed one
    EVERY_EDGE = "every_edge"  # out of reach even relaxed; searched with every edge allowed
    CATCH_UP = "catch_up"  # far from every view: a clear corridor towards the nearest one
    QP_LIMITS_RELAXED = "qp_limits_relaxed"  # the smoothing QP solved with relaxed limits
    TRAJECTORY_REPAIRED = "trajectory_repaired"  # re-solved with separating half-spaces
    HOLD = "hold"  # no safe path: a braking hold at the root
    LINE_OF_SIGHT_BLOCKED = "line_of_sight_blocked"  # the map hides the actor from a viewpoint


@dataclass(frozen=True, slots=True)
class ReasonPiece:
    """One piece of a reason: what (a ``Trigger`` or a ``Note``) and its sentence with numbers."""

    kind: Trigger | Note
    text: str


def reason_text(pieces: tuple[ReasonPiece, ...]) -> str:
    """The human-readable reason: the pieces' sentences in order, joined by ``"; "``."""
    return "; ".join(p.text for p in pieces)


class Safety(_Outcome):
    """How a plan's trajectory stands against the map (``Plan.safety``)."""

    UNCHECKED = "unchecked"  # no map, or clearance_m = 0
    CLEAR = "clear"  # the smoothed spline kept the clearance
    REPAIRED = "repaired"  # it did after re-solves with separating half-spaces
    HOLD = "hold"  # a braking hover at the root (no path could be made safe), checked too


class Constraint(_Outcome):
    """What stopped a replan from giving the plan it searched for (``Infeasibility.constraint``)."""

    ALTITUDE = "altitude"  # a step has no candidate above the altitude floor
    CLEARANCE_VIEWPOINTS = (
        "clearance_viewpoints"  # every candidate of a step is too close to the map
    )
    CLEARANCE_STEPS = (
        "clearance_steps"  # candidates clear and in reach, but every straight step is not
    )
    R_MAX = "r_max"  # no clear candidate within reach
    QP = "qp"  # the smoothing QP failed
    TRAJECTORY_CLEARANCE = "trajectory_clearance"  # the smoothed curve could not be repaired
