"""PX4-like commander and navigator on top of the multicopter model: :class:`SimVehicle`.

:class:`SimVehicle` is the lockstep API: nothing here reads a clock or opens a socket. Call
:meth:`SimVehicle.step` to advance simulated time; call the ``command_*`` / ``request_mode`` /
``set_offboard_setpoint`` methods as the MAVLink server (or a test, or the evaluation) would.

What it imitates (see sim/README.md for the PX4 sources):

- Modes as PX4 custom modes (``main << 16 | sub << 24``), a *user-intended* mode and a
  *navigation* mode that differs from it while a failsafe is active; after disarm the
  navigation mode returns to the user-intended one.
- Mode changes are always allowed while disarmed; when armed a mode must be able to run
  (OFFBOARD needs a setpoint received within COM_OF_LOSS_T, position modes need a GPS fix),
  otherwise the verdict is TEMPORARILY_REJECTED.
- Arming checks: GPS fix, home position, and "the selected mode can run"; a refusal says
  "Arming denied: Resolve system health failures first" like PX4.
- Offboard loss: in OFFBOARD, when no setpoint arrived for COM_OF_LOSS_T, "Failsafe activated"
  and the COM_OBL_RC_ACT action (0 Position by default, 3 Return, 4 Land, 5 Hold, ...).
- AUTO.TAKEOFF to MIS_TAKEOFF_ALT (or the commanded AMSL altitude) then AUTO.LOITER; AUTO.LAND;
  AUTO.RTL (climb to RTL_RETURN_ALT, return at MPC_XY_CRUISE, land); AUTO.LOITER and POSCTL
  (no sticks) hold position; auto-disarm COM_DISARM_LAND after touchdown and COM_DISARM_PRFLT
  after arming without takeoff.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from ...planner.frames import geodetic_to_ned_m, ned_to_geodetic
from .dynamics import (
    AirframeParams,
    ControlOutput,
    ControlSetpoint,
    Multicopter,
    PositionController,
    VelocityLimits,
    WindModel,
    WindParams,
    attitude_from_thrust,
    tilt_of,
)
from .errors import VehicleConfigError
from .params import ParamStore

log = logging.getLogger(__name__)

DEFAULT_HOME_LAT_LON_ALT = (47.397742, 8.545594, 488.0)  # PX4 SITL's default home (Zurich)


class MainMode(IntEnum):
    """PX4 main modes (``custom_mode >> 16 & 0xff``)."""

    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7


class AutoSubMode(IntEnum):
    """PX4 AUTO sub modes (``custom_mode >> 24``)."""

    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6


class LandedState(IntEnum):
    """MAVLink MAV_LANDED_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class MavResult(IntEnum):
    """MAVLink MAV_RESULT."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5


class Severity(IntEnum):
    """MAVLink MAV_SEVERITY."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


@dataclass(frozen=True, slots=True)
class FlightMode:
    """A PX4 mode: main mode and (for AUTO) sub mode."""

    main: int
    sub: int = 0

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT custom_mode: ``main << 16 | sub << 24``."""
        return (self.main << 16) | (self.sub << 24)

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> FlightMode:
        return cls((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)

    @property
    def name(self) -> str:
        try:
            main = MainMode(self.main).name
        except ValueError:
            return f"UNKNOWN({self.main},{self.sub})"
        if self.main == MainMode.AUTO:
            try:
                return f"AUTO.{AutoSubMode(self.sub).name}"
            except ValueError:
                return f"AUTO.UNKNOWN({self.sub})"
        return main

    @property
    def is_known(self) -> bool:
        if self.main == MainMode.AUTO:
            return self.sub in {int(s) for s in AutoSubMode}
        return self.main in {int(m) for m in MainMode}

    def __str__(self) -> str:
        return self.name


MANUAL = FlightMode(MainMode.MANUAL)
ALTCTL = FlightMode(MainMode.ALTCTL)
POSCTL = FlightMode(MainMode.POSCTL)
ACRO = FlightMode(MainMode.ACRO)
STABILIZED = FlightMode(MainMode.STABILIZED)
OFFBOARD = FlightMode(MainMode.OFFBOARD)
TAKEOFF = FlightMode(MainMode.AUTO, AutoSubMode.TAKEOFF)
HOLD = FlightMode(MainMode.AUTO, AutoSubMode.LOITER)
LOITER = HOLD
MISSION = FlightMode(MainMode.AUTO, AutoSubMode.MISSION)
RTL = FlightMode(MainMode.AUTO, AutoSubMode.RTL)
LAND = FlightMode(MainMode.AUTO, AutoSubMode.LAND)
READY = FlightMode(MainMode.AUTO, AutoSubMode.READY)

_MODES_BY_NAME = {
    m.name: m
    for m in (MANUAL, ALTCTL, POSCTL, ACRO, STABILIZED, OFFBOARD, TAKEOFF, HOLD, MISSION, RTL, LAND)
}
_MODES_BY_NAME["HOLD"] = HOLD
_MODES_BY_NAME["LOITER"] = HOLD
_MODES_BY_NAME["TAKEOFF"] = TAKEOFF
_MODES_BY_NAME["LAND"] = LAND
_MODES_BY_NAME["RTL"] = RTL
_MODES_BY_NAME["RETURN"] = RTL

# COM_OBL_RC_ACT -> fallback mode (6 Terminate and 7 Disarm are handled separately).
_OFFBOARD_LOSS_ACTIONS = {0: POSCTL, 1: ALTCTL, 2: STABILIZED, 3: RTL, 4: LAND, 5: HOLD}


def mode_from_name(name: str) -> FlightMode:
    """``"POSCTL"``, ``"OFFBOARD"``, ``"HOLD"``/``"AUTO.LOITER"``, ``"LAND"``, ... -> FlightMode."""
    key = name.strip().upper()
    if key not in _MODES_BY_NAME:
        raise VehicleConfigError(f"unknown mode {name!r}; known: {sorted(_MODES_BY_NAME)}")
    return _MODES_BY_NAME[key]


@dataclass(frozen=True, slots=True)
class CommandOutcome:
    """The commander's verdict on a command, and the STATUSTEXT it produced (if any)."""

    result: MavResult
    text: str | None = None

    @property
    def ok(self) -> bool:
        return self.result == MavResult.ACCEPTED


@dataclass(frozen=True, slots=True)
class StatusText:
    """One STATUSTEXT the vehicle emitted (sequence number, sim time, severity, text)."""

    seq: int
    time_s: float
    severity: Severity
    text: str


@dataclass(frozen=True, slots=True)
class HomePosition:
    """Home: geodetic (deg, deg, m AMSL) and local NED (3,) m."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    p_ned_m: np.ndarray


@dataclass(frozen=True, slots=True)
class VehicleTruth:
    """Ground-truth state of the simulated vehicle at ``time_s``.

    position_ned_m, velocity_ned_m_s, acceleration_ned_m_s2 : (3,) local NED
    q_wxyz : (4,) attitude, body FRD -> NED
    yaw_rad : NED heading (clockwise from north)
    angular_velocity_body_rad_s : (3,) body rates
    thrust : normalised collective thrust [0, 1]
    """

    time_s: float
    position_ned_m: np.ndarray
    velocity_ned_m_s: np.ndarray
    acceleration_ned_m_s2: np.ndarray
    q_wxyz: np.ndarray
    yaw_rad: float
    angular_velocity_body_rad_s: np.ndarray
    thrust: float
    tilt_rad: float
    armed: bool
    mode: FlightMode
    user_mode: FlightMode
    landed_state: LandedState
    failsafe: bool
    gps_fix: bool
    home_set: bool


@dataclass(frozen=True, slots=True)
class OffboardSetpoint:
    """An offboard setpoint in local NED, PX4 semantics: NaN components are ignored.

    Build with keyword arguments, e.g. ``OffboardSetpoint(p_ned_m=(0, 0, -5), yaw_rad=0.0)``.
    ``p_ned_m`` / ``v_ned_m_s`` / ``a_ned_m_s2`` are (3,) (m, m/s, m/s^2); a velocity given
    together with a position is a feed-forward, as is an acceleration.
    """

    p_ned_m: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    v_ned_m_s: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    a_ned_m_s2: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    yaw_rad: float = math.nan
    yaw_rate_rad_s: float = math.nan

    def to_control(self) -> ControlSetpoint:
        return ControlSetpoint(
            p_ned_m=np.array(self.p_ned_m, dtype=np.float64).reshape(3),
            v_ned_m_s=np.array(self.v_ned_m_s, dtype=np.float64).reshape(3),
            a_ned_m_s2=np.array(self.a_ned_m_s2, dtype=np.float64).reshape(3),
            yaw_rad=float(self.yaw_rad),
            yaw_rate_rad_s=float(self.yaw_rate_rad_s),
        )


@dataclass(frozen=True, slots=True)
class EstimatorParams:
    """Position-estimate error, like an EKF's slow drift at rest (PX4 SITL: about +-0.3 m).

    The estimate is truth plus a smooth bias: per axis a sum of three sinusoids with seeded
    periods in [``drift_period_s``, 3 x ``drift_period_s``] and phases, scaled to a standard
    deviation of ``drift_std_m`` and shifted to start at zero. As in PX4, the controller and the
    telemetry use the estimate, so the true position misses a setpoint by minus the bias.
    0 (default) = exact.
    """

    drift_std_m: float = 0.0
    drift_period_s: float = 30.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not (self.drift_std_m >= 0.0 and self.drift_period_s > 0.0):
            raise VehicleConfigError("estimator drift_std_m must be >= 0 and drift_period_s > 0")


@dataclass(frozen=True, slots=True)
class VehicleConfig:
    """Everything that defines a simulated vehicle.

    Attributes
    ----------
    airframe : AirframeParams
        Physical model.
    wind : WindParams
        Mean wind and gusts (seeded).
    estimator : EstimatorParams
        Drift of the position estimate (none by default).
    physics_rate_hz : float
        Fixed integration rate (>= 100 Hz).
    gps_fix_delay_s : float
        Sim time after boot until the GPS has a fix (then home is set and
        "Ready for takeoff!" is reported), like PX4 SITL's few seconds of EKF start-up.
    params : dict
        PX4 parameter overrides, e.g. ``{"COM_OBL_RC_ACT": 4.0}``.
    """

    airframe: AirframeParams = field(default_factory=AirframeParams)
    wind: WindParams = field(default_factory=WindParams)
    estimator: EstimatorParams = field(default_factory=EstimatorParams)
    physics_rate_hz: float = 250.0
    gps_fix_delay_s: float = 1.0
    params: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.physics_rate_hz >= 100.0:
            raise VehicleConfigError(f"physics_rate_hz must be >= 100, got {self.physics_rate_hz}")
        if not self.gps_fix_delay_s >= 0.0:
            raise VehicleConfigError("gps_fix_delay_s must be >= 0")


class _RtlPhase(IntEnum):
    CLIMB = 0
    RETURN = 1
    DESCEND = 2


_POSITION_MODES = {POSCTL, OFFBOARD, TAKEOFF, HOLD, RTL, LAND, MISSION}


class SimVehicle:
    """A simulated PX4 quadrotor, advanced in lockstep by :meth:`step`.

    Parameters
    ----------
    config : VehicleConfig, optional
    home_lat_lon_alt : (lat_deg, lon_deg, alt_amsl_m), optional
        Geodetic position of the local NED origin (and of home until arming re-sets it).
        Defaults to PX4 SITL's (47.397742, 8.545594, 488.0).
    start_p_ned_m : (3,), optional
        Initial position (on the ground by default at the origin).
    start_yaw_rad : float
        Initial NED heading.

    Notes
    -----
    Not thread-safe: the MAVLink server serialises access with its own lock.
    """

    def __init__(
        self,
        config: VehicleConfig | None = None,
        home_lat_lon_alt: tuple[float, float, float] | None = None,
        *,
        start_p_ned_m: np.ndarray | None = None,
        start_yaw_rad: float = 0.0,
    ) -> None:
        self.config = config or VehicleConfig()
        lat, lon, alt = home_lat_lon_alt or DEFAULT_HOME_LAT_LON_ALT
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0 and math.isfinite(alt)):
            raise VehicleConfigError(f"home {home_lat_lon_alt} is not a valid lat, lon, alt")
        self.origin_lat_lon_alt = (float(lat), float(lon), float(alt))
        self.params = ParamStore(self.config.params)
        self.body = Multicopter(self.config.airframe, start_p_ned_m, start_yaw_rad)
        self.controller = PositionController(self.params)
        self.wind = WindModel(self.config.wind)
        est = self.config.estimator
        rng = np.random.default_rng(est.seed)
        self._est_omega = (
            2 * math.pi / rng.uniform(est.drift_period_s, 3 * est.drift_period_s, size=(3, 3))
        )
        self._est_phase = rng.uniform(0.0, 2 * math.pi, size=(3, 3))
        self._est_amp_m = est.drift_std_m * math.sqrt(
            2.0 / 3.0
        )  # std of 3 unit sinusoids: sqrt(3/2)
        self._est_bias_ned_m = np.zeros(3)
        self._dt = 1.0 / self.config.physics_rate_hz
        self._time_s = 0.0
        self._pending_s = 0.0

        self._armed = False
        self._user_mode = HOLD  # PX4 boots in Hold (AUTO.LOITER)
        self._nav_mode = HOLD
        self._clear_failsafe()
        self._gps_fault = False
        self._gps_fix = False
        self._home: HomePosition | None = None
        self._ready_reported = False
        self._landed = True
        self._contact_s = 0.0
        self._landed_since_s = 0.0
        self._arm_time_s = 0.0
        self._took_off = False

        # Offboard setpoint stream.
        self._offboard_sp: ControlSetpoint | None = None
        self._offboard_sp_time_s = -math.inf
        self.offboard_setpoints_received = 0
        self.offboard_setpoints_invalid = 0

        # Auto-mode targets.
        self._hold_p_ned_m = self.body.p_ned_m.copy()
        self._hold_yaw_rad = self.body.yaw_rad
        self._takeoff_z_ned_m = -2.5
        self._rtl_phase = _RtlPhase.CLIMB
        self._rtl_z_ned_m = 0.0
        self._yaw_sp_rad = self.body.yaw_rad
        self.last_control: ControlOutput | None = None
        self.last_setpoint: ControlSetpoint | None = None

        # Faults.
        self._reject_arming_remaining = 0  # -1 = always
        self._deny_offboard_remaining = 0  # -1 = always

        self._texts: deque[StatusText] = deque(maxlen=200)
        self._text_seq = 0
        self.mode_changes: list[tuple[float, FlightMode]] = [(0.0, self._nav_mode)]

    # ------------------------------------------------------------------ read-only state
    @property
    def time_s(self) -> float:
        """Simulated time since boot (s)."""
        return self._time_s

    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def mode(self) -> FlightMode:
        """The mode the vehicle is flying (PX4's nav_state; the HEARTBEAT's custom mode)."""
        return self._nav_mode

    @property
    def user_mode(self) -> FlightMode:
        """The mode the user last selected (differs from :attr:`mode` during a failsafe)."""
        return self._user_mode

    @property
    def failsafe(self) -> bool:
        return self._failsafe

    @property
    def gps_fix(self) -> bool:
        return self._gps_fix

    @property
    def home(self) -> HomePosition | None:
        return self._home

    @property
    def landed_state(self) -> LandedState:
        if self._landed:
            return LandedState.ON_GROUND
        if self._nav_mode == TAKEOFF:
            return LandedState.TAKEOFF
        if self._nav_mode == LAND or (
            self._nav_mode == RTL and self._rtl_phase == _RtlPhase.DESCEND
        ):
            return LandedState.LANDING
        return LandedState.IN_AIR

    @property
    def estimated_position_ned_m(self) -> np.ndarray:
        """(3,) the position the autopilot believes (truth + estimator drift); telemetry reports it."""
        return self.body.p_ned_m + self._est_bias_ned_m

    def _p_est(self) -> np.ndarray:
        return self.body.p_ned_m + self._est_bias_ned_m

    @property
    def last_offboard_setpoint_s(self) -> float:
        """Sim time of the last valid offboard setpoint (-inf if none yet)."""
        return self._offboard_sp_time_s

    @property
    def offboard_signal_ok(self) -> bool:
        """True while a valid offboard setpoint arrived within COM_OF_LOSS_T."""
        return self._time_s - self._offboard_sp_time_s <= self.params["COM_OF_LOSS_T"]

    @property
    def state(self) -> VehicleTruth:
        b = self.body
        return VehicleTruth(
            time_s=self._time_s,
            position_ned_m=b.p_ned_m.copy(),
            velocity_ned_m_s=b.v_ned_m_s.copy(),
            acceleration_ned_m_s2=b.a_ned_m_s2.copy(),
            q_wxyz=b.q_wxyz,
            yaw_rad=b.yaw_rad,
            angular_velocity_body_rad_s=b.omega_body_rad_s.copy(),
            thrust=b.thrust,
            tilt_rad=tilt_of(b.R_ned_body),
            armed=self._armed,
            mode=self._nav_mode,
            user_mode=self._user_mode,
            landed_state=self.landed_state,
            failsafe=self._failsafe,
            gps_fix=self._gps_fix,
            home_set=self._home is not None,
        )

    def arming_check_failures(self) -> list[str]:
        """Why arming would be refused now (empty list = ready to arm)."""
        reasons = []
        if not self._gps_fix:
            reasons.append("no GPS fix (no valid global position estimate)")
        if self._home is None:
            reasons.append("home position not set")
        if not self._mode_can_run(self._user_mode):
            reasons.append(f"mode {self._user_mode} cannot run (e.g. no offboard setpoints)")
        return reasons

    @property
    def system_status(self) -> int:
        """HEARTBEAT system_status as PX4: 0 checks failing, 3 standby, 4 active, 5 critical."""
        if self._failsafe:
            return 5
        if self._armed:
            return 4
        return 3 if not self.arming_check_failures() else 0

    # ------------------------------------------------------------------ geodesy (PX4's projection)
    def local_to_global(self, p_ned_m: np.ndarray) -> tuple[float, float, float]:
        """Local NED (3,) m -> (lat_deg, lon_deg, alt_amsl_m) about the origin, by PX4's own
        map projection (azimuthal equidistant on a 6371 km sphere), so that a geodetic point
        lands where a real PX4 puts it in its local frame."""
        return ned_to_geodetic(*self.origin_lat_lon_alt, p_ned_m)

    def global_to_local(self, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> np.ndarray:
        """Inverse of :meth:`local_to_global`: (3,) NED m."""
        return geodetic_to_ned_m(*self.origin_lat_lon_alt, lat_deg, lon_deg, alt_amsl_m)

    # ------------------------------------------------------------------ status texts
    def _say(self, severity: Severity, text: str) -> str:
        self._text_seq += 1
        self._texts.append(StatusText(self._text_seq, self._time_s, severity, text))
        log.info("[%.2f s] %s", self._time_s, text)
        return text

    def status_texts(self, after_seq: int = 0) -> list[StatusText]:
        """STATUSTEXTs with sequence number > ``after_seq`` (the last 200 are kept)."""
        return [t for t in self._texts if t.seq > after_seq]

    # ------------------------------------------------------------------ commands
    def command_arm(self, force: bool = False) -> CommandOutcome:
        """Arm (MAV_CMD_COMPONENT_ARM_DISARM param1 = 1; force = param2 21196 skips checks)."""
        if self._armed:
            return CommandOutcome(MavResult.ACCEPTED)
        if self._reject_arming_remaining != 0:
            if self._reject_arming_remaining > 0:
                self._reject_arming_remaining -= 1
            text = self._say(
                Severity.CRITICAL, "Arming denied: rejected by simulator fault injection"
            )
            return CommandOutcome(MavResult.TEMPORARILY_REJECTED, text)
        if not force:
            failures = self.arming_check_failures()
            if failures:
                log.info("arming refused: %s", "; ".join(failures))
                text = self._say(
                    Severity.CRITICAL, "Arming denied: Resolve system health failures first"
                )
                return CommandOutcome(MavResult.TEMPORARILY_REJECTED, text)
        self._armed = True
        self._arm_time_s = self._time_s
        self._took_off = False
        self._landed_since_s = self._time_s
        self.controller.reset()
        self.set_home_here()
        self._enter_mode(self._user_mode)
        self._nav_mode = self._user_mode
        log.info("[%.2f s] armed (%s)", self._time_s, self._nav_mode)
        return CommandOutcome(MavResult.ACCEPTED)

    def command_disarm(self, force: bool = False) -> CommandOutcome:
        """Disarm; refused in the air unless forced (param2 21196)."""
        if not self._armed:
            return CommandOutcome(MavResult.ACCEPTED)
        if not self._landed and not force:
            text = self._say(Severity.CRITICAL, "Disarming denied: not landed")
            return CommandOutcome(MavResult.TEMPORARILY_REJECTED, text)
        self._disarm("Disarmed by external command")
        return CommandOutcome(MavResult.ACCEPTED)

    def command_takeoff(self, altitude_amsl_m: float = math.nan) -> CommandOutcome:
        """MAV_CMD_NAV_TAKEOFF: climb to ``altitude_amsl_m`` if it is finite and above home,
        else to MIS_TAKEOFF_ALT above home; then AUTO.LOITER."""
        if not self._mode_can_run(TAKEOFF) and self._armed:
            return CommandOutcome(MavResult.TEMPORARILY_REJECTED)
        home_alt = self._home.alt_amsl_m if self._home is not None else self.origin_lat_lon_alt[2]
        home_z = self._home.p_ned_m[2] if self._home is not None else 0.0
        rel = self.params["MIS_TAKEOFF_ALT"]
        if math.isfinite(altitude_amsl_m) and altitude_amsl_m - home_alt > 0.5:
            rel = altitude_amsl_m - home_alt
        self._takeoff_z_ned_m = home_z - rel
        return self._change_mode(TAKEOFF)

    def command_land(self) -> CommandOutcome:
        """MAV_CMD_NAV_LAND at the current position."""
        return self.request_mode(LAND.main, LAND.sub)

    def command_rtl(self) -> CommandOutcome:
        """MAV_CMD_NAV_RETURN_TO_LAUNCH."""
        if self._home is None:
            return CommandOutcome(MavResult.TEMPORARILY_REJECTED)
        return self.request_mode(RTL.main, RTL.sub)

    def request_mode(self, main: int, sub: int = 0) -> CommandOutcome:
        """The commander's verdict on a mode change (MAV_CMD_DO_SET_MODE's second ack)."""
        mode = FlightMode(int(main), int(sub) if int(main) == MainMode.AUTO else 0)
        if not mode.is_known or mode in (READY, MISSION):
            return CommandOutcome(
                MavResult.DENIED if not mode.is_known else MavResult.TEMPORARILY_REJECTED
            )
        if mode == OFFBOARD and self._deny_offboard_remaining != 0:
            if self._deny_offboard_remaining > 0:
                self._deny_offboard_remaining -= 1
            log.info("OFFBOARD request rejected by fault injection")
            return CommandOutcome(MavResult.TEMPORARILY_REJECTED)
        if mode == TAKEOFF:
            self._takeoff_z_ned_m = (
                self._home.p_ned_m[2] if self._home is not None else 0.0
            ) - self.params["MIS_TAKEOFF_ALT"]
        return self._change_mode(mode)

    def set_offboard_setpoint(self, sp: OffboardSetpoint | ControlSetpoint) -> bool:
        """Receive one offboard setpoint (refreshes the offboard signal). False if invalid."""
        csp = sp.to_control() if isinstance(sp, OffboardSetpoint) else sp
        if not csp.is_valid():
            self.offboard_setpoints_invalid += 1
            log.debug("invalid offboard setpoint ignored: %s", csp)
            return False
        self._offboard_sp = csp
        self._offboard_sp_time_s = self._time_s
        self.offboard_setpoints_received += 1
        return True

    def start_hovering(self, p_ned_m: np.ndarray, yaw_rad: float = 0.0) -> None:
        """Skip boot and takeoff: GPS fix, home at the origin, armed, hovering in AUTO.LOITER.

        Parameters
        ----------
        p_ned_m : (3,) hover position in local NED (above the ground, z < 0)
        yaw_rad : NED heading

        To fly offboard afterwards: stream setpoints, then ``request_mode(MainMode.OFFBOARD)``.
        """
        p = np.asarray(p_ned_m, dtype=np.float64).reshape(3)
        ground = self.config.airframe.ground_z_ned_m
        if not (np.all(np.isfinite(p)) and p[2] < ground - 0.2):
            raise VehicleConfigError(
                f"hover position {p} must be finite and at least 0.2 m above the ground"
            )
        b = self.body
        b.p_ned_m = p.copy()
        b.v_ned_m_s = np.zeros(3)
        b.a_ned_m_s2 = np.zeros(3)
        b.R_ned_body = attitude_from_thrust(np.array([0.0, 0.0, -1.0]), yaw_rad)
        b.omega_body_rad_s = np.zeros(3)
        b.thrust = self.config.airframe.hover_thrust
        b.on_ground = False
        if not self._gps_fault:
            self._gps_fix = True
        lat, lon, alt = self.origin_lat_lon_alt
        self._home = HomePosition(lat, lon, alt - ground, np.array([0.0, 0.0, ground]))
        self._ready_reported = True
        self._armed = True
        self._arm_time_s = self._time_s
        self._took_off = True
        self._landed = False
        self._contact_s = 0.0
        self.controller.reset()
        self._clear_failsafe()
        self._user_mode = HOLD
        self._set_nav_mode(HOLD, "start hovering")

    # ------------------------------------------------------------------ faults
    def set_gps_fault(self, no_fix: bool) -> None:
        """Simulate losing (True) or regaining (False) the GPS fix."""
        self._gps_fault = bool(no_fix)
        if no_fix and self._gps_fix:
            self._gps_fix = False
            self._say(Severity.WARNING, "GPS fix lost")

    def reject_arming(self, count: int = -1) -> None:
        """Refuse the next ``count`` arming requests (-1 = all, 0 = stop refusing)."""
        self._reject_arming_remaining = int(count)

    def deny_offboard(self, count: int = -1) -> None:
        """Reject the next ``count`` OFFBOARD requests (-1 = all, 0 = stop): TEMPORARILY_REJECTED."""
        self._deny_offboard_remaining = int(count)

    def pilot_mode_change(self, mode: FlightMode) -> None:
        """A mode switch as if from the RC (no ack, always applied, clears a failsafe)."""
        self._clear_failsafe()
        self._user_mode = mode
        self._set_nav_mode(mode, "pilot (RC) mode switch")

    # ------------------------------------------------------------------ stepping
    def step(self, dt_s: float) -> None:
        """Advance simulated time by ``dt_s`` in fixed physics steps (a remainder carries over)."""
        if not (math.isfinite(dt_s) and dt_s >= 0):
            raise VehicleConfigError(f"dt_s must be finite and >= 0, got {dt_s}")
        self._pending_s += dt_s
        while self._pending_s >= self._dt - 1e-12:
            self._pending_s -= self._dt
            self._physics_step(self._dt)

    def run_until(self, predicate, timeout_s: float, dt_s: float = 0.02) -> bool:
        """Step until ``predicate(self)`` is true or ``timeout_s`` of sim time passed."""
        end = self._time_s + timeout_s
        while self._time_s < end:
            if predicate(self):
                return True
            self.step(dt_s)
        return bool(predicate(self))

    # ------------------------------------------------------------------ internals
    def _mode_can_run(self, mode: FlightMode) -> bool:
        if mode in _POSITION_MODES and not self._gps_fix:
            return False
        if mode == OFFBOARD:
            return self.offboard_signal_ok
        if mode == RTL:
            return self._home is not None
        return True

    def _change_mode(self, mode: FlightMode) -> CommandOutcome:
        if self._armed and not self._mode_can_run(mode):
            log.info("mode %s rejected: cannot run now", mode)
            return CommandOutcome(MavResult.TEMPORARILY_REJECTED)
        self._clear_failsafe()
        self._user_mode = mode
        self._set_nav_mode(mode, "commanded")
        return CommandOutcome(MavResult.ACCEPTED)

    def _set_nav_mode(self, mode: FlightMode, why: str) -> None:
        if mode != self._nav_mode:
            log.info("[%.2f s] mode %s -> %s (%s)", self._time_s, self._nav_mode, mode, why)
            self.mode_changes.append((self._time_s, mode))
        self._nav_mode = mode
        self._enter_mode(mode)

    def _enter_mode(self, mode: FlightMode) -> None:
        b = self.body
        p_est = self._p_est()
        self._hold_p_ned_m = p_est.copy()
        self._hold_yaw_rad = b.yaw_rad
        self._yaw_sp_rad = b.yaw_rad
        if mode == RTL:
            home_z = self._home.p_ned_m[2] if self._home is not None else 0.0
            self._rtl_z_ned_m = min(p_est[2], home_z - self.params["RTL_RETURN_ALT"])
            self._rtl_phase = _RtlPhase.CLIMB
            if self._landed:
                self._rtl_phase = _RtlPhase.DESCEND

    def set_home_here(self) -> None:
        """Home := the current position (PX4 does this on arming; MAV_CMD_DO_SET_HOME p1 = 1)."""
        p = self._p_est()
        lat, lon, alt = self.local_to_global(p)
        self._home = HomePosition(lat, lon, alt, p)

    def set_home(self, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> None:
        """Home := a geodetic position (MAV_CMD_DO_SET_HOME with coordinates)."""
        self._home = HomePosition(
            lat_deg, lon_deg, alt_amsl_m, self.global_to_local(lat_deg, lon_deg, alt_amsl_m)
        )

    def _disarm(self, why: str) -> None:
        self._armed = False
        self._say(Severity.INFO, why)
        self.controller.reset()
        if self._failsafe:
            self._clear_failsafe()
        if self._nav_mode != self._user_mode:
            self._set_nav_mode(self._user_mode, "disarmed: back to the user's mode")

    def _clear_failsafe(self) -> None:
        self._failsafe = False
        self._failsafe_cause: str | None = None

    def _failsafe_action(self, reason: str, action: int) -> None:
        self._failsafe = True
        self._failsafe_cause = "offboard"
        self._say(Severity.CRITICAL, "Failsafe activated")
        log.info("failsafe (%s): action %d", reason, action)
        if action == 7:
            self._disarm("Disarmed by failsafe")
            return
        if action == 6:
            self._armed = False
            self._say(Severity.EMERGENCY, "Flight termination active")
            return
        self._set_nav_mode(_OFFBOARD_LOSS_ACTIONS.get(action, POSCTL), f"failsafe: {reason}")

    def _failsafe_condition_cleared(self) -> bool:
        if self._failsafe_cause == "offboard":
            return (
                self._user_mode == OFFBOARD
                and self.offboard_signal_ok
                and self._mode_can_run(OFFBOARD)
            )
        if self._failsafe_cause == "gps":
            return self._gps_fix and self._mode_can_run(self._user_mode)
        return False

    def _update_commander(self, dt: float) -> None:
        t = self._time_s
        # GPS and home.
        if not self._gps_fault and not self._gps_fix and t >= self.config.gps_fix_delay_s:
            self._gps_fix = True
            if self._home is None:
                self.set_home_here()
        if not self._armed and not self._ready_reported and not self.arming_check_failures():
            self._ready_reported = True
            self._say(Severity.INFO, "Ready for takeoff!")
        if self._armed and self._failsafe and self._failsafe_condition_cleared():
            # PX4's mode fallbacks clear when their condition clears: back to the user's mode.
            self._clear_failsafe()
            self._set_nav_mode(self._user_mode, "failsafe condition cleared")
        if self._armed:
            # Offboard loss.
            if self._nav_mode == OFFBOARD and not self.offboard_signal_ok:
                self._failsafe_action("offboard signal lost", int(self.params["COM_OBL_RC_ACT"]))
            # GPS loss in a position mode while flying: descend (PX4 falls back to Descend/Land).
            if (
                not self._gps_fix
                and self._nav_mode in _POSITION_MODES
                and self._nav_mode != LAND
                and not self._landed
            ):
                self._failsafe = True
                self._failsafe_cause = "gps"
                self._say(Severity.CRITICAL, "Failsafe activated")
                self._set_nav_mode(LAND, "failsafe: no global position")

        # Land detector: ground contact with little motion for 0.3 s.
        b = self.body
        if b.on_ground and float(np.linalg.norm(b.v_ned_m_s)) < 0.3:
            self._contact_s += dt
        else:
            self._contact_s = 0.0
        height = self.config.airframe.ground_z_ned_m - b.p_ned_m[2]
        if self._landed:
            if not b.on_ground and height > 0.1:
                self._landed = False
                if self._armed:
                    self._took_off = True
        elif self._contact_s >= 0.3 or (not self._armed and b.on_ground):
            self._landed = True
            self._landed_since_s = t
            log.info("[%.2f s] landed", t)

        # Auto-disarm.
        if self._armed and self._landed:
            if self._took_off:
                dis = self.params["COM_DISARM_LAND"]
                if dis > 0 and t - self._landed_since_s >= dis:
                    self._disarm("Disarmed by landing")
            else:
                dis = self.params["COM_DISARM_PRFLT"]
                if dis > 0 and t - self._arm_time_s >= dis:
                    self._disarm("Disarmed by auto preflight disarming")

    def _land_descent_rate(self) -> float:
        P = self.params
        home_z = self._home.p_ned_m[2] if self._home is not None else 0.0
        height = home_z - self._p_est()[2]
        alt1, alt2 = P["MPC_LAND_ALT1"], P["MPC_LAND_ALT2"]
        fast, slow = P["MPC_Z_VEL_MAX_DN"], P["MPC_LAND_SPEED"]
        if height >= alt1:
            return fast
        if height <= alt2 or alt1 <= alt2:
            return slow
        return slow + (fast - slow) * (height - alt2) / (alt1 - alt2)

    def _slew_yaw(self, target_rad: float, rate_rad_s: float, dt: float) -> float:
        err = (target_rad - self._yaw_sp_rad + math.pi) % (2 * math.pi) - math.pi
        step = max(-rate_rad_s * dt, min(rate_rad_s * dt, err))
        self._yaw_sp_rad = (self._yaw_sp_rad + step + math.pi) % (2 * math.pi) - math.pi
        return self._yaw_sp_rad

    def _mode_setpoint(self, dt: float) -> tuple[ControlSetpoint, VelocityLimits | None, float]:
        """Controller setpoint, velocity limits and yaw setpoint for the current nav mode."""
        P = self.params
        b = self.body
        p_est = self._p_est()
        nan3 = np.full(3, np.nan)
        mode = self._nav_mode
        auto_yaw_rate = math.radians(P["MPC_YAWRAUTO_MAX"])
        default = self.controller.default_limits()
        if mode == OFFBOARD and self._offboard_sp is not None:
            sp = self._offboard_sp
            yaw_rate_max = math.radians(P["MC_YAWRATE_MAX"])
            if math.isfinite(sp.yaw_rad):
                yaw = self._slew_yaw(sp.yaw_rad, yaw_rate_max, dt)
            elif math.isfinite(sp.yaw_rate_rad_s):
                rate = max(-yaw_rate_max, min(yaw_rate_max, sp.yaw_rate_rad_s))
                self._yaw_sp_rad = (self._yaw_sp_rad + rate * dt + math.pi) % (
                    2 * math.pi
                ) - math.pi
                yaw = self._yaw_sp_rad
            else:
                yaw = self._yaw_sp_rad
            return sp, None, yaw
        if mode == TAKEOFF:
            p = np.array([self._hold_p_ned_m[0], self._hold_p_ned_m[1], self._takeoff_z_ned_m])
            lim = VelocityLimits(default.xy_m_s, P["MPC_TKO_SPEED"], default.down_m_s)
            if abs(p_est[2] - self._takeoff_z_ned_m) < 0.3 and not self._landed:
                self._user_mode = HOLD
                self._set_nav_mode(HOLD, "takeoff complete")
                self._hold_p_ned_m = p
            return (
                ControlSetpoint(p_ned_m=p, v_ned_m_s=nan3.copy(), a_ned_m_s2=nan3.copy()),
                lim,
                self._slew_yaw(self._hold_yaw_rad, auto_yaw_rate, dt),
            )
        if mode == LAND:
            return (
                self._land_setpoint(self._hold_p_ned_m[:2]),
                None,
                self._slew_yaw(self._hold_yaw_rad, auto_yaw_rate, dt),
            )
        if mode == RTL:
            home = self._home.p_ned_m if self._home is not None else np.zeros(3)
            cruise = VelocityLimits(P["MPC_XY_CRUISE"], default.up_m_s, default.down_m_s)
            if self._rtl_phase == _RtlPhase.CLIMB:
                p = np.array([self._hold_p_ned_m[0], self._hold_p_ned_m[1], self._rtl_z_ned_m])
                if p_est[2] - self._rtl_z_ned_m < 0.5:
                    self._rtl_phase = _RtlPhase.RETURN
                    self._say(Severity.INFO, "RTL: climb complete, returning")
            elif self._rtl_phase == _RtlPhase.RETURN:
                p = np.array([home[0], home[1], self._rtl_z_ned_m])
                if (
                    np.linalg.norm(p_est[:2] - home[:2]) < P["NAV_ACC_RAD"]
                    and np.linalg.norm(b.v_ned_m_s[:2]) < 1.0
                ):
                    self._rtl_phase = _RtlPhase.DESCEND
                    self._say(Severity.INFO, "RTL: landing at home")
            else:
                return (
                    self._land_setpoint(home[:2]),
                    cruise,
                    self._slew_yaw(self._hold_yaw_rad, auto_yaw_rate, dt),
                )
            return (
                ControlSetpoint(p_ned_m=p, v_ned_m_s=nan3.copy(), a_ned_m_s2=nan3.copy()),
                cruise,
                self._slew_yaw(self._hold_yaw_rad, auto_yaw_rate, dt),
            )
        if mode in (ALTCTL, STABILIZED, MANUAL, ACRO):
            # No RC in the simulator: sticks centred = hold altitude, zero horizontal velocity.
            v = np.array([0.0, 0.0, np.nan])
            p = np.array([np.nan, np.nan, self._hold_p_ned_m[2]])
            return (
                ControlSetpoint(p_ned_m=p, v_ned_m_s=v, a_ned_m_s2=nan3.copy()),
                None,
                self._slew_yaw(self._hold_yaw_rad, auto_yaw_rate, dt),
            )
        # HOLD / POSCTL (sticks centred) / OFFBOARD without any setpoint yet.
        return (
            ControlSetpoint(
                p_ned_m=self._hold_p_ned_m.copy(), v_ned_m_s=nan3.copy(), a_ned_m_s2=nan3.copy()
            ),
            None,
            self._slew_yaw(self._hold_yaw_rad, auto_yaw_rate, dt),
        )

    def _land_setpoint(self, xy_ned_m: np.ndarray) -> ControlSetpoint:
        p = np.array([xy_ned_m[0], xy_ned_m[1], np.nan])
        v = np.array([np.nan, np.nan, self._land_descent_rate()])
        return ControlSetpoint(p_ned_m=p, v_ned_m_s=v, a_ned_m_s2=np.full(3, np.nan))

    def _physics_step(self, dt: float) -> None:
        self._update_commander(dt)
        b = self.body
        P = self.params
        if self._armed:
            sp, limits, yaw = self._mode_setpoint(dt)
            if self._landed:
                self.controller.reset()
            out = self.controller.update(dt, self._p_est(), b.v_ned_m_s, b.a_ned_m_s2, sp, limits)
            self.last_control, self.last_setpoint = out, sp
            R_sp = attitude_from_thrust(out.thrust_ned, yaw)
            thrust_sp = float(np.linalg.norm(out.thrust_ned))
        else:
            self.last_control, self.last_setpoint = None, None
            R_sp = attitude_from_thrust(
                np.array([0.0, 0.0, -1.0]), b.yaw_rad if not b.on_ground else self._hold_yaw_rad
            )
            thrust_sp = 0.0
        if self._est_amp_m > 0.0:
            waves = np.sin(self._est_omega * self._time_s + self._est_phase) - np.sin(
                self._est_phase
            )
            self._est_bias_ned_m = self._est_amp_m * waves.sum(axis=1)
        wind = self.wind.step(dt)
        b.step(
            dt,
            R_sp,
            thrust_sp,
            wind,
            math.radians(P["MC_ROLLRATE_MAX"]),
            math.radians(P["MC_YAWRATE_MAX"]),
        )
        self._time_s += dt
