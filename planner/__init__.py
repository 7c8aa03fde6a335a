"""DA-RHP planning core: pure numerics, no I/O, no clock, no global RNG.

World frame is ROS ENU (x east, y north, z up), metres, radians. The public types are
re-exported here, so ``from darhp.planner import RecedingHorizonPlanner`` is the whole
story::

    planner = RecedingHorizonPlanner(PlannerConfig())
    planner.set_map(background_cloud)          # RgbCloud, ENU map frame
    planner.set_actor_cloud(actor_cloud)       # RgbCloud, actor body frame
    result = planner.step(history, now_s, vehicle)   # StampedPose history, VehicleState
    setpoint = result.plan.sample(now_s)       # position, velocity, acceleration, yaw

Names load on first use (PEP 562), so importing one submodule stays cheap.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

# public name -> submodule that defines it
_EXPORTS = {
    "RecedingHorizonPlanner": "rhp",
    "Plan": "rhp",
    "PlanReport": "rhp",
    "StepResult": "rhp",
    "Setpoint": "rhp",
    "Infeasibility": "rhp",
    "PreparedMap": "rhp",
    "prepare_map": "rhp",
    "PlannerConfig": "config",
    "ConfigError": "config",
    "RgbCloud": "cloud",
    "Pose": "geometry",
    "StampedPose": "geometry",
    "VehicleState": "geometry",
    "MapFrame": "frames",
    "enu_to_ned": "frames",
    "PlannerError": "errors",
    "Constraint": "outcomes",
    "Note": "outcomes",
    "ReasonPiece": "outcomes",
    "Safety": "outcomes",
    "Trigger": "outcomes",
    "InputError": "errors",
}
__all__ = [
    "ConfigError",
    "Constraint",
    "InputError",
    "Infeasibility",
    "MapFrame",
    "Note",
    "Plan",
    "PlanReport",
    "PlannerConfig",
    "PlannerError",
    "Pose",
    "PreparedMap",
    "ReasonPiece",
    "RecedingHorizonPlanner",
    "RgbCloud",
    "Safety",
    "Setpoint",
    "StampedPose",
    "StepResult",
    "Trigger",
    "VehicleState",
    "enu_to_ned",
    "prepare_map",
]

if TYPE_CHECKING:
    from .cloud import RgbCloud
    from .config import ConfigError, PlannerConfig
    from .errors import InputError, PlannerError
    from .frames import MapFrame, enu_to_ned
    from .geometry import Pose, StampedPose, VehicleState
    from .outcomes import Constraint, Note, ReasonPiece, Safety, Trigger
    from .rhp import (
        Infeasibility,
        Plan,
        PlanReport,
        PreparedMap,
        RecedingHorizonPlanner,
        Setpoint,
        StepResult,
        prepare_map,
    )


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
