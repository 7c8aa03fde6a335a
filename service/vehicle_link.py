"""The MAVSDK adapter: the only module that talks to MAVSDK and the only place degrees appear.

Everything crossing this boundary is NED (PX4's local frame, metres, m/s, m/s^2) with
angles in radians; conversion to the map's ENU frame happens in ``service.setpoints``
through ``planner.frames.MapFrame``. Telemetry arrives through MAVSDK's async generators
(one task each, started by ``VehicleLink.run_telemetry``) into ``VehicleTelemetry``,
whose fields are replaced whole (never mutated) so the planner thread can read them
without a lock. Every MAVSDK await has a timeout.

Setpoints go through MAVSDK's synchronous ``Offboard`` plugin, called directly from the
event loop: setting a setpoint only queues a MAVLink message (microseconds), while the
asyncio wrapper would hop through a thread-pool worker on every tick -- two extra thread
wake-ups that show up as setpoint jitter when the planner thread and other processes
compete for the CPU. Everything else (commands with acks, telemetry) uses the asyncio API.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import math
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
from mavsdk.asyncio import ComponentType, Configuration, MavsdkError, System
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import (
    AccelerationNed,
    OffboardError,
    PositionNedYaw,
    VelocityNedYaw,
)
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync
from mavsdk.enums import ForwardingOption
from mavsdk.mavsdk import Mavsdk
from mavsdk.plugins.offboard import Offboard

from .aio import with_timeout
from .config import VehicleConfig
from .errors import VehicleError, VehicleTimeout

log = logging.getLogger(__name__)
T = TypeVar("T")
HOME_MOVED_M = 0.5  # a HOME_POSITION this far (horizontally) from the kept one is a new home

__all__ = [
    "FlightMode",
    "GlobalPosition",
    "Home",
    "Kinematics",
    "LandedState",
    "NedSetpoint",
    "VehicleLink",
    "VehicleTelemetry",
]


@dataclass(frozen=True, slots=True)
class NedSetpoint:
    """One offboard setpoint in PX4's local NED frame.

    Attributes
    ----------
    p_ned_m : (3,) position, metres.
    v_ned_m_s : (3,) velocity feed-forward, m/s.
    a_ned_m_s2 : (3,) acceleration feed-forward, m/s^2.
    yaw_ned_rad : heading, clockwise from north, radians.
    """

    p_ned_m: np.ndarray
    v_ned_m_s: np.ndarray
    a_ned_m_s2: np.ndarray
    yaw_ned_rad: float


@dataclass(frozen=True, slots=True)
class Kinematics:
    """Vehicle position/velocity in local NED with its monotonic receipt time."""

    p_ned_m: np.ndarray  # (3,)
    v_ned_m_s: np.ndarray  # (3,)
    stamp_s: float  # time.monotonic() at receipt


@dataclass(frozen=True, slots=True)
class Home:
    """PX4's home from HOME_POSITION: local NED (metres) and geodetic position.

    ``lat_deg``/``lon_deg``/``alt_amsl_m`` are NaN when the autopilot did not fill them.
    ``stamp_s`` is the monotonic receipt time of the message that set it.
    """

    p_ned_m: np.ndarray  # (3,)
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    stamp_s: float

    @property
    def has_global(self) -> bool:
        return all(math.isfinite(x) for x in (self.lat_deg, self.lon_deg, self.alt_amsl_m))


@dataclass(frozen=True, slots=True)
class GlobalPosition:
    """The vehicle's geodetic position (GLOBAL_POSITION_INT), degrees and metres AMSL."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    relative_altitude_m: float


def yaw_from_quaternion_ned(w: float, x: float, y: float, z: float) -> float:
    """Heading (rad, clockwise from north) of an FRD body -> NED quaternion."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


class VehicleTelemetry:
    """Latest telemetry values, each replaced whole when a new message arrives.

    All times are ``time.monotonic()`` seconds. ``None`` means never received.
    """

    def __init__(self) -> None:
        self.kinematics: Kinematics | None = None
        self.yaw_ned_rad: float | None = None
        self.flight_mode: FlightMode | None = None
        self.flight_mode_stamp_s: float = -math.inf
        self.armed: bool | None = None
        self.in_air: bool | None = None
        self.landed_state: LandedState | None = None
        self.relative_altitude_m: float | None = None
        self.health_ok: bool = False  # local + global position and home OK
        self.health_text: str = "no health report yet"
        self.home_position: Home | None = (
            None  # the latest HOME_POSITION with a finite local position
        )
        self.home_updates = 0  # HOME_POSITION messages that moved home horizontally (a new home)
        self.latest_home: Home | None = (
            None  # the last HOME_POSITION as sent (its altitude wanders in flight)
        )
        self.home_altitude_spread_m = (
            0.0  # largest altitude difference of a HOME_POSITION from the kept home
        )
        self.global_position: GlobalPosition | None = None
        self.connected: bool = False  # MAVSDK's heartbeat-based connection state (not telemetry)
        self.last_rx_s: float = -math.inf  # any telemetry
        self.messages = 0

    def touch(self) -> None:
        self.last_rx_s = time.monotonic()
        self.messages += 1

    def age_s(self) -> float:
        """Seconds since any telemetry arrived (inf if none)."""
        return time.monotonic() - self.last_rx_s

    def home(self) -> Home | None:
        """PX4's home from HOME_POSITION (None until one with a local position arrived).

        There is no fallback: a point guessed from the vehicle's position is exact only on
        the ground, and after a restart in the air it put the geofence 11.6 m off.
        """
        return self.home_position

    @property
    def home_ned_m(self) -> np.ndarray | None:
        h = self.home_position
        return None if h is None else h.p_ned_m

    def altitude_above_home_m(self) -> float | None:
        home = self.home_position
        k = self.kinematics
        if home is None or k is None:
            return self.relative_altitude_m
        return float(home.p_ned_m[2] - k.p_ned_m[2])


class VehicleLink:
    """A MAVSDK connection to one PX4 autopilot, as a companion computer.

    Parameters
    ----------
    cfg : VehicleConfig (address, timeouts).

    Use as ``async with VehicleLink(cfg) as link: await link.connect(); ...`` and run
    ``link.run_telemetry()`` as a task for as long as the link is used.
    """

    def __init__(self, cfg: VehicleConfig) -> None:
        self.cfg = cfg
        self.telemetry = VehicleTelemetry()
        self._mavsdk: Mavsdk | None = None
        self._system: Any = None
        self._raw_system: Any = None  # MAVSDK's synchronous System (the Offboard plugin's)
        self._tel: TelemetryAsync | None = None
        self._action: ActionAsync | None = None
        self._offboard: Offboard | None = None  # one plugin instance for setpoints, start and stop
        self._param: ParamAsync | None = None
        self.offboard_releases = 0
        self.setpoints_sent = 0
        self.setpoint_errors = 0

    async def __aenter__(self) -> VehicleLink:
        config = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        self._mavsdk = Mavsdk(config)
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self._mavsdk is not None:
            self._mavsdk.destroy()
            self._mavsdk = None

    # ------------------------------------------------------------------ connection
    async def _first_autopilot(self, timeout_s: float) -> Any:
        """MAVSDK's first_autopilot_async bridged into the loop (cancellable)."""
        assert self._mavsdk is not None
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[Any] = loop.create_future()

        def settle(raw: Any) -> None:
            if not fut.done():
                fut.set_result(raw)

        def on_result(raw: Any) -> None:  # MAVSDK's callback thread
            loop.call_soon_threadsafe(settle, raw)

        handle = self._mavsdk.first_autopilot_async(timeout_s, on_result)
        try:
            return await fut
        finally:
            self._mavsdk.cancel_first_autopilot(handle)

    async def connect(self) -> None:
        """Open the configured connection and wait for an autopilot.

        Raises
        ------
        VehicleError
            The address could not be opened.
        VehicleTimeout
            No autopilot heartbeat within ``connect_timeout_s``.
        """
        assert self._mavsdk is not None, "use VehicleLink as an async context manager"
        log.info(
            "connecting to the vehicle at %s (waiting up to %.0f s for an autopilot)",
            self.cfg.address,
            self.cfg.connect_timeout_s,
        )
        try:
            await with_timeout(
                asyncio.to_thread(
                    self._mavsdk.add_any_connection_with_handle_and_forwarding,
                    self.cfg.address,
                    ForwardingOption.OFF,
                ),
                self.cfg.command_timeout_s,
            )
        except (ConnectionError, MavsdkError) as e:
            raise VehicleError(f"cannot open MAVLink connection {self.cfg.address}: {e}") from e
        except TimeoutError as e:
            raise VehicleTimeout(f"opening MAVLink connection {self.cfg.address} timed out") from e
        raw = await self._first_autopilot(self.cfg.connect_timeout_s)
        if raw is None:
            raise VehicleTimeout(
                f"no autopilot heartbeat on {self.cfg.address} within {self.cfg.connect_timeout_s:.0f} s "
                "(is PX4 running and sending to this address?)"
            )
        system = System(raw)
        self._system = system
        self._raw_system = raw
        self._tel = TelemetryAsync(system)
        self._action = ActionAsync(system)
        self._offboard = Offboard(raw)
        self._param = ParamAsync(system)
        self.telemetry.connected = True
        self.telemetry.touch()
        log.info("autopilot found on %s", self.cfg.address)
        await self._lower_telemetry_rates()

    async def _lower_telemetry_rates(self) -> None:
        """Ask for the streams the service reads at the rates it needs (fewer loop wake-ups).

        Best effort: an autopilot that refuses keeps its own rates.
        """
        assert self._tel is not None
        tel = self._tel
        for what, call in (
            ("position", lambda: tel.set_rate_position(5.0)),
            ("attitude", lambda: tel.set_rate_attitude_quaternion(10.0)),
        ):
            try:
                await self._call(f"set {what} rate", call, 2.0)
            except VehicleError as e:
                log.info("keeping the autopilot's %s rate: %s", what, e)

    # ------------------------------------------------------------------ telemetry
    async def run_telemetry(self) -> None:
        """Consume MAVSDK's telemetry generators until cancelled (one task per stream)."""
        assert self._tel is not None and self._system is not None, "connect() first"
        tel = self._tel
        t = self.telemetry
        async with asyncio.TaskGroup() as tg:
            tg.create_task(
                self._consume(tel.subscribe_position_velocity_ned(), self._on_pv), name="tel-pv"
            )
            tg.create_task(
                self._consume(tel.subscribe_attitude_quaternion(), self._on_quat), name="tel-att"
            )
            tg.create_task(
                self._consume(tel.subscribe_flight_mode(), self._on_mode), name="tel-mode"
            )
            tg.create_task(
                self._consume(tel.subscribe_armed(), lambda v: setattr(t, "armed", bool(v))),
                name="tel-armed",
            )
            tg.create_task(
                self._consume(tel.subscribe_in_air(), lambda v: setattr(t, "in_air", bool(v))),
                name="tel-inair",
            )
            tg.create_task(
                self._consume(
                    tel.subscribe_landed_state(), lambda v: setattr(t, "landed_state", v)
                ),
                name="tel-landed",
            )
            tg.create_task(
                self._consume(tel.subscribe_position(), self._on_position), name="tel-pos"
            )
            tg.create_task(
                self._consume(tel.subscribe_health(), self._on_health), name="tel-health"
            )
            tg.create_task(self._consume(tel.subscribe_home(), self._on_home), name="tel-home")
            tg.create_task(
                self._consume(
                    self._system.is_connected_state(), self._on_connected, telemetry=False
                ),
                name="tel-conn",
            )

    async def _consume(
        self, gen: AsyncIterator[Any], handler: Callable[[Any], None], *, telemetry: bool = True
    ) -> None:
        """Feed ``handler`` every value of ``gen``; values of a telemetry stream also count as
        'the link is alive'. MAVSDK's connection state is not telemetry: it changes to False
        when heartbeats stop, and counting that value made a lost link look back."""
        async for value in gen:
            if telemetry:
                self.telemetry.touch()
            handler(value)

    def _on_pv(self, pv: Any) -> None:
        p, v = pv.position, pv.velocity
        self.telemetry.kinematics = Kinematics(
            np.array([p.north_m, p.east_m, p.down_m], dtype=np.float64),
            np.array([v.north_m_s, v.east_m_s, v.down_m_s], dtype=np.float64),
            time.monotonic(),
        )

    def _on_quat(self, q: Any) -> None:
        if all(math.isfinite(c) for c in (q.w, q.x, q.y, q.z)):
            self.telemetry.yaw_ned_rad = yaw_from_quaternion_ned(q.w, q.x, q.y, q.z)

    def _on_mode(self, mode: Any) -> None:
        t = self.telemetry
        if mode != t.flight_mode:
            log.info("vehicle flight mode: %s", getattr(mode, "name", mode))
        t.flight_mode = mode
        t.flight_mode_stamp_s = time.monotonic()

    def _on_position(self, pos: Any) -> None:
        self.telemetry.relative_altitude_m = float(pos.relative_altitude_m)
        g = GlobalPosition(
            float(pos.latitude_deg),
            float(pos.longitude_deg),
            float(pos.absolute_altitude_m),
            float(pos.relative_altitude_m),
        )
        if math.isfinite(g.lat_deg) and math.isfinite(g.lon_deg) and math.isfinite(g.alt_amsl_m):
            self.telemetry.global_position = g

    def _on_health(self, h: Any) -> None:
        missing = [
            name
            for name, ok in (
                ("local position", h.is_local_position_ok),
                ("global position", h.is_global_position_ok),
                ("home position", h.is_home_position_ok),
            )
            if not ok
        ]
        self.telemetry.health_ok = not missing
        self.telemetry.health_text = "ok" if not missing else "waiting for " + ", ".join(missing)

    def _on_home(self, home: Any) -> None:
        """A HOME_POSITION. Home counts as moved when it moved horizontally by more than
        ``HOME_MOVED_M`` (a new home: re-armed elsewhere, DO_SET_HOME). Its altitude alone
        does not: in flight PX4 SITL re-sent home every 2 s with the altitude wandering by up
        to 2.2 m (local down and AMSL moving together), which re-centred the fence's altitude
        band 9 times in 40 s and clipped half the setpoints to its floor."""
        p = np.array([home.local_north_m, home.local_east_m, home.local_down_m], dtype=np.float64)
        if not np.all(np.isfinite(p)):
            return
        t = self.telemetry
        prev = t.home_position
        new = Home(
            p,
            float(home.latitude_deg),
            float(home.longitude_deg),
            float(home.absolute_altitude_m),
            time.monotonic(),
        )
        t.latest_home = new
        if prev is None:
            t.home_position = new
            return
        dz = abs(float(prev.p_ned_m[2] - p[2]))
        t.home_altitude_spread_m = max(t.home_altitude_spread_m, dz)
        moved = float(np.hypot(*(prev.p_ned_m[:2] - p[:2])))
        if moved > HOME_MOVED_M:
            t.home_updates += 1
            log.info("PX4 moved home by %.2f m to local NED %s", moved, np.round(p, 2).tolist())
            t.home_position = new
        elif not prev.has_global and new.has_global:
            t.home_position = Home(
                prev.p_ned_m, new.lat_deg, new.lon_deg, new.alt_amsl_m, prev.stamp_s
            )

    def _on_connected(self, connected: Any) -> None:
        if bool(connected) != self.telemetry.connected:
            log.warning("MAVLink link %s", "back" if connected else "lost (no heartbeat)")
        self.telemetry.connected = bool(connected)

    # ------------------------------------------------------------------ commands
    async def _call(
        self, what: str, make: Callable[[], Awaitable[T]], timeout_s: float | None = None
    ) -> T:
        timeout = self.cfg.command_timeout_s if timeout_s is None else timeout_s
        try:
            return await with_timeout(make(), timeout)
        except TimeoutError as e:
            raise VehicleTimeout(f"{what}: no answer within {timeout:.1f} s") from e
        except MavsdkError as e:
            raise VehicleError(f"{what} failed: {e}") from e

    def _plugins(self) -> tuple[ActionAsync, Offboard]:
        if self._action is None or self._offboard is None:
            raise VehicleError("not connected to a vehicle")
        return self._action, self._offboard

    async def set_takeoff_altitude(self, altitude_m: float) -> None:
        action, _ = self._plugins()
        await self._call(
            "set takeoff altitude", lambda: action.set_takeoff_altitude(float(altitude_m))
        )

    async def arm(self) -> None:
        action, _ = self._plugins()
        await self._call("arm", action.arm)

    async def takeoff(self) -> None:
        action, _ = self._plugins()
        await self._call("takeoff", action.takeoff)

    async def hold(self, timeout_s: float | None = None) -> None:
        action, _ = self._plugins()
        await self._call("hold", action.hold, timeout_s)

    async def land(self, timeout_s: float | None = None) -> None:
        action, _ = self._plugins()
        await self._call("land", action.land, timeout_s)

    async def start_offboard(self) -> None:
        _, offboard = self._plugins()
        await self._call("start offboard", lambda: asyncio.to_thread(offboard.start))

    def release_offboard(self) -> None:
        """End MAVSDK's own re-sending of the last setpoint without a mode command.

        Once a setpoint is set, MAVSDK re-sends it at 20 Hz until ``offboard.stop()`` (which
        commands HOLD: it would fight a pilot who took over) or, for a vehicle whose heartbeat
        shows another mode, 3 s after the start; with the link down it never stops. Destroying
        the Offboard plugin instance ends it (its deinit stops the timer) and sends nothing;
        a new instance takes the next setpoint. On a real PX4: offboard_control_mode fell
        from 20 Hz to 0 and PX4 took its offboard-loss action 1 s later.
        """
        offboard = self._offboard
        if offboard is None or self._raw_system is None:
            return
        self._offboard = Offboard(self._raw_system)
        offboard.destroy()
        self.offboard_releases += 1
        log.info("offboard setpoints released (MAVSDK no longer re-sends the last one)")

    async def read_params(
        self,
        int_names: tuple[str, ...],
        float_names: tuple[str, ...] = (),
        timeout_s: float | None = None,
    ) -> dict[str, float]:
        """PX4 parameters by name (missing or unreadable ones are left out and logged)."""
        if self._param is None:
            raise VehicleError("not connected to a vehicle")
        param = self._param
        out: dict[str, float] = {}
        getters: list[tuple[str, Callable[[str], Awaitable[float]]]] = [
            (n, param.get_param_int) for n in int_names
        ] + [(n, param.get_param_float) for n in float_names]
        for name, getter in getters:
            try:
                out[name] = float(
                    await self._call(
                        f"read parameter {name}", functools.partial(getter, name), timeout_s
                    )
                )
            except VehicleError as e:
                log.info("parameter %s not read: %s", name, e)
        return out

    async def stop_offboard(self, timeout_s: float | None = None) -> None:
        """Leave OFFBOARD; PX4 goes to HOLD (AUTO.LOITER)."""
        _, offboard = self._plugins()
        await self._call("stop offboard", lambda: asyncio.to_thread(offboard.stop), timeout_s)

    def send_setpoint(self, sp: NedSetpoint) -> bool:
        """Send one position + velocity + acceleration + yaw setpoint (radians -> degrees here).

        Synchronous and non-blocking (MAVSDK queues the message). Returns False (and
        counts) when MAVSDK refuses it; never raises for that.
        """
        offboard = self._offboard
        if offboard is None:
            raise VehicleError("not connected to a vehicle")
        yaw_deg = math.degrees(sp.yaw_ned_rad)
        p, v, a = sp.p_ned_m, sp.v_ned_m_s, sp.a_ned_m_s2
        pos = PositionNedYaw(float(p[0]), float(p[1]), float(p[2]), yaw_deg)
        vel = VelocityNedYaw(float(v[0]), float(v[1]), float(v[2]), yaw_deg)
        acc = AccelerationNed(float(a[0]), float(a[1]), float(a[2]))
        try:
            offboard.set_position_velocity_acceleration_ned(pos, vel, acc)
        except OffboardError as e:
            self.setpoint_errors += 1
            if self.setpoint_errors in (1, 10, 100) or self.setpoint_errors % 1000 == 0:
                log.warning("setpoint not sent (%d so far): %s", self.setpoint_errors, e)
            return False
        self.setpoints_sent += 1
        return True
