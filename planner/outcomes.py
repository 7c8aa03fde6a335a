"""What happened in a planner step, as types: triggers, safety outcomes, constraints.

Each is a ``str`` enum whose value is the stable identifier used in JSON (status, replay-plan
output) and counters; code and tests compare members, never message wording. The human
sentences (``StepResult.reason``, ``Infeasibility.detail``) are built from these plus the
numbers of the moment.
"""

from __future__ import annotations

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
