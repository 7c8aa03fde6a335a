"""The simulated vehicle on the wire: real MAVSDK-Python (4.x asyncio) and a raw pymavlink peer
over real UDP on loopback. Ports are picked free per test so parallel runs do not clash."""

from __future__ import annotations

import asyncio
import math
import socket
import time

import numpy as np
import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.action import ActionError, ActionResult
from mavsdk.plugins.offboard import PositionNedYaw
from mavsdk.plugins.telemetry import FlightMode as MavsdkFlightMode
from pymavlink.dialects.v20 import common as mavlink2

from darhp.sim.vehicle.mavlink_server import MavlinkServer, base_mode_of, setpoint_from_local_ned
from darhp.sim.vehicle.params import decode_param_value, encode_param_value
from darhp.sim.vehicle.px4 import HOLD, OFFBOARD, POSCTL, SimVehicle

pytestmark = pytest.mark.timeout(60)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def link():
    """(server, client_port): a running server that sends to 127.0.0.1:client_port."""
    client_port = free_udp_port()
    server = MavlinkServer(
        SimVehicle(),
        bind_host="127.0.0.1",
        bind_port=0,
        target=("127.0.0.1", client_port),
        control_port=0,
    )
    server.start()
    try:
        yield server, client_port
    finally:
        server.stop()


class RawPeer:
    """A minimal MAVLink 2 peer on a UDP socket (what a GCS or companion sends)."""

    def __init__(self, port: int, server_port: int, sysid: int = 255, compid: int = 190) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.server = ("127.0.0.1", server_port)
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.rx = mavlink2.MAVLink(None)

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.server)

    def recv(self, msg_type: str, timeout_s: float = 3.0, cond=lambda m: True):
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            self.sock.settimeout(left)
            try:
                data, _ = self.sock.recvfrom(65535)
            except TimeoutError:
                break
            for m in self.rx.parse_buffer(data) or []:
                if m.get_type() == msg_type and cond(m):
                    return m
        return None

    def command(self, command: int, *params: float):
        p = list(params) + [0.0] * (7 - len(params))
        self.send(self.mav.command_long_encode(1, 1, command, 0, *p))

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def peer(link):
    server, client_port = link
    p = RawPeer(client_port, server.bound_port)
    yield p
    p.close()


# ----------------------------------------------------------------------------- raw MAVLink


def test_heartbeat_identifies_as_px4_quadrotor_in_hold(peer):
    hb = peer.recv("HEARTBEAT", cond=lambda m: m.get_srcSystem() == 1)
    assert hb is not None
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert hb.type == mavlink2.MAV_TYPE_QUADROTOR and hb.autopilot == mavlink2.MAV_AUTOPILOT_PX4
    assert hb.custom_mode == 0x03040000 and hb.base_mode == 0x1D  # as PX4 SITL, disarmed in Hold
    assert base_mode_of(OFFBOARD, armed=True) == 0x91


def test_do_set_mode_gets_two_acks_and_offboard_needs_setpoints(link, peer):
    server, _ = link
    with server.locked() as v:
        v.step(1.2)
        assert v.command_arm(force=True).ok
    acks = []
    peer.command(mavlink2.MAV_CMD_DO_SET_MODE, 1, 6, 0)
    for _ in range(2):
        acks.append(
            peer.recv("COMMAND_ACK", cond=lambda m: m.command == mavlink2.MAV_CMD_DO_SET_MODE)
        )
    assert [a.result for a in acks] == [
        mavlink2.MAV_RESULT_ACCEPTED,
        mavlink2.MAV_RESULT_TEMPORARILY_REJECTED,
    ]
    assert acks[0].target_system == 255 and acks[0].target_component == 190
    # Stream a position setpoint, then the switch is accepted twice over.
    tm = 0b0000_1001_1111_1000  # ignore velocity, acceleration, yaw rate (what MAVSDK sends)
    peer.send(
        peer.mav.set_position_target_local_ned_encode(
            0, 1, 1, mavlink2.MAV_FRAME_LOCAL_NED, tm, 0, 0, -2, 0, 0, 0, 0, 0, 0, 0.0, 0
        )
    )
    peer.command(mavlink2.MAV_CMD_DO_SET_MODE, 1, 6, 0)
    results = [peer.recv("COMMAND_ACK", cond=lambda m: m.command == 176).result for _ in range(2)]
    assert results == [mavlink2.MAV_RESULT_ACCEPTED, mavlink2.MAV_RESULT_ACCEPTED]
    assert peer.recv("HEARTBEAT", cond=lambda m: m.custom_mode == 0x00060000) is not None


def test_command_acks_unknown_request_message_and_ping(peer):
    peer.command(31000)  # MAV_CMD_USER_1: not something PX4 handles
    ack = peer.recv("COMMAND_ACK", cond=lambda m: m.command == 31000)
    assert ack.result == mavlink2.MAV_RESULT_UNSUPPORTED
    peer.command(mavlink2.MAV_CMD_REQUEST_MESSAGE, mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    av = peer.recv("AUTOPILOT_VERSION")
    assert av is not None and av.capabilities & mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert av.flight_sw_version >> 24 == 1
    peer.send(peer.mav.ping_encode(123456, 7, 0, 0))
    pong = peer.recv("PING", cond=lambda m: m.seq == 7)
    assert pong.time_usec == 123456 and pong.target_system == 255 and pong.target_component == 190


def test_parameter_protocol_encodes_integers_bytewise(peer):
    peer.send(peer.mav.param_request_read_encode(1, 1, b"COM_OF_LOSS_T", -1))
    pv = peer.recv("PARAM_VALUE", cond=lambda m: m.param_id == "COM_OF_LOSS_T")
    assert pv.param_type == mavlink2.MAV_PARAM_TYPE_REAL32 and pv.param_value == pytest.approx(1.0)
    peer.send(peer.mav.param_request_read_encode(1, 1, b"COM_OBL_RC_ACT", -1))
    pv = peer.recv("PARAM_VALUE", cond=lambda m: m.param_id == "COM_OBL_RC_ACT")
    assert (
        pv.param_type == mavlink2.MAV_PARAM_TYPE_INT32
        and decode_param_value(pv.param_value, pv.param_type) == 0
    )
    value, ptype = encode_param_value(4, is_int=True)
    peer.send(peer.mav.param_set_encode(1, 1, b"COM_OBL_RC_ACT", value, ptype))
    pv = peer.recv("PARAM_VALUE", cond=lambda m: m.param_id == "COM_OBL_RC_ACT")
    assert decode_param_value(pv.param_value, pv.param_type) == 4
    peer.send(peer.mav.param_request_list_encode(1, 1))
    first = peer.recv("PARAM_VALUE", cond=lambda m: m.param_index == 0)
    assert first.param_count > 10


def test_statustext_only_to_a_link_with_a_gcs_heartbeat(link, peer):
    server, _ = link
    with server.locked() as v:
        v.set_gps_fault(True)
    peer.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert peer.recv("COMMAND_ACK").result == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
    assert peer.recv("STATUSTEXT", timeout_s=0.5) is None  # no GCS heartbeat yet
    peer.send(
        peer.mav.heartbeat_encode(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    )
    peer.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    # 51 characters: longer than one STATUSTEXT (50), so it comes in chunks sharing an id.
    first = peer.recv("STATUSTEXT")
    assert first is not None and first.id != 0 and first.chunk_seq == 0
    second = peer.recv("STATUSTEXT", cond=lambda m: m.id == first.id and m.chunk_seq == 1)
    assert first.text + second.text == "Arming denied: Resolve system health failures first"


def test_kill_link_silences_both_directions_then_recovers(link, peer):
    server, _ = link
    assert peer.recv("HEARTBEAT") is not None
    server.kill_link(3.0)
    peer.recv("NONE", timeout_s=0.2)  # flush datagrams already in flight or buffered
    assert peer.recv("ATTITUDE", timeout_s=1.0) is None  # ATTITUDE normally comes at 100 Hz
    peer.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)  # lost: no ack ever comes
    assert peer.recv("ATTITUDE", timeout_s=4.0) is not None  # link back
    assert peer.recv("COMMAND_ACK", timeout_s=0.3) is None
    assert server.faults.dropped["rx"] >= 1 and server.faults.dropped["tx"] > 10


def test_control_port_applies_text_fault_commands(link):
    server, _ = link
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(3.0)
        for cmd, expect in [
            ("gps off", "ok"),
            ("deny-offboard 2", "ok"),
            ("mode POSCTL", "ok"),
            ("fly away", "error"),
        ]:
            s.sendto(cmd.encode(), ("127.0.0.1", server.control_port))
            assert s.recv(4096).decode().startswith(expect)
    with server.locked() as v:
        assert not v.gps_fix and v.mode == POSCTL


def _msg(type_mask: int, frame: int = mavlink2.MAV_FRAME_LOCAL_NED):
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, frame, type_mask, 1.0, 2.0, -3.0, 0.5, 0.0, 0.0, 0.1, 0.2, 0.3, 0.7, 0.2
    )


def test_type_mask_semantics_like_px4():
    pos_only = _msg(0b0000_1001_1111_1000)  # MAVSDK set_position_ned: yaw kept, yaw rate ignored
    sp = setpoint_from_local_ned(pos_only, 0.0)
    assert sp.p_ned_m == (1.0, 2.0, -3.0) and all(
        math.isnan(x) for x in sp.v_ned_m_s + sp.a_ned_m_s2
    )
    assert sp.yaw_rad == pytest.approx(0.7) and math.isnan(sp.yaw_rate_rad_s)
    full = setpoint_from_local_ned(_msg(0b0000_1000_0000_0000), 0.0)  # p, v, a feed-forward, yaw
    assert full.v_ned_m_s == (0.5, 0.0, 0.0) and full.a_ned_m_s2 == pytest.approx((0.1, 0.2, 0.3))
    assert setpoint_from_local_ned(_msg(0b0000_0010_0000_0000), 0.0) is None  # force setpoint
    assert setpoint_from_local_ned(_msg(0, frame=mavlink2.MAV_FRAME_GLOBAL), 0.0) is None
    body = setpoint_from_local_ned(
        _msg(0b0000_1101_1100_0111, frame=mavlink2.MAV_FRAME_BODY_NED), math.pi / 2
    )
    np.testing.assert_allclose(
        body.v_ned_m_s, (0.0, 0.5, 0.0), atol=1e-12
    )  # forward = east at yaw 90


# ----------------------------------------------------------------------------- MAVSDK


async def _connect(m: Mavsdk, client_port: int):
    await m.add_any_connection(f"udpin://127.0.0.1:{client_port}")
    system = await m.first_autopilot(timeout_s=10.0)
    assert system is not None, "no autopilot discovered"
    return system


def _companion() -> Mavsdk:
    return Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))


async def _until(agen, pred, timeout_s: float):
    async with asyncio.timeout(timeout_s):
        async for item in agen:
            if pred(item):
                return item
    return None


def test_mavsdk_arms_takes_off_follows_offboard_and_falls_back_to_posctl(link):
    server, client_port = link

    async def fly():
        async with _companion() as m:
            system = await _connect(m, client_port)
            tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
            await _until(tel.subscribe_health_all_ok(), bool, 10.0)
            await asyncio.wait_for(act.arm(), 5.0)
            await asyncio.wait_for(act.takeoff(), 5.0)
            await _until(tel.subscribe_flight_mode(), lambda f: f == MavsdkFlightMode.HOLD, 10.0)
            # Follow two position setpoints. Tolerance 0.1 m: the controller converges
            # exponentially (no steady-state error without wind), so we wait until within it.
            for i, target in enumerate([(3.0, 0.0, -4.0), (3.0, 2.0, -3.0)]):
                await off.set_position_ned(PositionNedYaw(*target, 0.0))
                if i == 0:  # (MAVSDK's is_active() is already True once a setpoint is set)
                    await asyncio.wait_for(off.start(), 5.0)
                pv = await _until(
                    tel.subscribe_position_velocity_ned(),
                    lambda p, t=target: (
                        max(
                            abs(p.position.north_m - t[0]),
                            abs(p.position.east_m - t[1]),
                            abs(p.position.down_m - t[2]),
                        )
                        < 0.1
                    ),
                    12.0,
                )
                assert pv is not None
            with server.locked() as v:
                assert v.mode == OFFBOARD
                truth = v.state.position_ned_m
            np.testing.assert_allclose(truth, [3.0, 2.0, -3.0], atol=0.15)
            # The stream stops (every datagram to the vehicle lost): PX4 falls back to POSCTL.
            server.set_drop("rx", 1.0)
            mode = await _until(
                tel.subscribe_flight_mode(), lambda f: f == MavsdkFlightMode.POSCTL, 5.0
            )
            assert mode == MavsdkFlightMode.POSCTL
            with server.locked() as v:
                switched_s, mode = v.mode_changes[-1]
                assert mode == POSCTL and v.failsafe and v.user_mode == OFFBOARD
                assert (
                    1.0 < switched_s - v.last_offboard_setpoint_s <= 1.0 + 0.01
                )  # COM_OF_LOSS_T, 1 s
            # The link heals. MAVSDK 4.1 stopped its 20 Hz re-sending when it saw the mode leave
            # OFFBOARD, so nothing brings OFFBOARD back by itself: the client must set a setpoint
            # and start offboard again.
            server.set_drop("rx", 0.0)
            assert not await off.is_active()
            await off.set_position_ned(PositionNedYaw(3.0, 2.0, -3.0, 0.0))
            await asyncio.wait_for(off.start(), 5.0)
            mode = await _until(
                tel.subscribe_flight_mode(), lambda f: f == MavsdkFlightMode.OFFBOARD, 5.0
            )
            assert mode == MavsdkFlightMode.OFFBOARD

    asyncio.run(fly())
    with server.locked() as v:
        assert v.mode == OFFBOARD and not v.failsafe


def test_mavsdk_arming_refused_without_gps_fix_and_params_round_trip(link):
    server, client_port = link
    server.set_gps_fix(False)

    async def attempt():
        async with _companion() as m:
            system = await _connect(m, client_port)
            tel, act = TelemetryAsync(system), ActionAsync(system)
            health = await _until(
                tel.subscribe_health(), lambda h: h.is_local_position_ok is not None, 5.0
            )
            assert not health.is_global_position_ok and not health.is_armable
            with pytest.raises(ActionError) as err:
                await asyncio.wait_for(act.arm(), 5.0)
            assert err.value.result == ActionResult.COMMAND_DENIED
            assert not await tel.armed()
            with server.locked() as v:
                assert v.mode == HOLD and not v.armed
            # MAVSDK's parameter plugin against the bytewise-integer parameter protocol.
            param = ParamAsync(system)
            assert await asyncio.wait_for(
                param.get_param_float("COM_OF_LOSS_T"), 5.0
            ) == pytest.approx(1.0)
            await asyncio.wait_for(param.set_param_int("COM_OBL_RC_ACT", 4), 5.0)
            assert await asyncio.wait_for(param.get_param_int("COM_OBL_RC_ACT"), 5.0) == 4
            with server.locked() as v:
                assert v.params["COM_OBL_RC_ACT"] == 4.0

    asyncio.run(attempt())


def test_mission_list_is_empty_so_ground_stations_stop_asking(peer):
    peer.send(peer.mav.mission_request_list_encode(1, 1, 0))
    count = peer.recv("MISSION_COUNT")
    assert count is not None and count.count == 0 and count.target_system == 255


def test_fixed_delay_holds_datagrams_back_then_delivers(link, peer):
    server, _ = link
    server.set_delay("rx", 0.5)
    peer.send(peer.mav.ping_encode(42, 9, 0, 0))
    # The request sits in the vehicle's delay queue for 0.5 s: no reply in the first 0.3 s ...
    assert peer.recv("PING", timeout_s=0.3, cond=lambda m: m.seq == 9) is None
    # ... and it is delivered afterwards, not lost.
    assert peer.recv("PING", timeout_s=3.0, cond=lambda m: m.seq == 9) is not None
    assert server.faults.delayed["rx"] >= 1 and server.faults.dropped["rx"] == 0


def test_cli_runs_until_sigterm_and_serves_control_port():
    import signal
    import subprocess
    import sys

    client_port, control_port = free_udp_port(), free_udp_port()
    peer = RawPeer(client_port, 0)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "darhp.cli",
            "sim",
            "vehicle",
            "--bind-host",
            "127.0.0.1",
            "--bind-port",
            "0",
            "--target",
            f"127.0.0.1:{client_port}",
            "--control-port",
            str(control_port),
            "--param",
            "COM_OBL_RC_ACT=5",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    try:
        hb = peer.recv("HEARTBEAT", timeout_s=20.0)
        assert hb is not None and hb.autopilot == mavlink2.MAV_AUTOPILOT_PX4
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(5.0)
            s.sendto(b"status", ("127.0.0.1", control_port))
            reply = s.recv(65535).decode()
        assert reply.startswith("ok ") and '"mode": "AUTO.LOITER"' in reply
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=10.0)
        assert proc.returncode == 0
        assert b"simulated PX4 quadrotor on udp 127.0.0.1:" in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        peer.close()


def test_garbage_and_bad_setpoints_are_counted_not_fatal(link, peer):
    server, client_port = link
    assert peer.recv("HEARTBEAT") is not None
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
        stranger.sendto(b"\x00garbage, not MAVLink\xff" * 4, ("127.0.0.1", server.bound_port))
    # A setpoint with x but no y (PX4 rejects incomplete pairs), and one in an unsupported frame.
    peer.send(
        peer.mav.set_position_target_local_ned_encode(
            0,
            1,
            1,
            mavlink2.MAV_FRAME_LOCAL_NED,
            0b0000_1101_1111_1010,
            1,
            0,
            -2,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
        )
    )
    peer.send(
        peer.mav.set_position_target_local_ned_encode(
            0,
            1,
            1,
            mavlink2.MAV_FRAME_GLOBAL,
            0b0000_1101_1111_1000,
            1,
            0,
            -2,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
        )
    )
    peer.send(peer.mav.ping_encode(1, 77, 0, 0))
    assert peer.recv("PING", cond=lambda m: m.seq == 77) is not None  # still serving, still to us
    with server.locked():
        assert server.counters.rx_bad >= 1
        assert server.counters.setpoints_rejected == 2
        assert server.remote == ("127.0.0.1", client_port)  # garbage did not take the link over
        assert not server.vehicle.offboard_signal_ok


def test_mavsdk_offboard_start_reports_success_even_when_the_commander_rejects(link):
    # PX4 (2025) acks DO_SET_MODE twice: ACCEPTED from the receiver, then the verdict. MAVSDK
    # completes start() on the first ack, so a rejected switch still "succeeds": the client must
    # check the flight mode it gets back.
    server, client_port = link
    with server.locked() as v:
        v.start_hovering(np.array([0.0, 0.0, -3.0]))
    server.deny_offboard(-1)

    async def attempt():
        async with _companion() as m:
            system = await _connect(m, client_port)
            tel, off = TelemetryAsync(system), OffboardAsync(system)
            await _until(tel.subscribe_flight_mode(), lambda f: f == MavsdkFlightMode.HOLD, 5.0)
            await off.set_position_ned(PositionNedYaw(0.0, 0.0, -3.0, 0.0))
            await asyncio.wait_for(off.start(), 5.0)  # no OffboardError
            with server.locked() as v:
                assert v.mode == HOLD  # the commander's verdict was TEMPORARILY_REJECTED
                assert server.counters.commands[mavlink2.MAV_CMD_DO_SET_MODE] >= 1

    asyncio.run(attempt())
