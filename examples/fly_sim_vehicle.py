"""Fly the simulated PX4-compatible quadrotor with MAVSDK over real UDP.

Starts the simulated vehicle in this process (it speaks MAVLink 2 as PX4 does, on loopback
ports), connects MAVSDK as a companion computer, arms, takes off, flies a square in offboard
mode with ENU waypoints converted to PX4's NED by darhp's one conversion, and lands.
Against a real PX4 SITL, pass ``--url udpin://0.0.0.0:14540`` instead.

    python examples/fly_sim_vehicle.py --side 4
"""

from __future__ import annotations

import argparse
import asyncio
import math
import socket

import numpy as np
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.offboard import PositionNedYaw

from darhp.planner import enu_to_ned
from darhp.sim.vehicle.mavlink_server import MavlinkServer
from darhp.sim.vehicle.px4 import SimVehicle


async def _first(agen, pred, timeout_s: float):
    async with asyncio.timeout(timeout_s):
        async for item in agen:
            if pred(item):
                return item
    raise TimeoutError("condition not reached")


async def fly(url: str, side_m: float, altitude_m: float) -> float:
    """Arm, take off, fly a square of ``side_m`` at ``altitude_m`` (ENU), land; returns the
    largest distance from a corner when the vehicle was declared there [m]."""
    cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
    async with Mavsdk(cfg) as mavsdk:
        await mavsdk.add_any_connection(url)
        system = await mavsdk.first_autopilot(timeout_s=20.0)
        tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        await _first(tel.subscribe_health_all_ok(), bool, 30.0)
        here = await _first(tel.subscribe_position_velocity_ned(), lambda p: True, 5.0)
        home_ned = np.array([here.position.north_m, here.position.east_m, here.position.down_m])
        await asyncio.wait_for(action.arm(), 5.0)
        await asyncio.wait_for(action.takeoff(), 5.0)
        await asyncio.sleep(3.0)
        worst = 0.0
        corners_enu = [(side_m, 0.0), (side_m, side_m), (0.0, side_m), (0.0, 0.0)]
        for i, (east, north) in enumerate(corners_enu):
            p_ned = home_ned + enu_to_ned(np.array([east, north, altitude_m]))
            yaw_deg = 0.0  # degrees only here, at the MAVSDK boundary
            await offboard.set_position_ned(PositionNedYaw(*map(float, p_ned), yaw_deg))
            if i == 0:
                await asyncio.wait_for(offboard.start(), 5.0)
            pv = await _first(
                tel.subscribe_position_velocity_ned(),
                lambda p, t=p_ned: (
                    math.dist((p.position.north_m, p.position.east_m, p.position.down_m), t) < 0.3
                ),
                20.0,
            )
            err = math.dist((pv.position.north_m, pv.position.east_m, pv.position.down_m), p_ned)
            worst = max(worst, err)
            print(
                f"corner {i}: ENU ({east:.1f}, {north:.1f}, {altitude_m:.1f}) m reached within {err:.2f} m"
            )
        await asyncio.wait_for(offboard.stop(), 5.0)
        await asyncio.wait_for(action.land(), 5.0)
        await _first(tel.subscribe_in_air(), lambda a: not a, 40.0)
        print("landed")
        return worst


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--side", type=float, default=4.0, help="square side [m]")
    ap.add_argument("--altitude", type=float, default=3.0, help="altitude above home [m]")
    ap.add_argument("--url", default=None, help="fly a vehicle already running at this MAVSDK URL")
    args = ap.parse_args()
    if args.url:
        asyncio.run(fly(args.url, args.side, args.altitude))
        return 0
    port = _free_udp_port()
    server = MavlinkServer(
        SimVehicle(), bind_host="127.0.0.1", bind_port=0, target=("127.0.0.1", port)
    )
    server.start()
    try:
        asyncio.run(fly(f"udpin://127.0.0.1:{port}", args.side, args.altitude))
    finally:
        server.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
