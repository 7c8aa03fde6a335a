"""Start-up failures end cleanly with a clear state and exit code (no crash, no arming)."""

from __future__ import annotations

import socket

import numpy as np
import pytest

pytestmark = pytest.mark.slow


@pytest.fixture
def endpoint(free_port, straight_track, world_publisher):
    """A world on a fresh loopback endpoint whose actor stands 6 m east (it never walks)."""
    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    with world_publisher(endpoint, straight_track(np.array([6.0, 0, 0]), 0.0, 10.0, 10.0)):
        yield endpoint


@pytest.fixture
def veh(endpoint, sim_vehicle):
    """The simulated vehicle on the ground, beside that world."""
    with sim_vehicle() as v:
        yield v


def test_no_gps_times_out_waiting_for_health(endpoint, veh, service_config, service_thread) -> None:
    veh.server.set_gps_fix(False)
    cfg = service_config(veh.port, endpoint, vehicle={"health_timeout_s": 3.0})
    with service_thread(cfg) as svc:
        assert svc.wait_state("failed", 20.0), svc.visited()
        assert svc.stop() == 3
    assert svc.visited() == ["connecting", "waiting_health", "failed"]
    assert "health" in svc.service.reason
    assert not veh.truth().armed


def test_arming_refused_fails_on_the_ground(endpoint, veh, service_config, service_thread) -> None:
    veh.server.reject_arming(-1)
    cfg = service_config(veh.port, endpoint)
    with service_thread(cfg) as svc:
        assert svc.wait_state("failed", 30.0), svc.visited()
        assert svc.stop() == 3
    assert svc.visited()[-2:] == ["arming", "failed"]
    assert "arm" in svc.service.reason
    assert not veh.truth().armed


def test_no_autopilot_times_out_connecting(
    endpoint, free_port, service_config, service_thread
) -> None:
    port = free_port(socket.SOCK_DGRAM)  # nobody sends there
    cfg = service_config(port, endpoint, vehicle={"connect_timeout_s": 2.0})
    with service_thread(cfg) as svc:
        assert svc.wait_state("failed", 20.0), svc.visited()
        assert svc.stop() == 3
    assert "no autopilot heartbeat" in svc.service.reason


def test_pilot_mode_change_during_takeoff_is_not_fought(
    endpoint, veh, service_config, service_thread
) -> None:
    cfg = service_config(veh.port, endpoint, vehicle={"takeoff_altitude_m": 8.0})
    with service_thread(cfg) as svc:
        assert svc.wait_state("taking_off", 30.0), svc.visited()
        assert veh.wait(lambda: veh.mode_name() == "AUTO.TAKEOFF", 10.0)
        veh.server.pilot_mode_change("POSCTL")
        assert svc.wait_state("pilot_override", 10.0), svc.visited()
        assert not veh.wait(lambda: veh.mode_name() != "POSCTL", 2.0)
        assert not svc.service.streamer.active.is_set()
        assert svc.stop() == 0
    assert svc.visited()[-4:] == ["taking_off", "pilot_override", "stopping", "stopped"]
    assert veh.mode_name() == "POSCTL" and veh.truth().armed
