"""Offline planning over an input stream with the simulated PX4 flying the plans.

``service.offline.plan_over_events`` takes any ``VehicleModel``; ``SimVehicleFollower`` is one
driven by ``sim.vehicle.SimVehicle`` in lockstep (through ``sim.eval.mission.LockstepVehicle``,
ENU <-> NED by ``planner.frames.MapFrame``): it starts armed and hovering in OFFBOARD at the
start state, and between two planner steps it streams the current plan's setpoints at
``setpoint_rate_hz`` while the dynamics integrate; ``state_at(now)`` returns the vehicle's
true state at ``now``. Vehicle time is ``now - t_first_step`` on the stamps' clock, so the
same stream gives the same flight and the same plans (no clock, no randomness beyond the
vehicle's seeded estimator bias and wind).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ...comms.bag import InputEvent
from ...comms.config import CommsConfig
from ...comms.inputs import POSE
from ...planner.config import PlannerConfig
from ...planner.geometry import StampedPose, VehicleState
from ...planner.rhp import Plan, Setpoint
from ...service.offline import OfflineRun, plan_over_events, start_state
from .mission import LockstepVehicle, MissionError

SETTLE_S = 0.5  # setpoint stream before OFFBOARD, as PX4 wants (> 2 Hz for a while)


class SimVehicleFollower:
    """A ``service.offline.VehicleModel`` flown by the simulated PX4.

    Parameters
    ----------
    start : where the vehicle hovers (ENU) before the first plan; home is the ground below.
    setpoint_rate_hz : offboard setpoint rate between planner steps.
    vehicle_kwargs : passed to ``sim.vehicle.px4.SimVehicle`` (e.g. ``config=``).

    Raises
    ------
    MissionError
        OFFBOARD refused at the start.
    """

    def __init__(
        self, start: VehicleState, *, setpoint_rate_hz: float = 50.0, **vehicle_kwargs: Any
    ) -> None:
        from ..vehicle.px4 import MainMode

        if not setpoint_rate_hz > 0:
            raise ValueError(f"setpoint_rate_hz must be > 0, got {setpoint_rate_hz}")
        self.period_s = 1.0 / setpoint_rate_hz
        p = np.asarray(start.p_enu_m, dtype=np.float64)
        self.lv = LockstepVehicle(np.array([p[0], p[1], 0.0]), **vehicle_kwargs)
        f = self.lv.frame
        self.lv.vehicle.start_hovering(f.point_to_ned(p), f.yaw_to_ned(float(start.yaw_rad)))
        self._hold = LockstepVehicle.hold_setpoint(p, float(start.yaw_rad))
        n = int(round(SETTLE_S / self.period_s))
        for _ in range(n):
            self.lv.send_setpoint(self._hold)
            self.lv.step(self.period_s)
        out = self.lv.vehicle.request_mode(MainMode.OFFBOARD)
        if not out.ok:
            raise MissionError(f"OFFBOARD refused: {out.result.name} {out.text or ''}")
        self._v0_s = self.lv.time_s
        self._v_s = self._v0_s  # requested vehicle time (SimVehicle.time_s moves in physics steps)
        self._t0_s: float | None = None  # stamp time of vehicle time _v0_s (the first call)
        self.track_error_m: list[float] = []  # |vehicle - plan| at each state_at with a plan

    def _setpoint(self, t_s: float, plan: Plan | None) -> Setpoint:
        return self._hold if plan is None else plan.sample(t_s)

    def state_at(self, now_s: float, plan: Plan | None) -> VehicleState:
        if self._t0_s is None:
            self._t0_s = float(now_s)
        target_v = self._v0_s + (float(now_s) - self._t0_s)
        lv = self.lv
        while self._v_s < target_v - 1e-9:
            t_stamp = self._t0_s + (self._v_s - self._v0_s)
            lv.send_setpoint(self._setpoint(t_stamp, plan))
            dt = min(self.period_s, target_v - self._v_s)
            lv.step(dt)
            self._v_s += dt
        st, _ = lv.state_enu()
        if plan is not None:
            self.track_error_m.append(
                float(np.linalg.norm(st.p_enu_m - plan.sample(now_s).p_enu_m))
            )
        return st


def plan_with_sim_vehicle(
    events: Sequence[InputEvent],
    planner_cfg: PlannerConfig,
    *,
    comms_cfg: CommsConfig | None = None,
    rate_hz: float = 5.0,
    setpoint_rate_hz: float = 50.0,
    timer: Callable[[], float] | None = None,
    **vehicle_kwargs: Any,
) -> tuple[OfflineRun, SimVehicleFollower]:
    """``plan_over_events`` with a ``SimVehicleFollower`` starting at
    ``service.offline.start_state`` of the first pose. Returns the run and the vehicle."""
    first = next((e.value for e in sorted(events, key=InputEvent.sort_key) if e.kind == POSE), None)
    if not isinstance(first, StampedPose):
        raise ValueError("the stream has no actor pose")
    vehicle = SimVehicleFollower(
        start_state(first, planner_cfg), setpoint_rate_hz=setpoint_rate_hz, **vehicle_kwargs
    )
    run = plan_over_events(
        events, planner_cfg, comms_cfg=comms_cfg, rate_hz=rate_hz, vehicle=vehicle, timer=timer
    )
    return run, vehicle
