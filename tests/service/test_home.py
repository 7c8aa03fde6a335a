"""The geofence is centred on PX4's real HOME_POSITION, never on a guess (issue 12: after a
restart in the air the fence centre was 11.6 m off, from 'the point below the vehicle')."""

from __future__ import annotations

import socket

import numpy as np
import pytest

from darhp.sim.vehicle.px4 import SimVehicle

pytestmark = pytest.mark.slow
HOVER_NED_M = np.array([9.0, -6.0, -5.0])  # 10.8 m from home, 5 m up


def test_restart_in_the_air_waits_for_home_position_and_centres_the_fence_on_it(
    free_port, straight_track, sim_vehicle, world_publisher, service_config, service_thread
) -> None:
    sim = SimVehicle()
    sim.start_hovering(HOVER_NED_M)
    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    track = straight_track(
        np.array([-4.0, 9.0, 0.0]), 0.0, 10.0, 60.0
    )  # east of the hover point in ENU
    with sim_vehicle(sim=sim, home_delay_s=4.0) as veh, world_publisher(endpoint, track):
        with veh.server.locked() as v:
            home_ned = v.home.p_ned_m.copy()
        cfg = service_config(veh.port, endpoint, vehicle={"health_timeout_s": 30.0})
        with service_thread(cfg) as svc:
            assert svc.wait_state({"entering_offboard", "chasing"}, 40.0), svc.visited()
            service = svc.service
            # it waited for the late HOME_POSITION ...
            left = next(tr.stamp_s for tr in service.sm.history if tr.src.value == "waiting_health")
            assert (
                left - veh.server.boot_mono_s >= 4.0 - 0.1
            )  # HOME_POSITION is withheld from the server's start
            # ... and the fence is centred on it, not below the vehicle (10.8 m away)
            frame = cfg.vehicle.frame.map_frame()
            np.testing.assert_allclose(
                service.fence.home_enu_m[:2], frame.point_from_ned(home_ned)[:2], atol=0.05
            )
            assert service.link.telemetry.home().has_global
            # in flight PX4 re-sends home with a wandering altitude (the harness's sim does
            # too): the fence keeps its altitude band
            tel = service.link.telemetry
            z0 = float(service.fence.home_enu_m[2])
            assert veh.wait(lambda: tel.home_altitude_spread_m > 0.1, 8.0), (
                "the sim's home altitude did not wander"
            )
            assert service.fence_updates == 0 and float(service.fence.home_enu_m[2]) == z0
            # PX4 moves home (it sets it again at arming; here a DO_SET_HOME): the fence follows
            with veh.server.locked() as v:
                lat, lon, alt = v.local_to_global(np.array([3.0, 4.0, 0.0]))
                v.set_home(lat, lon, alt)
                new_home = v.home.p_ned_m.copy()
            assert veh.wait(lambda: service.fence_updates == 1, 5.0)
            # (horizontally exact; its altitude is the wandering one of the message that moved it)
            np.testing.assert_allclose(
                service.fence.home_enu_m[:2], frame.point_from_ned(new_home)[:2], atol=0.05
            )
            assert abs(service.fence.home_enu_m[2] - frame.point_from_ned(new_home)[2]) < 4 * 0.6
            np.testing.assert_allclose(service.command_fence.home_enu_m, service.fence.home_enu_m)
            assert svc.stop() == 0
