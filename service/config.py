"""The root configuration tree of ``darhp run``: frozen dataclasses loaded once from TOML.

Every threshold lives here with its unit in its name. The TOML file mirrors the tree::

    [planner]   -> planner.config.PlannerConfig   (DA-RHP parameters, owned by the planner)
    [comms]     -> comms.config.CommsConfig       (zenoh session and keys, owned by comms)
    [vehicle]   -> VehicleConfig                  (MAVSDK link, timeouts, takeoff)
    [vehicle.frame] -> MapFrameConfig             (map ENU <-> PX4 local NED transform)
    [offboard]  -> OffboardConfig                 (setpoint stream)
    [safety]    -> SafetyConfig                   (geofence, speed limits, failsafes)
    [service]   -> ServiceConfig                  (planner thread, status, mission length)

``load_config(None)`` gives the defaults, which fly the paper's setup (r_d = 5 m,
lambda = 20, H = 4 s, N = 4) against PX4 SITL's offboard port. See deploy/darhp.toml for
every key with its documentation.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..comms.config import CommsConfig
from ..planner.config import PlannerConfig
from ..planner.frames import MapFrame
from ..util.config import ConfigError, from_mapping

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = [
    "ConfigError",
    "DarhpConfig",
    "MapFrameConfig",
    "OffboardConfig",
    "SafetyConfig",
    "ServiceConfig",
    "VehicleConfig",
    "load_config",
]

STOP_ACTIONS = ("hold", "land")
# MAVSDK flight-mode names from which the service takes the vehicle back into OFFBOARD on its
# own: after a link loss, or when it starts and finds the vehicle in the air (a restart).
# OFFBOARD (PX4 never left it) and HOLD (our stop action, and PX4's offboard-loss action with
# the recommended COM_OBL_RC_ACT = 5). Not POSCTL/ALTCTL: that is where a pilot who took over
# would be (and PX4's default offboard-loss action, which cannot be told apart); from there
# only an operator's SIGUSR1 takes control again. See deploy/README.md.
DEFAULT_LINK_RESUME_MODES = ("OFFBOARD", "HOLD")


def _positive(where: str, **values: float) -> None:
    for name, v in values.items():
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(f"{where}.{name} must be a positive number, got {v}")


# MAVSDK's telemetry FlightMode names (tests/service/test_config.py checks them against MAVSDK).
FLIGHT_MODE_NAMES = (
    "UNKNOWN",
    "READY",
    "TAKEOFF",
    "HOLD",
    "MISSION",
    "RETURN_TO_LAUNCH",
    "LAND",
    "OFFBOARD",
    "FOLLOW_ME",
    "MANUAL",
    "ALTCTL",
    "POSCTL",
    "ACRO",
    "STABILIZED",
    "RATTITUDE",
)
# What a multicopter's PX4 configuration can fly at all (the upper ends of PX4's own parameter
# ranges): MPC_XY_VEL_MAX <= 20 m/s, MPC_ACC_HOR_MAX <= 15 m/s^2, GF_MAX_HOR_DIST and
# GF_MAX_VER_DIST <= 10 km. A config beyond these is a mistake, not a wish.
VEHICLE_MAX_SPEED_M_S = 20.0
VEHICLE_MAX_ACCEL_M_S2 = 15.0
VEHICLE_MAX_DISTANCE_M = 10_000.0
MIN_SETPOINT_RATE_HZ = 2.0  # PX4 leaves OFFBOARD below this (COM_OF_LOSS_T rules)
MAX_SETPOINT_RATE_HZ = 250.0


def _at_most(where: str, limit: float, why: str, **values: float | None) -> None:
    for name, v in values.items():
        if v is not None and not v <= limit:
            raise ConfigError(f"{where}.{name} = {v:g} is beyond {limit:g} ({why})")


def _port_ok(address: str) -> str | None:
    """None if the ``host:port`` at the end of a URL or endpoint has a port in 1..65535 (0 too
    for a zenoh listener: an ephemeral port), else what is wrong."""
    rest = address.split("#", 1)[0].split("?", 1)[0]
    host, sep, port = rest.rpartition(":")
    if not sep or not host or host.endswith(":") and not host.endswith("]"):
        return "has no host:port"
    if not port.isdigit():
        return f"port {port!r} is not a number"
    if not 0 <= int(port) <= 65535:
        return f"port {port} is out of range (allowed: 1..65535)"
    return None


ALIGNMENTS = ("offset", "geodetic")


@dataclass(frozen=True, slots=True)
class MapFrameConfig:
    """Map ENU frame relative to PX4's local frame (see planner.frames.MapFrame).

    alignment : "offset" (default): the map origin is ``offset_enu_m`` in PX4's local frame,
        its axes turned by ``yaw_deg``. "geodetic": the map origin is a point on the Earth
        (``map_origin_lat_lon_alt``, or when that is empty the ``map/origin`` zenoh key the
        map source publishes), placed in PX4's local frame through PX4's HOME_POSITION
        (latitude, longitude, altitude AMSL and local position) before anything is armed.
    offset_enu_m : position of the map origin in PX4's local frame, ENU axes, metres.
    yaw_deg : rotation of the map axes relative to local ENU (east, north), counter-clockwise,
        degrees (with "geodetic" and an origin from zenoh, the message's yaw_deg is used).
    map_origin_lat_lon_alt : [latitude deg, longitude deg, altitude m AMSL] of the map origin
        (geodetic only; empty = from zenoh).
    """

    alignment: str = "offset"
    offset_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_deg: float = 0.0
    map_origin_lat_lon_alt: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if len(self.offset_enu_m) != 3:
            raise ConfigError(
                f"vehicle.frame.offset_enu_m needs 3 numbers, got {self.offset_enu_m}"
            )
        if self.alignment not in ALIGNMENTS:
            raise ConfigError(
                f"vehicle.frame.alignment must be one of {ALIGNMENTS}, got {self.alignment!r}"
            )
        o = self.map_origin_lat_lon_alt
        if o:
            if len(o) != 3 or not all(math.isfinite(float(x)) for x in o):
                raise ConfigError(
                    f"vehicle.frame.map_origin_lat_lon_alt needs [lat_deg, lon_deg, alt_m], got {list(o)}"
                )
            if not (-90 <= o[0] <= 90 and -180 <= o[1] <= 180 and -500 <= o[2] <= 10_000):
                raise ConfigError(
                    f"vehicle.frame.map_origin_lat_lon_alt {list(o)}: latitude -90..90, "
                    "longitude -180..180, altitude -500..10000 m AMSL"
                )
            if self.alignment != "geodetic":
                raise ConfigError(
                    'vehicle.frame.map_origin_lat_lon_alt is used only with alignment = "geodetic"'
                )
        if self.alignment == "geodetic" and any(x != 0.0 for x in self.offset_enu_m):
            raise ConfigError(
                'vehicle.frame.offset_enu_m must stay [0, 0, 0] with alignment = "geodetic" '
                "(the offset comes from the map origin and PX4's home)"
            )

    def map_frame(self) -> MapFrame:
        return MapFrame(
            offset_enu_m=np.asarray(self.offset_enu_m, dtype=np.float64),
            yaw_rad=math.radians(self.yaw_deg),
        )


@dataclass(frozen=True, slots=True)
class VehicleConfig:
    """The MAVSDK link to PX4 and the takeoff."""

    address: str = "udpin://0.0.0.0:14540"
    connect_timeout_s: float = 60.0  # wait for an autopilot heartbeat
    health_timeout_s: float = 60.0  # wait for local/global position and home
    command_timeout_s: float = 5.0  # every MAVSDK call (arm, takeoff, mode changes)
    link_timeout_s: float = 1.5  # no telemetry for this long = link lost
    takeoff_altitude_m: float = 3.0  # above home
    takeoff_timeout_s: float = 30.0
    takeoff_reached_fraction: float = 0.9  # airborne once this fraction of the altitude is reached
    airborne_altitude_m: float = 0.5  # above home: on restart, counts as already flying
    frame: MapFrameConfig = field(default_factory=MapFrameConfig)

    def __post_init__(self) -> None:
        _positive(
            "vehicle",
            connect_timeout_s=self.connect_timeout_s,
            health_timeout_s=self.health_timeout_s,
            command_timeout_s=self.command_timeout_s,
            link_timeout_s=self.link_timeout_s,
            takeoff_altitude_m=self.takeoff_altitude_m,
            takeoff_timeout_s=self.takeoff_timeout_s,
            takeoff_reached_fraction=self.takeoff_reached_fraction,
        )
        if "://" not in self.address:
            raise ConfigError(
                f"vehicle.address {self.address!r} is not a MAVSDK URL like udpin://0.0.0.0:14540"
            )
        scheme, _, rest = self.address.partition("://")
        if scheme in ("udp", "udpin", "udpout", "tcp", "tcpin", "tcpout"):
            bad = _port_ok(rest)
            if bad is None and rest.rpartition(":")[2] == "0":
                bad = "port 0 is not allowed (allowed: 1..65535)"
            if bad:
                raise ConfigError(
                    f"vehicle.address {self.address!r}: {bad}; e.g. udpin://127.0.0.1:14540"
                )
        elif scheme != "serial":
            raise ConfigError(
                f"vehicle.address {self.address!r}: unknown scheme {scheme!r}; allowed: udpin, "
                "udpout, tcpin, tcpout, serial (e.g. serial:///dev/ttyACM0:921600)"
            )


@dataclass(frozen=True, slots=True)
class OffboardConfig:
    """The setpoint stream."""

    setpoint_rate_hz: float = 50.0
    prestream_s: float = (
        0.5  # stream setpoints this long before asking for OFFBOARD (PX4 needs > 2 Hz)
    )
    mode_confirm_timeout_s: float = 3.0  # wait for the heartbeat to show OFFBOARD after start()
    resume_after_link_loss: bool = True
    link_resume_modes: tuple[str, ...] = DEFAULT_LINK_RESUME_MODES

    def __post_init__(self) -> None:
        _positive(
            "offboard",
            setpoint_rate_hz=self.setpoint_rate_hz,
            prestream_s=self.prestream_s,
            mode_confirm_timeout_s=self.mode_confirm_timeout_s,
        )
        if not MIN_SETPOINT_RATE_HZ < self.setpoint_rate_hz <= MAX_SETPOINT_RATE_HZ:
            raise ConfigError(
                f"offboard.setpoint_rate_hz = {self.setpoint_rate_hz:g}; allowed: more than "
                f"{MIN_SETPOINT_RATE_HZ:g} (PX4 leaves OFFBOARD below it) up to {MAX_SETPOINT_RATE_HZ:g}"
            )
        unknown = [m for m in self.link_resume_modes if m not in FLIGHT_MODE_NAMES]
        if unknown:
            raise ConfigError(
                f"offboard.link_resume_modes: unknown flight mode(s) {unknown}; allowed: "
                f"{list(FLIGHT_MODE_NAMES)}"
            )

    @property
    def period_s(self) -> float:
        return 1.0 / self.setpoint_rate_hz


@dataclass(frozen=True, slots=True)
class SafetyConfig:
    """Geofence, limits and failsafes. Altitudes are metres above home."""

    geofence_radius_m: float = 60.0
    min_altitude_m: float = 1.5
    max_altitude_m: float = 20.0
    geofence_margin_m: float = (
        1.0  # setpoints stay this far inside the fence (room for tracking overshoot)
    )
    max_speed_m_s: float = 5.0  # clamps velocity feed-forward and position-setpoint jumps
    max_accel_m_s2: float = 5.0  # clamps acceleration feed-forward
    target_lost_timeout_s: float = 1.5  # T_lost: no actor observation for this long -> hold
    hold_distance_m: float = (
        5.0  # while the target is lost, hold at least this far from its last position
    )
    planner_stall_timeout_s: float = (
        5.0  # planner thread silent this long = unhealthy (watchdog stops)
    )
    stop_action: str = "hold"  # on shutdown or end of mission: "hold" or "land"
    shutdown_timeout_s: float = 1.5  # the stop action must be acknowledged within this

    def __post_init__(self) -> None:
        _positive(
            "safety",
            geofence_radius_m=self.geofence_radius_m,
            max_speed_m_s=self.max_speed_m_s,
            max_accel_m_s2=self.max_accel_m_s2,
            target_lost_timeout_s=self.target_lost_timeout_s,
            hold_distance_m=self.hold_distance_m,
            planner_stall_timeout_s=self.planner_stall_timeout_s,
            shutdown_timeout_s=self.shutdown_timeout_s,
        )
        _at_most(
            "safety",
            VEHICLE_MAX_SPEED_M_S,
            "PX4's MPC_XY_VEL_MAX range",
            max_speed_m_s=self.max_speed_m_s,
        )
        _at_most(
            "safety",
            VEHICLE_MAX_ACCEL_M_S2,
            "PX4's MPC_ACC_HOR_MAX range",
            max_accel_m_s2=self.max_accel_m_s2,
        )
        _at_most(
            "safety",
            VEHICLE_MAX_DISTANCE_M,
            "PX4's GF_MAX_HOR_DIST / GF_MAX_VER_DIST range",
            geofence_radius_m=self.geofence_radius_m,
            max_altitude_m=self.max_altitude_m,
            hold_distance_m=self.hold_distance_m,
        )
        if not self.max_altitude_m > self.min_altitude_m:
            raise ConfigError(
                f"safety.max_altitude_m ({self.max_altitude_m}) must exceed safety.min_altitude_m ({self.min_altitude_m})"
            )
        m = self.geofence_margin_m
        if not (
            0 <= m < self.geofence_radius_m and self.max_altitude_m - self.min_altitude_m > 2 * m
        ):
            raise ConfigError(
                f"safety.geofence_margin_m ({m}) must be >= 0 and leave room inside the fence "
                f"(radius {self.geofence_radius_m} m, altitude band {self.min_altitude_m}..{self.max_altitude_m} m)"
            )
        if self.stop_action not in STOP_ACTIONS:
            raise ConfigError(
                f"safety.stop_action must be one of {STOP_ACTIONS}, got {self.stop_action!r}"
            )


@dataclass(frozen=True, slots=True)
class ServiceConfig:
    """The planner thread and status reporting."""

    planner_rate_hz: float = (
        10.0  # planner.step() at most this often (it decides whether to replan)
    )
    status_rate_hz: float = 2.0  # status messages on the status key
    supervisor_rate_hz: float = 20.0  # failsafe checks
    mission_duration_s: float = (
        0.0  # stop (stop_action) after this long in OFFBOARD; 0 = run until told
    )
    gil_switch_interval_s: float = (
        0.001  # sys.setswitchinterval: how long the planner thread may hold the GIL
    )
    planner_thread_nice: int = (
        10  # the planner thread's nice increment (Linux): the setpoint loop runs first
    )
    warm_up: bool = True  # compile/load every planner kernel before arming (service.warmup)

    def __post_init__(self) -> None:
        _positive(
            "service",
            planner_rate_hz=self.planner_rate_hz,
            status_rate_hz=self.status_rate_hz,
            supervisor_rate_hz=self.supervisor_rate_hz,
            gil_switch_interval_s=self.gil_switch_interval_s,
        )
        if not 0 <= self.planner_thread_nice <= 19:
            raise ConfigError(
                f"service.planner_thread_nice must be in 0..19, got {self.planner_thread_nice}"
            )
        if self.mission_duration_s < 0:
            raise ConfigError(
                f"service.mission_duration_s must be >= 0, got {self.mission_duration_s}"
            )


@dataclass(frozen=True, slots=True)
class DarhpConfig:
    """Everything ``darhp run`` needs, one tree."""

    planner: PlannerConfig = field(default_factory=PlannerConfig)
    comms: CommsConfig = field(default_factory=CommsConfig)
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    offboard: OffboardConfig = field(default_factory=OffboardConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    service: ServiceConfig = field(default_factory=ServiceConfig)

    def __post_init__(self) -> None:
        # the planner may not plan faster than any vehicle can fly (the streamer clamps to
        # safety.max_speed_m_s; beyond the vehicle's range that is a mistake)
        sm = self.planner.smoothing
        _at_most(
            "planner.smoothing",
            VEHICLE_MAX_SPEED_M_S,
            "PX4's MPC_XY_VEL_MAX range",
            v_max_m_s=sm.v_max_m_s,
        )
        _at_most(
            "planner.smoothing",
            VEHICLE_MAX_ACCEL_M_S2,
            "PX4's MPC_ACC_HOR_MAX range",
            a_max_m_s2=sm.a_max_m_s2,
        )
        _at_most(
            "planner",
            VEHICLE_MAX_SPEED_M_S,
            "PX4's MPC_XY_VEL_MAX range",
            catch_up_speed_m_s=self.planner.catch_up_speed_m_s,
        )
        _at_most(
            "planner.view_sphere",
            VEHICLE_MAX_DISTANCE_M,
            "the geofence's range",
            r_d_m=self.planner.view_sphere.r_d_m,
        )
        # The streamer clamps every setpoint to [safety], so the planner's limits are derived
        # from it: a planner speed, acceleration or catch-up speed above the safety limit is
        # capped to it (a lower one is kept). Lowering safety.max_speed_m_s for a cautious
        # flight thereby slows the plans too, instead of clamping plans made for more.
        sf = self.safety
        capped = dataclasses.replace(
            sm,
            v_max_m_s=None if sm.v_max_m_s is None else min(sm.v_max_m_s, sf.max_speed_m_s),
            a_max_m_s2=None if sm.a_max_m_s2 is None else min(sm.a_max_m_s2, sf.max_accel_m_s2),
        )
        planner = dataclasses.replace(
            self.planner,
            smoothing=capped,
            catch_up_speed_m_s=min(self.planner.catch_up_speed_m_s, sf.max_speed_m_s),
        )
        if planner != self.planner:
            object.__setattr__(self, "planner", planner)


def load_config(path: str | Path | None = None) -> DarhpConfig:
    """Read the TOML file at ``path`` (defaults for every missing key; None = all defaults).

    Raises
    ------
    ConfigError
        Unknown key, wrong type or out-of-range value (the message names the key).
    FileNotFoundError
        If ``path`` does not exist.
    """
    if path is None:
        return DarhpConfig()
    p = Path(path)
    with p.open("rb") as f:
        try:
            data = tomllib.load(f)
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{p}: not valid TOML: {e}") from e
    try:
        return from_mapping(DarhpConfig, data)
    except ConfigError as e:
        raise ConfigError(f"{p}: {e}") from e
