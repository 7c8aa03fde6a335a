"""The closed loop against a real PX4 SITL (SIH quadrotor), when ``DARHP_PX4_URL`` is set.

Start PX4 first, e.g. ``make px4_sitl sihsim_quadx`` in PX4-Autopilot (it sends the
offboard link to UDP 14540), then::

    DARHP_PX4_URL=udpin://0.0.0.0:14540 pytest -m px4_sitl tests/service/test_px4_sitl.py

The world (actor + its cloud, no map) is published over zenoh on a test endpoint, the
service flies PX4 through MAVSDK and is stopped into HOLD at the end. PX4 must be on the
ground and disarmed (or hovering: the service then skips arming and takeoff).
"""

from __future__ import annotations

import os
import socket
import time

import numpy as np
import pytest

from darhp.service.vehicle_link import FlightMode
from tests.service.harness import ServiceThread, World, free_port, service_config, straight_track

URL = os.environ.get("DARHP_PX4_URL", "")
pytestmark = [
    pytest.mark.px4_sitl,
    pytest.mark.skipif(not URL, reason="set DARHP_PX4_URL (e.g. udpin://0.0.0.0:14540) to fly a real PX4 SITL"),
]


def _url(url: str) -> str:
    # accept the udp://:14540 spelling as well as MAVSDK's udpin://0.0.0.0:14540
    if url.startswith("udp://:"):
        return "udpin://0.0.0.0:" + url.rsplit(":", 1)[1]
    return url


def test_px4_sitl_closed_loop() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    track = straight_track(np.array([6.0, 0.0, 0.0]), 0.0, 30.0, 40.0)
    with World(endpoint, track) as world:
        cfg = service_config(0, endpoint, vehicle={"address": _url(URL), "connect_timeout_s": 30.0,
                                                   "health_timeout_s": 60.0})
        with ServiceThread(cfg) as svc:
            assert svc.wait_state("chasing", 120.0), f"never chased: {svc.visited()}"
            world.start_walk()
            service = svc.service
            t0 = time.monotonic()
            dists = []
            while time.monotonic() - t0 < 20.0:
                vs = service._vehicle_state_enu()
                if vs is not None and time.monotonic() - t0 > 6.0:
                    a = world.actor_p_enu_m() + np.array([0.0, 0.0, cfg.planner.view_sphere.target_height_m])
                    dists.append(float(np.linalg.norm(vs.p_enu_m - a)))
                    q, _ = service.fence.clip(vs.p_enu_m)
                    assert np.linalg.norm(q - vs.p_enu_m) < 0.5
                assert service.link.telemetry.flight_mode == FlightMode.OFFBOARD
                time.sleep(0.2)
            assert service.planner_thread.stats.replans >= 3
            assert abs(float(np.median(dists)) - cfg.planner.view_sphere.r_d_m) < 2.0
            assert svc.stop() == 0
            assert svc.visited()[-3:] == ["stopping", "holding", "stopped"]
