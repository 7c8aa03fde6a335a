"""``darhp run`` as a real process: SIGTERM mid-flight, then a restart while airborne.

The simulated vehicle and the world run in the test process; the service is a child
process speaking MAVLink over UDP and zenoh over loopback, with a real AF_UNIX datagram
socket standing in for systemd's notify socket.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytestmark = pytest.mark.slow


def _config(tmp_path: Path, vehicle_port: int, endpoint: str) -> Path:
    p = tmp_path / "darhp.toml"
    p.write_text(f"""
[vehicle]
address = "udpin://127.0.0.1:{vehicle_port}"
connect_timeout_s = 30.0
[safety]
geofence_radius_m = 80.0
[comms.zenoh]
mode = "peer"
auto_discovery = false
connect_endpoints = ["{endpoint}"]
multicast_scouting = false
gossip_scouting = false
connect_retry_period_ms = 100
""")
    return p


def _start(config: Path, log: Path, notify: Any, *extra: str) -> subprocess.Popen:
    env = dict(
        os.environ, NOTIFY_SOCKET=notify.address, WATCHDOG_USEC="2000000", PYTHONUNBUFFERED="1"
    )
    return subprocess.Popen(
        [
            sys.executable,
            "-X",
            "faulthandler",
            "-m",
            "darhp",
            "run",
            "--config",
            str(config),
            *extra,
        ],
        stdout=subprocess.DEVNULL,
        stderr=log.open("w"),
        env=env,
        cwd=Path(__file__).resolve().parents[2],
    )


def _first_mode_after(veh: Any, t0: float, exclude: str = "OFFBOARD") -> str | None:
    for _, mode, _, _ in veh.log_since(t0):
        if mode != exclude:
            return mode
    return None


def test_sigterm_mid_flight_then_restart_while_airborne(
    tmp_path: Path, free_port, straight_track, sim_vehicle, world_publisher, notify_socket
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    track = straight_track(np.array([6.0, 0.0, 0.0]), 0.0, 40.0, 60.0)
    notify = notify_socket
    procs: list[subprocess.Popen] = []
    try:
        with sim_vehicle() as veh, world_publisher(endpoint, track) as world:
            config = _config(tmp_path, veh.port, endpoint)
            log1 = tmp_path / "run1.log"
            procs.append(_start(config, log1, notify))
            assert veh.wait(lambda: veh.mode_name() == "OFFBOARD", 90.0), log1.read_text()[-3000:]
            world.start_walk()  # (no distance assertions here: a cold planner may hold a while)
            t_chase = time.monotonic()
            assert veh.wait(
                lambda: veh.log_since(t_chase) and len(veh.log_since(t_chase)) > 20, 10.0
            )

            # SIGTERM mid-flight: hold (not PX4's offboard-loss failsafe), exit 0
            t_term = time.monotonic()
            procs[0].send_signal(signal.SIGTERM)
            assert procs[0].wait(timeout=15.0) == 0, log1.read_text()[-3000:]
            assert veh.wait(lambda: _first_mode_after(veh, t_term) is not None, 5.0)
            assert _first_mode_after(veh, t_term) == "AUTO.LOITER"
            text1 = log1.read_text()
            assert "SIGTERM: stopping (hold)" in text1 and "hold commanded" in text1
            assert any(g.startswith("READY=1") for g in notify.received)
            assert any(g.startswith("STOPPING=1") for g in notify.received)

            # restart while airborne: no arming, no takeoff, back into OFFBOARD
            t_restart = time.monotonic()
            log2 = tmp_path / "run2.log"
            procs.append(_start(config, log2, notify, "--stop-action", "land"))
            assert veh.wait(lambda: veh.mode_name() == "OFFBOARD", 90.0), log2.read_text()[-3000:]
            since = veh.log_since(t_restart)
            assert all(armed for _, _, armed, _ in since), "vehicle was disarmed across the restart"
            assert min(-p[2] for _, _, _, p in since) > 1.0, "vehicle came down across the restart"
            text2 = log2.read_text()
            assert "skipping arm and takeoff" in text2
            assert "-> arming" not in text2 and "-> taking_off" not in text2

            t_term2 = time.monotonic()
            procs[1].send_signal(signal.SIGTERM)
            assert procs[1].wait(timeout=15.0) == 0, log2.read_text()[-3000:]
            assert veh.wait(lambda: _first_mode_after(veh, t_term2) is not None, 5.0)
            assert _first_mode_after(veh, t_term2) == "AUTO.LAND"
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(5.0)
