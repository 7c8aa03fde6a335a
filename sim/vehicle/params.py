"""PX4-style parameters of the simulated vehicle.

Only the parameters the simulator actually reads are present, with PX4's names,
defaults and types (from PX4-Autopilot's ``*_params.yaml`` files, see sim/README.md).
Integers travel over MAVLink bytewise inside PARAM_VALUE's float field, as PX4 does
(``MAV_PARAM_TYPE_INT32``); :func:`encode_param_value` / :func:`decode_param_value`
do that packing.
"""

from __future__ import annotations

import math
import struct
import threading
from collections.abc import Iterator
from dataclasses import dataclass

from .errors import ParamError

# MAVLink MAV_PARAM_TYPE values used here.
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9


@dataclass(frozen=True, slots=True)
class ParamSpec:
    """One parameter: its PX4 name, default, whether it is an integer, and what it means."""

    name: str
    default: float
    is_int: bool
    doc: str


# name, default, is_int, meaning. Angles in degrees and rates in deg/s, as in PX4.
_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("COM_OF_LOSS_T", 1.0, False, "offboard loss timeout [s]"),
    ParamSpec(
        "COM_OBL_RC_ACT",
        0,
        True,
        "offboard loss action: 0 Position, 1 Altitude, 2 Manual, 3 Return, 4 Land, 5 Hold, 6 Terminate, 7 Disarm",
    ),
    ParamSpec(
        "COM_RC_IN_MODE",
        1,
        True,
        "stick input: 0 RC, 1 MAVLink joystick (SITL default), 2 RC+joystick fallback, 3 first kept, 4 none",
    ),
    ParamSpec(
        "NAV_DLL_ACT",
        0,
        True,
        "GCS data-link loss action: 0 disabled, 1 Hold, 2 Return, 3 Land, 5 Terminate, 6 Disarm",
    ),
    ParamSpec(
        "NAV_RCL_ACT", 2, True, "RC loss action: 1 Hold, 2 Return, 3 Land, 5 Terminate, 6 Disarm"
    ),
    ParamSpec("COM_DISARM_LAND", 2.0, False, "auto-disarm after landing [s] (<= 0 disables)"),
    ParamSpec(
        "COM_DISARM_PRFLT", 10.0, False, "auto-disarm if armed but no takeoff [s] (<= 0 disables)"
    ),
    ParamSpec("MIS_TAKEOFF_ALT", 2.5, False, "default takeoff altitude above home [m]"),
    ParamSpec("MPC_XY_P", 0.95, False, "horizontal position gain [1/s]"),
    ParamSpec("MPC_Z_P", 1.0, False, "vertical position gain [1/s]"),
    ParamSpec("MPC_XY_VEL_P_ACC", 1.8, False, "horizontal velocity P [1/s]"),
    ParamSpec("MPC_XY_VEL_I_ACC", 0.4, False, "horizontal velocity I [1/s^2]"),
    ParamSpec("MPC_XY_VEL_D_ACC", 0.2, False, "horizontal velocity D [-]"),
    ParamSpec("MPC_Z_VEL_P_ACC", 4.0, False, "vertical velocity P [1/s]"),
    ParamSpec("MPC_Z_VEL_I_ACC", 2.0, False, "vertical velocity I [1/s^2]"),
    ParamSpec("MPC_Z_VEL_D_ACC", 0.0, False, "vertical velocity D [-]"),
    ParamSpec("MPC_XY_VEL_MAX", 12.0, False, "max horizontal velocity [m/s]"),
    ParamSpec("MPC_XY_CRUISE", 5.0, False, "horizontal cruise speed in auto modes (RTL) [m/s]"),
    ParamSpec("MPC_Z_VEL_MAX_UP", 3.0, False, "max climb rate [m/s]"),
    ParamSpec("MPC_Z_VEL_MAX_DN", 1.5, False, "max descent rate [m/s]"),
    ParamSpec("MPC_TKO_SPEED", 1.5, False, "takeoff climb rate [m/s]"),
    ParamSpec("MPC_LAND_SPEED", 0.7, False, "landing descent rate near the ground [m/s]"),
    ParamSpec(
        "MPC_LAND_ALT1", 10.0, False, "above this height landing descends at MPC_Z_VEL_MAX_DN [m]"
    ),
    ParamSpec(
        "MPC_LAND_ALT2", 5.0, False, "below this height landing descends at MPC_LAND_SPEED [m]"
    ),
    ParamSpec("MPC_TILTMAX_AIR", 45.0, False, "max tilt in air [deg]"),
    ParamSpec("MPC_THR_HOVER", 0.5, False, "hover thrust (normalised) [-]"),
    ParamSpec("MPC_THR_MIN", 0.12, False, "min collective thrust in position control [-]"),
    ParamSpec("MPC_THR_MAX", 1.0, False, "max collective thrust [-]"),
    ParamSpec(
        "MPC_THR_XY_MARG", 0.3, False, "horizontal thrust margin kept at full vertical demand [-]"
    ),
    ParamSpec("MPC_YAWRAUTO_MAX", 45.0, False, "yaw rate limit in auto modes [deg/s]"),
    ParamSpec("MC_YAWRATE_MAX", 200.0, False, "yaw rate limit of the attitude controller [deg/s]"),
    ParamSpec(
        "MC_ROLLRATE_MAX", 220.0, False, "roll/pitch rate limit of the attitude controller [deg/s]"
    ),
    ParamSpec("RTL_RETURN_ALT", 30.0, False, "RTL climbs to at least this height above home [m]"),
    ParamSpec("RTL_DESCEND_ALT", 10.0, False, "RTL descends to this height before landing [m]"),
    ParamSpec("NAV_ACC_RAD", 2.0, False, "acceptance radius of an auto waypoint [m]"),
    ParamSpec("SYS_AUTOSTART", 10040, True, "airframe id (10040 = SIH quadrotor x)"),
    ParamSpec("MAV_SYS_ID", 1, True, "MAVLink system id"),
)

SPECS: dict[str, ParamSpec] = {s.name: s for s in _SPECS}


def encode_param_value(value: float, is_int: bool) -> tuple[float, int]:
    """The PARAM_VALUE (param_value float, param_type) pair for a value, PX4-style.

    An integer parameter's int32 bytes are reinterpreted as a float32 (bytewise),
    which is what PX4 and MAVSDK expect on the wire.
    """
    if is_int:
        (as_float,) = struct.unpack("<f", struct.pack("<i", int(value)))
        return as_float, MAV_PARAM_TYPE_INT32
    return float(value), MAV_PARAM_TYPE_REAL32


def decode_param_value(param_value: float, param_type: int) -> float:
    """Inverse of :func:`encode_param_value`: the numeric value carried by a PARAM_SET."""
    if param_type in (1, 2, 3, 4, 5, 6):  # any integer type: bytewise in the float
        (as_int,) = struct.unpack("<i", struct.pack("<f", float(param_value)))
        return float(as_int)
    return float(param_value)


class ParamStore:
    """Thread-safe name -> value store over :data:`SPECS`.

    Parameters
    ----------
    overrides : mapping, optional
        Initial values that differ from PX4's defaults (e.g. ``{"COM_OBL_RC_ACT": 4}``).
    """

    def __init__(self, overrides: dict[str, float] | None = None) -> None:
        self._lock = threading.Lock()
        self._values = {name: float(s.default) for name, s in SPECS.items()}
        for name, value in (overrides or {}).items():
            self.set(name, value)

    def __getitem__(self, name: str) -> float:
        try:
            with self._lock:
                return self._values[name]
        except KeyError:
            raise ParamError(f"unknown parameter {name!r}") from None

    def get(self, name: str) -> float:
        """Value of ``name`` (float; integer parameters are whole floats)."""
        return self[name]

    def set(self, name: str, value: float) -> float:
        """Set ``name``; integer parameters are rounded. Returns the stored value."""
        spec = SPECS.get(name)
        if spec is None:
            raise ParamError(f"unknown parameter {name!r}")
        v = float(value)
        if not math.isfinite(v):
            raise ParamError(f"parameter {name} must be finite, got {value!r}")
        if spec.is_int:
            v = float(round(v))
        with self._lock:
            self._values[name] = v
        return v

    def snapshot(self) -> dict[str, float]:
        """A consistent copy of all values (one lock acquisition; used per control step)."""
        with self._lock:
            return dict(self._values)

    def names(self) -> list[str]:
        """All parameter names in a fixed order (the index used by PARAM_VALUE)."""
        return list(SPECS)

    def index_of(self, name: str) -> int:
        return self.names().index(name)

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def __len__(self) -> int:
        return len(SPECS)
