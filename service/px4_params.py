"""PX4 parameters that decide what happens when the companion computer stops commanding.

Read at start-up (``FlightService._check_px4_params``) and checked by ``check_failsafe_params``.
On offboard loss (no setpoint for ``COM_OF_LOSS_T``) PX4 takes ``COM_OBL_RC_ACT``. Its default,
0 (Position), needs someone on the sticks: on a real PX4 SITL without RC (``COM_RC_IN_MODE``
1, no joystick) PX4 logged "Matching flight task was not able to run, Nav state: 2" and the
vehicle sank slowly in POSCTL. A companion-computer setup should choose Hold (5) or Land (4);
``deploy/README.md`` lists the recommended values.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["FLOAT_PARAMS", "INT_PARAMS", "ParamFinding", "check_failsafe_params"]

INT_PARAMS = ("COM_OBL_RC_ACT", "COM_RC_IN_MODE", "NAV_DLL_ACT", "NAV_RCL_ACT")
FLOAT_PARAMS = ("COM_OF_LOSS_T",)

OBL_ACTIONS = {
    0: "Position",
    1: "Altitude",
    2: "Manual",
    3: "Return",
    4: "Land",
    5: "Hold",
    6: "Terminate",
    7: "Disarm",
}
STICK_ACTIONS = (0, 1, 2)  # need stick input to fly
RC_IN_MODES = {
    0: "RC only",
    1: "MAVLink joystick only",
    2: "RC and joystick with fallback",
    3: "RC or joystick, first kept",
    4: "no stick input",
}
DLL_ACTIONS = {0: "disabled", 1: "Hold", 2: "Return", 3: "Land", 5: "Terminate", 6: "Disarm"}
MAX_LOSS_T_S = 2.0  # a longer offboard-loss timeout leaves a stale setpoint flown for longer


@dataclass(frozen=True, slots=True)
class ParamFinding:
    """One finding on the vehicle's failsafe parameters: ``severity`` "info", "warning" or "error"."""

    severity: str
    param: str
    text: str


def check_failsafe_params(params: dict[str, float]) -> list[ParamFinding]:
    """Findings for the parameters in ``params`` (name -> value; missing ones are skipped)."""
    out: list[ParamFinding] = []
    obl = params.get("COM_OBL_RC_ACT")
    rc_in = params.get("COM_RC_IN_MODE")
    if obl is not None and int(obl) in STICK_ACTIONS:
        action = OBL_ACTIONS[int(obl)]
        sticks = (
            RC_IN_MODES.get(int(rc_in), f"mode {int(rc_in)}") if rc_in is not None else "unknown"
        )
        no_sticks = rc_in is not None and int(rc_in) == 4
        out.append(
            ParamFinding(
                "error" if no_sticks else "warning",
                "COM_OBL_RC_ACT",
                f"COM_OBL_RC_ACT = {int(obl)} ({action}): when the service stops sending setpoints PX4 "
                f"switches to {action} mode, which needs a pilot on the sticks (stick input: {sticks}); "
                "without one the vehicle drifts and sinks (seen on PX4 SITL: 'Matching flight task was not "
                "able to run'). Set COM_OBL_RC_ACT = 5 (Hold) or 4 (Land)"
                + ("; COM_RC_IN_MODE = 4 disables stick input entirely" if no_sticks else ""),
            )
        )
    elif obl is not None and int(obl) in (6, 7):
        out.append(
            ParamFinding(
                "warning",
                "COM_OBL_RC_ACT",
                f"COM_OBL_RC_ACT = {int(obl)} ({OBL_ACTIONS[int(obl)]}): an offboard loss "
                "drops the vehicle out of the sky; use 5 (Hold) or 4 (Land)",
            )
        )
    loss_t = params.get("COM_OF_LOSS_T")
    if loss_t is not None and loss_t > MAX_LOSS_T_S:
        out.append(
            ParamFinding(
                "warning",
                "COM_OF_LOSS_T",
                f"COM_OF_LOSS_T = {loss_t:g} s: PX4 keeps flying the last setpoint that long "
                f"after the service stops; {MAX_LOSS_T_S:g} s or less is recommended",
            )
        )
    dll = params.get("NAV_DLL_ACT")
    if dll is not None and int(dll) == 0:
        out.append(
            ParamFinding(
                "info",
                "NAV_DLL_ACT",
                "NAV_DLL_ACT = 0: losing the ground station link triggers nothing (PX4 counts "
                "only GCS heartbeats, not this service's); with a GCS in the loop set it to "
                "1 (Hold) or 3 (Land)",
            )
        )
    return out
