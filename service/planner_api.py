"""What the service needs from a planner: the seam between the flight service and DA-RHP.

``RecedingHorizonPlanner`` satisfies ``ServicePlanner``; a test or an alternative planner
does too by providing these members (``typing.Protocol``: no inheritance needed). The
service calls every method from its planner thread only, except ``prepare_map``, which runs
in the map worker thread and touches no planner state.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:  # annotations only: importing the service must not load the planner's kernels
    from ..planner.clearance import ClearanceField
    from ..planner.cloud import RgbCloud
    from ..planner.geometry import StampedPose, VehicleState
    from ..planner.rhp import Plan, PreparedMap, StepResult


class ServicePlanner(Protocol):
    """The planner the service flies (``RecedingHorizonPlanner``)."""

    @property
    def plan(self) -> Plan | None:
        """The plan being flown, or None."""
        ...

    @property
    def clearance_field(self) -> ClearanceField | None:
        """The current map's clearance field (None without a map or with clearance 0)."""
        ...

    @property
    def clearance_m(self) -> float:
        """The clearance kept from ``clearance_field`` [m]."""
        ...

    @property
    def counters(self) -> Mapping[str, int]:
        """Event counts since start (replans, fallbacks, ...), for the status."""
        ...

    def step(
        self, history: Sequence[StampedPose], now_s: float, vehicle: VehicleState
    ) -> StepResult:
        """Replan if a trigger says so; return what happened."""
        ...

    def prepare_map(self, cloud: RgbCloud) -> PreparedMap:
        """Make a map ready for ``set_prepared_map`` (slow; the service calls it in a worker)."""
        ...

    def set_prepared_map(self, prepared: PreparedMap) -> None:
        """Use a prepared map from the next replan."""
        ...

    def set_actor_cloud(self, cloud: RgbCloud) -> None:
        """Use a new appearance model of the actor (body frame)."""
        ...
