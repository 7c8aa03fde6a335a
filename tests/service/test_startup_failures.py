"""Start-up failures end cleanly with a clear state and exit code (no crash, no arming)."""

from __future__ import annotations

import socket

import numpy as np
import pytest

from tests.service.harness import (
    ServiceThread,
    Vehicle,
    World,
    free_port,
    service_config,
    straight_track,
)

pytestmark = pytest.mark.slow


def _endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"


def test_no_gps_times_out_waiting_for_health() -> None:
    ep = _endpoint()
    with Vehicle() as veh, World(ep, straight_track(np.array([6.0, 0, 0]), 0.0, 10.0, 10.0)):
        veh.server.set_gps_fix(False)
        cfg = service_config(veh.port, ep, vehicle={"health_timeout_s": 3.0})
        with ServiceThread(cfg) as svc:
            assert svc.wait_state("failed", 20.0), svc.visited()
            assert svc.stop() == 3
        assert svc.visited() == ["connecting", "waiting_health", "failed"]
        assert "health" in svc.service.reason
        assert not veh.truth().armed


def test_arming_refused_fails_on_the_ground() -> None:
    ep = _endpoint()
    with Vehicle() as veh, World(ep, straight_track(np.array([6.0, 0, 0]), 0.0, 10.0, 10.0)):
        veh.server.reject_arming(-1)
        cfg = service_config(veh.port, ep)
        with ServiceThread(cfg) as svc:
            assert svc.wait_state("failed", 30.0), svc.visited()
            assert svc.stop() == 3
        assert svc.visited()[-2:] == ["arming", "failed"]
        assert "arm" in svc.service.reason
        assert not veh.truth().armed


def test_no_autopilot_times_out_connecting() -> None:
    ep = _endpoint()
    port = free_port()  # nobody sends there
    with World(ep, straight_track(np.array([6.0, 0, 0]), 0.0, 10.0, 10.0)):
        cfg = service_config(port, ep, vehicle={"connect_timeout_s": 2.0})
        with ServiceThread(cfg) as svc:
            assert svc.wait_state("failed", 20.0), svc.visited()
            assert svc.stop() == 3
        assert "no autopilot heartbeat" in svc.service.reason


def test_pilot_mode_change_during_takeoff_is_not_fought() -> None:
    ep = _endpoint()
    with Vehicle() as veh, World(ep, straight_track(np.array([6.0, 0, 0]), 0.0, 10.0, 10.0)):
        cfg = service_config(veh.port, ep, vehicle={"takeoff_altitude_m": 8.0})
        with ServiceThread(cfg) as svc:
            assert svc.wait_state("taking_off", 30.0), svc.visited()
            assert veh.wait(lambda: veh.mode_name() == "AUTO.TAKEOFF", 10.0)
            veh.server.pilot_mode_change("POSCTL")
            assert svc.wait_state("pilot_override", 10.0), svc.visited()
            assert not veh.wait(lambda: veh.mode_name() != "POSCTL", 2.0)
            assert not svc.service.streamer.active.is_set()
            assert svc.stop() == 0
        assert svc.visited()[-4:] == ["taking_off", "pilot_override", "stopping", "stopped"]
        assert veh.mode_name() == "POSCTL" and veh.truth().armed
