"""MAVLink 2 over UDP in front of a :class:`~sim.vehicle.px4.SimVehicle`, the way PX4 SITL talks.

Wire behaviour imitated (see sim/README.md for the sources and NOTES.md observations):

- Binds UDP ``bind_port`` (14580) and sends to ``target`` (127.0.0.1:14540) until a packet
  arrives; from then on it replies to the source of the latest packet (one remote, like PX4).
- HEARTBEAT sysid 1 compid 1, MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, PX4 custom modes, base_mode
  with CUSTOM_MODE_ENABLED (+ SAFETY_ARMED), system_status 0/3/4/5 as PX4.
- Streams at PX4's onboard-link rates (wall clock): ATTITUDE 100 Hz, GLOBAL_POSITION_INT and
  ATTITUDE_QUATERNION 50 Hz, LOCAL_POSITION_NED 30 Hz, POSITION_TARGET_LOCAL_NED and VFR_HUD
  10 Hz, SYS_STATUS, EXTENDED_SYS_STATE and GPS_RAW_INT 5 Hz, HEARTBEAT 1 Hz, HOME_POSITION
  0.5 Hz; SET_MESSAGE_INTERVAL changes them.
- COMMAND_LONG / COMMAND_INT -> COMMAND_ACK; DO_SET_MODE gets two acks (ACCEPTED from the
  receiver, then the commander's verdict); unknown commands -> UNSUPPORTED.
- SET_POSITION_TARGET_LOCAL_NED (LOCAL_NED, BODY_NED) and SET_POSITION_TARGET_GLOBAL_INT with
  PX4's type_mask semantics; PING and TIMESYNC replies; a minimal parameter protocol.
- STATUSTEXT only to a link that sent a GCS-type HEARTBEAT in the last 2.5 s (unless
  ``statustext_to_all``).

One thread runs the receive loop, the simulation (stepped to wall time times ``speed_factor``)
and the streams. Every call into the vehicle from another thread goes through :attr:`lock`.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import select
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from .errors import VehicleConfigError
from .faults import LinkFaults, parse_count
from .params import SPECS, decode_param_value, encode_param_value
from .px4 import (
    CommandOutcome,
    FlightMode,
    LandedState,
    MainMode,
    MavResult,
    OffboardSetpoint,
    SimVehicle,
    mode_from_name,
)

log = logging.getLogger(__name__)

FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2 that skips checks (PX4 and MAVLink spec)
GCS_HEARTBEAT_TIMEOUT_S = 2.5

# Default stream rates (Hz) of PX4's onboard (14540) link, from NOTES.md observations.
DEFAULT_STREAM_RATES_HZ: dict[int, float] = {
    mavlink2.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink2.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
    mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT: 5.0,
    mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
    mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE: 100.0,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    mavlink2.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 10.0,
    mavlink2.MAVLINK_MSG_ID_VFR_HUD: 10.0,
    mavlink2.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
}

# type_mask bits of SET_POSITION_TARGET_* (MAVLink POSITION_TARGET_TYPEMASK).
_TM_X, _TM_Y, _TM_Z = 1, 2, 4
_TM_VX, _TM_VY, _TM_VZ = 8, 16, 32
_TM_AX, _TM_AY, _TM_AZ = 64, 128, 256
_TM_FORCE = 512
_TM_YAW, _TM_YAW_RATE = 1024, 2048


def _int_param(x: float, default: int = 0) -> int:
    """A command parameter as an integer; NaN (MAVSDK's "unused") becomes ``default``."""
    return int(round(x)) if math.isfinite(x) else default


def base_mode_of(mode: FlightMode, armed: bool) -> int:
    """HEARTBEAT base_mode flags as PX4 sets them for a mode."""
    b = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if mode.main in (
        MainMode.MANUAL,
        MainMode.STABILIZED,
        MainMode.ALTCTL,
        MainMode.POSCTL,
        MainMode.ACRO,
    ):
        b |= mavlink2.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    if mode.main in (
        MainMode.STABILIZED,
        MainMode.ALTCTL,
        MainMode.POSCTL,
        MainMode.AUTO,
        MainMode.OFFBOARD,
    ):
        b |= mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED
    if mode.main in (MainMode.POSCTL, MainMode.AUTO):
        b |= mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
    if mode.main == MainMode.AUTO:
        b |= mavlink2.MAV_MODE_FLAG_AUTO_ENABLED
    if armed:
        b |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    return b


def setpoint_from_local_ned(msg, yaw_rad_now: float) -> OffboardSetpoint | None:
    """PX4's reading of a SET_POSITION_TARGET_LOCAL_NED: ignored fields become NaN.

    Frames: MAV_FRAME_LOCAL_NED (1) as is; MAV_FRAME_BODY_NED (8): velocity and acceleration
    rotated by the current heading (position stays local). Returns None for an unsupported
    frame or a force setpoint (PX4 does not support FORCE_SET).
    """
    tm = int(msg.type_mask)
    accel_used = (tm & (_TM_AX | _TM_AY | _TM_AZ)) != (_TM_AX | _TM_AY | _TM_AZ)
    if tm & _TM_FORCE and accel_used:
        return None
    if msg.coordinate_frame not in (mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_NED):
        return None

    def pick(value: float, bit: int) -> float:
        return math.nan if tm & bit else float(value)

    p = (pick(msg.x, _TM_X), pick(msg.y, _TM_Y), pick(msg.z, _TM_Z))
    v = np.array([pick(msg.vx, _TM_VX), pick(msg.vy, _TM_VY), pick(msg.vz, _TM_VZ)])
    a = np.array([pick(msg.afx, _TM_AX), pick(msg.afy, _TM_AY), pick(msg.afz, _TM_AZ)])
    if msg.coordinate_frame == mavlink2.MAV_FRAME_BODY_NED:
        c, s = math.cos(yaw_rad_now), math.sin(yaw_rad_now)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        v, a = rot @ v, rot @ a
    return OffboardSetpoint(
        p_ned_m=p,
        v_ned_m_s=(float(v[0]), float(v[1]), float(v[2])),
        a_ned_m_s2=(float(a[0]), float(a[1]), float(a[2])),
        yaw_rad=pick(msg.yaw, _TM_YAW),
        yaw_rate_rad_s=pick(msg.yaw_rate, _TM_YAW_RATE),
    )


@dataclass(slots=True)
class _Stream:
    rate_hz: float
    next_due_s: float = 0.0


@dataclass(slots=True)
class ServerCounters:
    """What the server saw and did (read under :attr:`MavlinkServer.lock`)."""

    rx_datagrams: int = 0
    rx_messages: int = 0
    rx_bad: int = 0
    tx_messages: int = 0
    tx_errors: int = 0
    commands: dict[int, int] = field(default_factory=dict)
    setpoints_rejected: int = 0
    unknown_params: int = 0

    def as_dict(self) -> dict:
        return {
            "rx_datagrams": self.rx_datagrams,
            "rx_messages": self.rx_messages,
            "rx_bad": self.rx_bad,
            "tx_messages": self.tx_messages,
            "tx_errors": self.tx_errors,
            "commands": {str(k): v for k, v in self.commands.items()},
            "setpoints_rejected": self.setpoints_rejected,
            "unknown_params": self.unknown_params,
        }


class MavlinkServer:
    """PX4-SITL-like MAVLink endpoint for a simulated vehicle.

    Parameters
    ----------
    vehicle : SimVehicle
        The vehicle; from now on touch it only under :attr:`lock`.
    bind_host, bind_port : str, int
        Local UDP address (PX4: 0.0.0.0:14580). Port 0 picks a free port (see :attr:`bound_port`).
    target : (host, port)
        Where to send before any client packet arrives (PX4: 127.0.0.1:14540).
    speed_factor : float
        Simulated seconds per wall-clock second.
    loop_hz : float
        Rate of the server loop (simulation is stepped at the vehicle's physics rate inside).
    control_port : int, optional
        Also listen for text fault commands on 127.0.0.1:control_port (see :mod:`.faults`).
    double_ack_set_mode : bool
        Send the receiver's ACCEPTED before the commander's verdict for DO_SET_MODE (PX4 2025).
    statustext_to_all : bool
        Send STATUSTEXT even to a link without a GCS heartbeat.
    fault_seed : int
        Seed of the drop decisions.
    home_delay_s : float
        Withhold HOME_POSITION for this long after the server starts (MAVSDK's health and
        position arrive first), as a real PX4 can: the service must wait for it.
    home_alt_wander_m : float
        In flight, each HOME_POSITION's altitude (local down and AMSL together) is off by a
        seeded normal error of this standard deviation, as PX4 SITL's wandered (std about
        0.6 m, range 2.2 m in 45 s); the horizontal position stays.
    """

    def __init__(
        self,
        vehicle: SimVehicle,
        *,
        bind_host: str = "0.0.0.0",
        bind_port: int = 14580,
        target: tuple[str, int] = ("127.0.0.1", 14540),
        speed_factor: float = 1.0,
        loop_hz: float = 200.0,
        control_port: int | None = None,
        double_ack_set_mode: bool = True,
        statustext_to_all: bool = False,
        fault_seed: int = 0,
        stream_rates_hz: dict[int, float] | None = None,
        home_delay_s: float = 0.0,
        home_alt_wander_m: float = 0.0,
    ) -> None:
        if not (math.isfinite(speed_factor) and speed_factor > 0):
            raise VehicleConfigError(f"speed_factor must be > 0, got {speed_factor}")
        self.vehicle = vehicle
        self.lock = threading.RLock()
        self.faults = LinkFaults(fault_seed)
        self.counters = ServerCounters()
        self.speed_factor = float(speed_factor)
        self.double_ack_set_mode = double_ack_set_mode
        self.statustext_to_all = statustext_to_all
        self.home_delay_s = float(
            home_delay_s
        )  # HOME_POSITION withheld this long after start (a late home)
        self.home_alt_wander_m = float(
            home_alt_wander_m
        )  # std of the in-flight home altitude (PX4 SITL: ~0.6)
        self._home_rng = np.random.default_rng([fault_seed, 12])
        self._period_s = 1.0 / loop_hz
        self._target = (target[0], int(target[1]))
        self._remote: tuple[str, int] = self._target
        self._mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self._parsers: dict[tuple[str, int], mavlink2.MAVLink] = {}
        rates = dict(DEFAULT_STREAM_RATES_HZ)
        rates.update(stream_rates_hz or {})
        self._streams = {mid: _Stream(r) for mid, r in rates.items()}
        self._default_rates = dict(rates)
        self._last_gcs_heartbeat_s = -math.inf
        self._text_cursor = 0
        self._home_sent: object = None
        self._statustext_id = 0
        self._rx_queue: list[tuple[float, bytes, tuple[str, int]]] = []
        self._tx_queue: list[tuple[float, bytes]] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._boot_wall_s = time.monotonic()

        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind((bind_host, int(bind_port)))
        self._sock.setblocking(False)
        self._ctl: socket.socket | None = None
        if control_port is not None:
            self._ctl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._ctl.bind(("127.0.0.1", int(control_port)))
            self._ctl.setblocking(False)

    # ------------------------------------------------------------------ lifecycle
    @property
    def boot_mono_s(self) -> float:
        """time.monotonic() when the server was made (its boot; ``home_delay_s`` counts from it)."""
        return self._boot_wall_s

    @property
    def bound_port(self) -> int:
        return int(self._sock.getsockname()[1])

    @property
    def control_port(self) -> int | None:
        return int(self._ctl.getsockname()[1]) if self._ctl is not None else None

    @property
    def remote(self) -> tuple[str, int]:
        """Where the server currently sends (the target, or the last client's source)."""
        return self._remote

    def start(self) -> MavlinkServer:
        """Run the loop in a daemon thread."""
        if self._thread is not None:
            raise RuntimeError("server already started")
        self._thread = threading.Thread(target=self.run, name="sim-vehicle-mavlink", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the loop and close the sockets."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        self._sock.close()
        if self._ctl is not None:
            self._ctl.close()

    def __enter__(self) -> MavlinkServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @contextlib.contextmanager
    def locked(self) -> Iterator[SimVehicle]:
        """``with server.locked() as vehicle:`` direct, thread-safe access to the vehicle."""
        with self.lock:
            yield self.vehicle

    def run(self) -> None:
        """The server loop; returns when :meth:`stop` is called."""
        last = time.monotonic()
        next_t = last
        while not self._stop.is_set():
            now = time.monotonic()
            with self.lock:
                self._receive_all(now)
                self._release_rx(now)
                dt = min(now - last, 0.25) * self.speed_factor
                last = now
                self.vehicle.step(dt)
                self._send_streams(now)
                if self.vehicle.home is not self._home_sent:  # PX4 publishes a new home at once
                    if self._send_message_by_id(mavlink2.MAVLINK_MSG_ID_HOME_POSITION, now):
                        self._home_sent = self.vehicle.home
                self._send_status_texts(now)
            self._release_tx(now)
            self._serve_control()
            next_t += self._period_s
            if next_t < now:
                next_t = now + self._period_s
            wait = next_t - time.monotonic()
            if wait > 0:
                socks = [self._sock] + ([self._ctl] if self._ctl is not None else [])
                try:
                    select.select(socks, [], [], wait)
                except (OSError, ValueError):  # socket closed by stop()
                    break

    # ------------------------------------------------------------------ fault helpers
    def kill_link(self, duration_s: float) -> None:
        """No datagram passes in either direction for ``duration_s`` (wall) seconds."""
        self.faults.kill_link(duration_s, time.monotonic())

    def set_drop(self, direction: str, probability: float) -> None:
        self.faults.set_drop(direction, probability)

    def set_delay(self, direction: str, delay_s: float) -> None:
        self.faults.set_delay(direction, delay_s)

    def deny_offboard(self, count: int = -1) -> None:
        with self.lock:
            self.vehicle.deny_offboard(count)

    def reject_arming(self, count: int = -1) -> None:
        with self.lock:
            self.vehicle.reject_arming(count)

    def set_gps_fix(self, ok: bool) -> None:
        with self.lock:
            self.vehicle.set_gps_fault(not ok)

    def pilot_mode_change(self, mode: FlightMode | str) -> None:
        with self.lock:
            self.vehicle.pilot_mode_change(mode_from_name(mode) if isinstance(mode, str) else mode)

    def clear_faults(self) -> None:
        self.faults.clear()
        with self.lock:
            self.vehicle.deny_offboard(0)
            self.vehicle.reject_arming(0)
            self.vehicle.set_gps_fault(False)

    def status(self) -> dict:
        """A JSON-able summary (state, faults, counters)."""
        with self.lock:
            s = self.vehicle.state
            return {
                "time_s": round(s.time_s, 3),
                "mode": s.mode.name,
                "user_mode": s.user_mode.name,
                "armed": s.armed,
                "landed_state": s.landed_state.name,
                "failsafe": s.failsafe,
                "gps_fix": s.gps_fix,
                "position_ned_m": [round(float(x), 3) for x in s.position_ned_m],
                "remote": list(self._remote),
                "faults": self.faults.describe(),
                "counters": self.counters.as_dict(),
            }

    def apply_control_command(self, line: str) -> str:
        """Apply one text command of the control protocol; returns the reply."""
        words = line.strip().split()
        if not words:
            return "error empty command"
        cmd, args = words[0].lower(), words[1:]
        try:
            if cmd == "drop" and len(args) == 2:
                self.set_drop(args[0], float(args[1]))
            elif cmd == "delay" and len(args) == 2:
                self.set_delay(args[0], float(args[1]))
            elif cmd == "kill" and len(args) == 1:
                self.kill_link(float(args[0]))
            elif cmd == "deny-offboard" and len(args) == 1:
                self.deny_offboard(parse_count(args[0]))
            elif cmd == "reject-arm" and len(args) == 1:
                self.reject_arming(parse_count(args[0]))
            elif cmd == "gps" and len(args) == 1 and args[0] in ("on", "off"):
                self.set_gps_fix(args[0] == "on")
            elif cmd == "mode" and len(args) == 1:
                self.pilot_mode_change(args[0])
            elif cmd == "param" and len(args) == 2:
                with self.lock:
                    self.vehicle.params.set(args[0].upper(), float(args[1]))
            elif cmd == "clear" and not args:
                self.clear_faults()
            elif cmd == "status" and not args:
                return "ok " + json.dumps(self.status())
            else:
                return f"error unknown command {line.strip()!r}"
        except (ValueError, KeyError) as exc:
            return f"error {exc}"
        return "ok"

    # ------------------------------------------------------------------ I/O
    def _serve_control(self) -> None:
        if self._ctl is None:
            return
        while True:
            try:
                data, addr = self._ctl.recvfrom(4096)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            reply = self.apply_control_command(data.decode("ascii", errors="replace"))
            log.info("control %r -> %s", data[:80], reply[:80])
            with contextlib.suppress(OSError):
                self._ctl.sendto(reply.encode(), addr)

    def _receive_all(self, now: float) -> None:
        while True:
            try:
                data, addr = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionRefusedError:  # ICMP from an earlier send to a closed port
                continue
            except OSError:
                return
            release = self.faults.decide("rx", now)
            if release is None:
                continue
            if release > now:
                self._rx_queue.append((release, data, addr))
            else:
                self._handle_datagram(data, addr)

    def _release_rx(self, now: float) -> None:
        if not self._rx_queue:
            return
        due = [q for q in self._rx_queue if q[0] <= now]
        self._rx_queue = [q for q in self._rx_queue if q[0] > now]
        for _, data, addr in due:
            self._handle_datagram(data, addr)

    def _release_tx(self, now: float) -> None:
        if not self._tx_queue:
            return
        due = [q for q in self._tx_queue if q[0] <= now]
        self._tx_queue = [q for q in self._tx_queue if q[0] > now]
        for _, buf in due:
            self._sendto(buf)

    def _sendto(self, buf: bytes) -> None:
        try:
            self._sock.sendto(buf, self._remote)
            self.counters.tx_messages += 1
        except OSError as exc:  # nobody listening yet, or the socket is closing
            self.counters.tx_errors += 1
            log.debug("send failed: %s", exc)

    def _send(self, msg) -> None:
        buf = msg.pack(self._mav)
        now = time.monotonic()
        release = self.faults.decide("tx", now)
        if release is None:
            return
        if release > now:
            self._tx_queue.append((release, buf))
        else:
            self._sendto(buf)

    def _handle_datagram(self, data: bytes, addr: tuple[str, int]) -> None:
        self.counters.rx_datagrams += 1
        parser = self._parsers.get(addr)
        if parser is None:
            if len(self._parsers) >= 16:  # bound the per-source parser state
                self._parsers.pop(next(iter(self._parsers)))
            parser = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
            parser.robust_parsing = True
            self._parsers[addr] = parser
        try:
            msgs = parser.parse_buffer(data) or []
        except mavlink2.MAVError as exc:
            self.counters.rx_bad += 1
            log.debug("bad MAVLink datagram from %s: %s", addr, exc)
            return
        good = [m for m in msgs if m.get_type() != "BAD_DATA"]
        self.counters.rx_bad += len(msgs) - len(good)
        if not good:
            if not msgs:
                self.counters.rx_bad += 1
            return
        self._remote = addr  # PX4 replies to the source of the latest (valid) packet
        for msg in good:
            self.counters.rx_messages += 1
            try:
                self._handle_message(msg, time.monotonic())
            except (ValueError, TypeError, KeyError, AttributeError, ArithmeticError) as exc:
                self.counters.rx_bad += 1
                log.warning("could not handle %s: %s", msg.get_type(), exc)

    # ------------------------------------------------------------------ message handling
    def _for_us(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, 1) and tc in (0, 1)

    def _handle_message(self, msg, now: float) -> None:
        t = msg.get_type()
        v = self.vehicle
        if t == "HEARTBEAT":
            if msg.type == mavlink2.MAV_TYPE_GCS:
                self._last_gcs_heartbeat_s = now
        elif t in ("COMMAND_LONG", "COMMAND_INT"):
            if self._for_us(msg):
                self._handle_command(msg, t == "COMMAND_INT")
        elif t == "SET_POSITION_TARGET_LOCAL_NED":
            if self._for_us(msg):
                sp = setpoint_from_local_ned(msg, v.state.yaw_rad)
                if sp is None or not v.set_offboard_setpoint(sp):
                    self.counters.setpoints_rejected += 1
        elif t == "SET_POSITION_TARGET_GLOBAL_INT":
            if self._for_us(msg):
                self._handle_global_setpoint(msg)
        elif t == "PING":
            if msg.target_system == 0 and msg.target_component == 0:
                self._send(
                    self._mav.ping_encode(
                        msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()
                    )
                )
        elif t == "TIMESYNC":
            if msg.tc1 == 0:
                self._send(self._mav.timesync_encode(int(v.time_s * 1e9), msg.ts1))
        elif t == "PARAM_REQUEST_LIST":
            if self._for_us(msg):
                names = v.params.names()
                for i, name in enumerate(names):
                    self._send_param(name, i, len(names))
        elif t == "PARAM_REQUEST_READ":
            if self._for_us(msg):
                self._handle_param_read(msg)
        elif t == "PARAM_SET":
            if self._for_us(msg):
                self._handle_param_set(msg)
        elif t == "MISSION_REQUEST_LIST":
            # No mission support: an empty plan, so ground stations stop asking.
            if self._for_us(msg):
                self._send(
                    self._mav.mission_count_encode(
                        msg.get_srcSystem(),
                        msg.get_srcComponent(),
                        0,
                        getattr(msg, "mission_type", 0),
                    )
                )
        elif t == "MISSION_COUNT":
            if self._for_us(msg):
                self._send(
                    self._mav.mission_ack_encode(
                        msg.get_srcSystem(),
                        msg.get_srcComponent(),
                        mavlink2.MAV_MISSION_UNSUPPORTED,
                        getattr(msg, "mission_type", 0),
                    )
                )
        elif t == "MISSION_CLEAR_ALL":
            if self._for_us(msg):
                self._send(
                    self._mav.mission_ack_encode(
                        msg.get_srcSystem(),
                        msg.get_srcComponent(),
                        mavlink2.MAV_MISSION_ACCEPTED,
                        getattr(msg, "mission_type", 0),
                    )
                )

    def _send_param(self, name: str, index: int, count: int) -> None:
        spec = SPECS[name]
        value, ptype = encode_param_value(self.vehicle.params[name], spec.is_int)
        self._send(self._mav.param_value_encode(name.encode(), value, ptype, count, index))

    def _param_name(self, raw) -> str:
        if isinstance(raw, bytes):
            raw = raw.decode("ascii", errors="replace")
        return str(raw).rstrip("\x00").strip()

    def _handle_param_read(self, msg) -> None:
        names = self.vehicle.params.names()
        if msg.param_index >= 0:
            if msg.param_index >= len(names):
                self.counters.unknown_params += 1
                return
            name = names[msg.param_index]
        else:
            name = self._param_name(msg.param_id)
            if name not in SPECS:
                self.counters.unknown_params += 1
                log.info("PARAM_REQUEST_READ of unknown parameter %r", name)
                return
        self._send_param(name, names.index(name), len(names))

    def _handle_param_set(self, msg) -> None:
        name = self._param_name(msg.param_id)
        if name not in SPECS:
            self.counters.unknown_params += 1
            log.info("PARAM_SET of unknown parameter %r", name)
            return
        value = decode_param_value(msg.param_value, msg.param_type)
        try:
            self.vehicle.params.set(name, value)
        except KeyError as exc:
            log.warning("PARAM_SET %s rejected: %s", name, exc)
        names = self.vehicle.params.names()
        self._send_param(name, names.index(name), len(names))

    def _handle_global_setpoint(self, msg) -> None:
        v = self.vehicle
        tm = int(msg.type_mask)
        if msg.coordinate_frame not in (
            mavlink2.MAV_FRAME_GLOBAL_INT,
            mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            mavlink2.MAV_FRAME_GLOBAL,
            mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT,
        ):
            self.counters.setpoints_rejected += 1
            return
        alt = float(msg.alt)
        if msg.coordinate_frame in (
            mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT,
        ):
            home = v.home
            alt += home.alt_amsl_m if home is not None else v.origin_lat_lon_alt[2]
        p = v.global_to_local(msg.lat_int * 1e-7, msg.lon_int * 1e-7, alt)

        def pick(value: float, bit: int) -> float:
            return math.nan if tm & bit else float(value)

        sp = OffboardSetpoint(
            p_ned_m=(pick(p[0], _TM_X), pick(p[1], _TM_Y), pick(p[2], _TM_Z)),
            v_ned_m_s=(pick(msg.vx, _TM_VX), pick(msg.vy, _TM_VY), pick(msg.vz, _TM_VZ)),
            a_ned_m_s2=(pick(msg.afx, _TM_AX), pick(msg.afy, _TM_AY), pick(msg.afz, _TM_AZ)),
            yaw_rad=pick(msg.yaw, _TM_YAW),
            yaw_rate_rad_s=pick(msg.yaw_rate, _TM_YAW_RATE),
        )
        if tm & _TM_FORCE or not v.set_offboard_setpoint(sp):
            self.counters.setpoints_rejected += 1

    def _ack(self, msg, command: int, result: int) -> None:
        self._send(
            self._mav.command_ack_encode(
                command, int(result), 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )

    def _handle_command(self, msg, is_int: bool) -> None:
        v = self.vehicle
        cmd = int(msg.command)
        self.counters.commands[cmd] = self.counters.commands.get(cmd, 0) + 1
        p1, p2, p3 = float(msg.param1), float(msg.param2), float(msg.param3)
        p7 = float(msg.z) if is_int else float(msg.param7)
        outcome: CommandOutcome | None = None
        if cmd == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
            force = _int_param(p2) == FORCE_MAGIC
            outcome = v.command_arm(force) if p1 > 0.5 else v.command_disarm(force)
        elif cmd == mavlink2.MAV_CMD_DO_SET_MODE:
            if self.double_ack_set_mode:
                self._ack(msg, cmd, MavResult.ACCEPTED)
            if _int_param(p1) & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                outcome = v.request_mode(_int_param(p2), _int_param(p3))
            else:
                outcome = CommandOutcome(MavResult.UNSUPPORTED)
        elif cmd == mavlink2.MAV_CMD_NAV_TAKEOFF:
            outcome = v.command_takeoff(p7)
        elif cmd == mavlink2.MAV_CMD_NAV_LAND:
            outcome = v.command_land()
        elif cmd == mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            outcome = v.command_rtl()
        elif cmd == mavlink2.MAV_CMD_DO_SET_HOME:
            outcome = self._set_home(msg, is_int)
        elif cmd == mavlink2.MAV_CMD_REQUEST_MESSAGE:
            sent = self._send_message_by_id(_int_param(p1, -1), now=time.monotonic())
            outcome = CommandOutcome(MavResult.ACCEPTED if sent else MavResult.UNSUPPORTED)
        elif cmd == mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._send_message_by_id(
                mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION, now=time.monotonic()
            )
            outcome = CommandOutcome(MavResult.ACCEPTED)
        elif cmd == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            outcome = CommandOutcome(
                self._set_interval(_int_param(p1, -1), p2 if math.isfinite(p2) else 0.0)
            )
        else:
            log.debug("unsupported command %d", cmd)
            outcome = CommandOutcome(MavResult.UNSUPPORTED)
        self._ack(msg, cmd, outcome.result)

    def _set_home(self, msg, is_int: bool) -> CommandOutcome:
        v = self.vehicle
        if float(msg.param1) > 0.5:
            v.set_home_here()
            return CommandOutcome(MavResult.ACCEPTED)
        lat = msg.x * 1e-7 if is_int else float(msg.param5)
        lon = msg.y * 1e-7 if is_int else float(msg.param6)
        alt = float(msg.z) if is_int else float(msg.param7)
        if not (math.isfinite(lat) and math.isfinite(lon) and math.isfinite(alt)):
            return CommandOutcome(MavResult.DENIED)
        v.set_home(lat, lon, alt)
        return CommandOutcome(MavResult.ACCEPTED)

    def _set_interval(self, msg_id: int, interval_us: float) -> MavResult:
        if msg_id not in self._streams:
            return MavResult.UNSUPPORTED
        s = self._streams[msg_id]
        if interval_us < 0:
            s.rate_hz = 0.0
        elif interval_us == 0:
            s.rate_hz = self._default_rates.get(msg_id, 0.0)
        else:
            s.rate_hz = min(1e6 / interval_us, 250.0)
        s.next_due_s = 0.0
        return MavResult.ACCEPTED

    # ------------------------------------------------------------------ outgoing messages
    def _send_streams(self, now: float) -> None:
        for mid, s in self._streams.items():
            if s.rate_hz <= 0 or now < s.next_due_s:
                continue
            period = 1.0 / s.rate_hz
            s.next_due_s = s.next_due_s + period if now - s.next_due_s < period else now + period
            self._send_message_by_id(mid, now)

    def _send_status_texts(self, now: float) -> None:
        texts = self.vehicle.status_texts(self._text_cursor)
        if not texts:
            return
        self._text_cursor = texts[-1].seq
        if (
            not self.statustext_to_all
            and now - self._last_gcs_heartbeat_s > GCS_HEARTBEAT_TIMEOUT_S
        ):
            return
        for t in texts:
            self._send_statustext(int(t.severity), t.text)

    def _send_statustext(self, severity: int, text: str) -> None:
        """One STATUSTEXT, or MAVLink 2 chunks (shared non-zero id, chunk_seq 0..) if > 50 bytes."""
        raw = text.encode("utf-8", errors="replace")
        if len(raw) <= 50:
            self._send(self._mav.statustext_encode(severity, raw))
            return
        self._statustext_id = self._statustext_id % 65535 + 1
        chunks = [raw[i : i + 50] for i in range(0, len(raw), 50)]
        if len(chunks[-1]) == 50:
            chunks.append(b"")  # the receiver needs a short (null-terminated) last chunk
        for seq, chunk in enumerate(chunks):
            self._send(self._mav.statustext_encode(severity, chunk, self._statustext_id, seq))

    def _send_message_by_id(self, mid: int, now: float) -> bool:
        """Build and send message ``mid``; False if this vehicle cannot provide it."""
        v = self.vehicle
        s = v.state
        boot_ms = int(v.time_s * 1000) & 0xFFFFFFFF
        usec = int(v.time_s * 1e6)
        M = self._mav
        if mid == mavlink2.MAVLINK_MSG_ID_HEARTBEAT:
            msg = M.heartbeat_encode(
                mavlink2.MAV_TYPE_QUADROTOR,
                mavlink2.MAV_AUTOPILOT_PX4,
                base_mode_of(s.mode, s.armed),
                s.mode.custom_mode,
                v.system_status,
            )
        elif mid == mavlink2.MAVLINK_MSG_ID_SYS_STATUS:
            sensors = (
                mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO
                | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                | mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG
                | mavlink2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                | mavlink2.MAV_SYS_STATUS_SENSOR_GPS
                | mavlink2.MAV_SYS_STATUS_AHRS
                | mavlink2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
                | mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY
                | mavlink2.MAV_SYS_STATUS_PREARM_CHECK
            )
            health = sensors
            if not s.gps_fix:
                health &= ~mavlink2.MAV_SYS_STATUS_SENSOR_GPS
            if v.arming_check_failures():
                health &= ~mavlink2.MAV_SYS_STATUS_PREARM_CHECK
            msg = M.sys_status_encode(
                sensors, sensors, health, 250, 16200, 1000 if s.armed else 100, 90, 0, 0, 0, 0, 0, 0
            )
        elif mid == mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            msg = M.extended_sys_state_encode(
                mavlink2.MAV_VTOL_STATE_UNDEFINED, int(s.landed_state)
            )
        elif mid == mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT:
            lat, lon, alt = v.local_to_global(v.estimated_position_ned_m)
            vel = float(np.linalg.norm(s.velocity_ned_m_s[:2]))
            cog = (
                (math.degrees(math.atan2(s.velocity_ned_m_s[1], s.velocity_ned_m_s[0])) % 360.0)
                if vel > 0.2
                else 0.0
            )
            fix = mavlink2.GPS_FIX_TYPE_3D_FIX if s.gps_fix else mavlink2.GPS_FIX_TYPE_NO_FIX
            msg = M.gps_raw_int_encode(
                usec,
                fix,
                int(lat * 1e7),
                int(lon * 1e7),
                int(alt * 1000),
                70 if s.gps_fix else 9999,
                100 if s.gps_fix else 9999,
                int(vel * 100),
                int(cog * 100) % 36000,
                10 if s.gps_fix else 0,
            )
        elif mid == mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            lat, lon, alt = v.local_to_global(v.estimated_position_ned_m)
            home_alt = v.home.alt_amsl_m if v.home is not None else v.origin_lat_lon_alt[2]
            vn, ve, vd = (int(np.clip(c * 100, -32767, 32767)) for c in s.velocity_ned_m_s)
            hdg = int(round(math.degrees(s.yaw_rad) % 360.0 * 100)) % 36000
            msg = M.global_position_int_encode(
                boot_ms,
                int(lat * 1e7),
                int(lon * 1e7),
                int(alt * 1000),
                int((alt - home_alt) * 1000),
                vn,
                ve,
                vd,
                hdg,
            )
        elif mid == mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            p_est, v_ned = v.estimated_position_ned_m, s.velocity_ned_m_s
            msg = M.local_position_ned_encode(
                boot_ms, *(float(x) for x in p_est), *(float(x) for x in v_ned)
            )
        elif mid == mavlink2.MAVLINK_MSG_ID_ATTITUDE:
            roll, pitch, yaw = _euler_zyx(s.q_wxyz)
            w = s.angular_velocity_body_rad_s
            msg = M.attitude_encode(
                boot_ms, roll, pitch, yaw, float(w[0]), float(w[1]), float(w[2])
            )
        elif mid == mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            q = s.q_wxyz
            w = s.angular_velocity_body_rad_s
            msg = M.attitude_quaternion_encode(
                boot_ms, *(float(c) for c in q), float(w[0]), float(w[1]), float(w[2])
            )
        elif mid == mavlink2.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED:
            sp, out = v.last_setpoint, v.last_control
            if sp is None or out is None:
                return True  # PX4 streams it only while a position setpoint exists
            msg = M.position_target_local_ned_encode(
                boot_ms,
                mavlink2.MAV_FRAME_LOCAL_NED,
                0,
                *(float(x) for x in sp.p_ned_m),
                *(float(x) for x in out.v_sp_ned_m_s),
                *(float(x) for x in out.a_sp_ned_m_s2),
                float(sp.yaw_rad),
                float(sp.yaw_rate_rad_s),
            )
        elif mid == mavlink2.MAVLINK_MSG_ID_VFR_HUD:
            _, _, alt = v.local_to_global(v.estimated_position_ned_m)
            gs = float(np.linalg.norm(s.velocity_ned_m_s[:2]))
            hdg = int(round(math.degrees(s.yaw_rad) % 360.0)) % 360
            msg = M.vfr_hud_encode(
                gs, gs, hdg, int(round(s.thrust * 100)), alt, -float(s.velocity_ned_m_s[2])
            )
        elif mid == mavlink2.MAVLINK_MSG_ID_HOME_POSITION:
            h = v.home
            if h is None or time.monotonic() - self._boot_wall_s < self.home_delay_s:
                return False
            # in flight PX4 SITL re-sends home with its altitude wandering (local down and
            # AMSL together, up to 2.2 m within 45 s); the horizontal position stays
            dz = (
                float(self._home_rng.normal(0.0, self.home_alt_wander_m))
                if (
                    self.home_alt_wander_m > 0
                    and v.armed
                    and v.landed_state != LandedState.ON_GROUND
                )
                else 0.0
            )
            msg = M.home_position_encode(
                int(h.lat_deg * 1e7),
                int(h.lon_deg * 1e7),
                int((h.alt_amsl_m - dz) * 1000),
                float(h.p_ned_m[0]),
                float(h.p_ned_m[1]),
                float(h.p_ned_m[2] + dz),
                [1.0, 0.0, 0.0, 0.0],
                0.0,
                0.0,
                0.0,
                usec,
            )
        elif mid == mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (
                mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
                | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                | mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            )
            version = (1 << 24) | (16 << 16) | (0 << 8) | 255  # 1.16.0 release
            msg = M.autopilot_version_encode(
                caps,
                version,
                version,
                0,
                0,
                [0] * 8,
                [0] * 8,
                [0] * 8,
                0x26AC,
                0x0010,
                0x5349_4D00_0000_0001,
            )
        else:
            return False
        self._send(msg)
        return True


def _euler_zyx(q_wxyz: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) rad of a body->NED quaternion (ZYX Tait-Bryan)."""
    w, x, y, z = (float(c) for c in q_wxyz)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw
