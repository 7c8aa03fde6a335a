"""Failsafes, each triggered by injecting its fault into one closed-loop flight (no map:
that is itself the "no map yet" failsafe), with the real planner, MAVSDK over UDP to
S2's simulated PX4 and zenoh inputs. The tests share one flight and run in file order.
"""

from __future__ import annotations

import logging
import math
import socket
import threading
import time
from typing import Any

import numpy as np
import pytest

from darhp.planner.rhp import RecedingHorizonPlanner
from darhp.service.config import DarhpConfig
from darhp.service.sdnotify import SdNotifier

pytestmark = pytest.mark.slow


class FaultyPlanner(RecedingHorizonPlanner):
    """The real planner, which raises while ``fail`` is set and blocks while ``block`` is set."""

    def __init__(self, cfg: DarhpConfig) -> None:
        super().__init__(cfg.planner, timer=time.perf_counter)
        self.fail = threading.Event()
        self.block = threading.Event()
        self.raised = 0

    def step(self, history, now_s, vehicle):
        while self.block.is_set():
            time.sleep(0.05)
        if self.fail.is_set():
            self.raised += 1
            raise RuntimeError("injected planner fault")
        return super().step(history, now_s, vehicle)


class Flight:
    def __init__(self, endpoint: str, track: object, notify: Any) -> None:
        self.endpoint = endpoint
        self.track = track
        self.notify = notify  # the notify_socket fixture

    def datagrams(self) -> list[str]:
        """sd_notify datagrams received since the last call."""
        return list(self.notify.datagrams())


@pytest.fixture(scope="module")
def flight(
    free_port,
    straight_track,
    sim_vehicle,
    world_publisher,
    service_config,
    service_thread,
    notify_socket,
):
    f = Flight(
        f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}",
        straight_track(np.array([6.0, 0.0, 0.0]), 0.0, 60.0, 120.0),
        notify_socket,
    )
    # PX4 set up as deploy/README.md recommends: offboard loss -> Hold (COM_OBL_RC_ACT 5)
    with (
        sim_vehicle(params={"COM_OBL_RC_ACT": 5}) as veh,
        world_publisher(f.endpoint, f.track) as world,
    ):
        cfg = service_config(
            veh.port,
            f.endpoint,
            safety={
                "target_lost_timeout_s": 1.0,
                "planner_stall_timeout_s": 2.0,
                "geofence_radius_m": 80.0,
            },
        )
        planner = FaultyPlanner(cfg)
        notifier = SdNotifier({"NOTIFY_SOCKET": f.notify.address, "WATCHDOG_USEC": "400000"})
        with service_thread(cfg, planner=planner, notifier=notifier) as svc:
            f.veh, f.world, f.svc, f.planner, f.cfg = veh, world, svc, planner, cfg
            assert svc.wait_state("chasing", 60.0), f"never chased: {svc.visited()}"
            assert veh.wait(lambda: svc.service.planner_thread.stats.replans > 0, 60.0)
            world.start_walk()
            yield f
            svc.stop()


def _chasing(f: Flight, timeout_s: float = 20.0) -> None:
    assert f.svc.wait_state("chasing", timeout_s), (
        f"not chasing: {f.svc.state}, {f.svc.visited()[-6:]}"
    )


def test_ready_and_watchdog_notifications(flight: Flight) -> None:
    _chasing(flight)
    # the status datagram follows the state change on the service's next status tick
    grams: list[str] = []

    def status_chasing() -> bool:
        grams.extend(flight.datagrams())
        return any(g.startswith("STATUS=chasing") for g in grams)

    assert flight.veh.wait(status_chasing, 10.0), grams
    assert grams[0].startswith("READY=1"), grams[:3]
    assert "WATCHDOG=1" in grams


def test_no_map_chases_without_detectability(flight: Flight) -> None:
    _chasing(flight)
    service = flight.svc.service
    assert flight.veh.wait(lambda: service.planner_thread.stats.replans > 0, 10.0)
    assert service.planner_thread.stats.lambda_used == 0.0
    status = service.status()
    assert status["detectability"].startswith("off (no map")
    assert flight.veh.mode_name() == "OFFBOARD"


def test_target_lost_holds_at_a_safe_distance_facing_the_last_position(flight: Flight) -> None:
    f = flight
    _chasing(f)
    f.world.paused.set()
    try:
        assert f.svc.wait_state("target_lost", 10.0)
        service = f.svc.service
        last = service.planner_thread.last_actor_p_enu_m.copy()
        frame = f.cfg.vehicle.frame.map_frame()
        hold_m = f.cfg.safety.hold_distance_m

        def settled() -> bool:
            s = f.veh.truth()
            p = frame.point_from_ned(s.position_ned_m)
            d = math.hypot(*(p[:2] - last[:2]))
            bearing_ned = math.atan2(*(frame.point_to_ned(last)[:2] - s.position_ned_m[:2])[::-1])
            yaw_err = abs((s.yaw_rad - bearing_ned + math.pi) % (2 * math.pi) - math.pi)
            return (
                d >= hold_m - 0.3
                and yaw_err < math.radians(10)
                and np.linalg.norm(s.velocity_ned_m_s) < 0.3
            )

        assert f.veh.wait(settled, 10.0), "did not settle at the hold distance facing the actor"
        assert f.veh.mode_name() == "OFFBOARD"
    finally:
        f.world.paused.clear()
    _chasing(f, 10.0)


def test_planner_exception_keeps_last_plan_then_holds(flight: Flight) -> None:
    f = flight
    _chasing(f)
    service = f.svc.service
    t_fault = time.monotonic()
    f.planner.fail.set()
    try:
        assert f.svc.wait_state("no_plan", 3.0 * f.cfg.planner.horizon_s)
        plan = service.planner_thread.plan
        # the last valid plan flew until it ran out (its end is in the input clock)
        assert service.clock.now() >= plan.t_end_s
        assert f.planner.raised > 0 and service.planner_thread.stats.exceptions > 0
        assert service.planner_thread.is_alive()
        assert f.veh.mode_name() == "OFFBOARD"
        assert all(m == "OFFBOARD" for _, m, _, _ in f.veh.log_since(t_fault))
    finally:
        f.planner.fail.clear()
    _chasing(f, 10.0)


def test_planner_stall_withholds_the_watchdog(flight: Flight) -> None:
    f = flight
    _chasing(f)
    service = f.svc.service
    f.planner.block.set()
    try:
        assert f.veh.wait(lambda: not service.healthy()[0], 10.0)
        assert service.healthy()[1] == "planner thread dead or stalled"
        f.datagrams()  # drain
        # while unhealthy, no WATCHDOG=1 arrives (the interval is 0.2 s: 5 would be due in 1 s)
        assert not f.veh.wait(lambda: "WATCHDOG=1" in f.datagrams(), 1.0)
    finally:
        f.planner.block.clear()
    assert f.veh.wait(lambda: "WATCHDOG=1" in f.datagrams(), 5.0)
    _chasing(f, 10.0)


def _received_after(f: Flight, t_mono_s: float, window_s: float) -> int:
    """Setpoints the simulated PX4 receives from ``t_mono_s`` on, over ``window_s``."""
    while time.monotonic() < t_mono_s:
        time.sleep(0.01)
    n0 = f.veh.setpoints_received()
    time.sleep(window_s)
    return f.veh.setpoints_received() - n0


def _transition_time(f: Flight, dst: str, after_s: float) -> float:
    for tr in f.svc.service.sm.history:
        if tr.dst.value == dst and tr.stamp_s >= after_s:
            return tr.stamp_s
    raise AssertionError(f"no transition to {dst}")


def test_px4_failsafe_params_were_read_at_start_up(flight: Flight) -> None:
    service = flight.svc.service
    assert service.px4_params["COM_OBL_RC_ACT"] == 5 and service.px4_params["COM_OF_LOSS_T"] == 1.0
    assert {"COM_RC_IN_MODE", "NAV_DLL_ACT"} <= set(service.px4_params)
    assert [fd.param for fd in service.param_findings if fd.severity != "info"] == []


def test_link_loss_resumes_without_rearming(
    flight: Flight, caplog: pytest.LogCaptureFixture
) -> None:
    f = flight
    _chasing(f)
    caplog.set_level(logging.INFO, logger="darhp.service.run")
    t_fault = time.monotonic()
    n_before = len(f.svc.visited())
    f.veh.server.kill_link(3.0)
    assert f.svc.wait_state("link_lost", 5.0)
    _chasing(f, 20.0)
    log = f.veh.log_since(t_fault)
    assert all(armed for _, _, armed, _ in log), "vehicle was disarmed"
    modes = [m for _, m, _, _ in log]
    assert (
        "AUTO.LOITER" in modes
    )  # PX4's offboard-loss failsafe (COM_OBL_RC_ACT = 5: Hold) meanwhile
    after = f.svc.visited()[n_before:]
    assert "link_lost" in after and "arming" not in after and "taking_off" not in after, after
    assert f.veh.mode_name() == "OFFBOARD"
    # the link was not "back" before it was (issue 12: MAVSDK's connection state turning
    # False counted as telemetry: "link back after 1.4 s but no heartbeat yet")
    assert "but no heartbeat yet" not in caplog.text
    back = _transition_time(f, "entering_offboard", t_fault)
    assert back >= t_fault + 3.0 - 0.2, f"left link_lost {back - t_fault:.2f} s into a 3 s loss"


def test_one_way_link_loss_ends_the_stale_setpoints(flight: Flight) -> None:
    """Telemetry lost, our setpoints still arriving: MAVSDK used to re-send the last one at
    20 Hz, so PX4 stayed in OFFBOARD flying a stale setpoint with its feed-forward."""
    f = flight
    _chasing(f)
    t_fault = time.monotonic()
    f.veh.server.set_drop("tx", 1.0)  # the vehicle's messages are lost, ours still reach it
    try:
        assert f.svc.wait_state("link_lost", 5.0)
        lost = _transition_time(f, "link_lost", t_fault)
        assert _received_after(f, lost + 0.3, 1.0) == 0, "setpoints kept reaching the vehicle"
        # so PX4 took its own offboard-loss action
        assert f.veh.wait(lambda: f.veh.mode_name() == "AUTO.LOITER", 3.0), f.veh.mode_name()
    finally:
        f.veh.server.set_drop("tx", 0.0)
    _chasing(f, 20.0)
    assert f.veh.mode_name() == "OFFBOARD"


def test_link_back_in_posctl_is_a_pilot_not_taken_over(flight: Flight) -> None:
    """With PX4's default COM_OBL_RC_ACT = 0 an offboard loss ends in POSCTL, which is also
    where a pilot would be: the service stays passive until the operator asks."""
    f = flight
    _chasing(f)
    with f.veh.server.locked() as v:
        v.params.set("COM_OBL_RC_ACT", 0)
    try:
        f.veh.server.kill_link(3.0)
        assert f.svc.wait_state("link_lost", 5.0)
        assert f.svc.wait_state("pilot_override", 15.0), f.svc.visited()[-5:]
        assert f.veh.mode_name() == "POSCTL"
        t = time.monotonic()
        assert _received_after(f, t, 1.5) == 0 and f.veh.mode_name() == "POSCTL"
        assert f.svc.state == "pilot_override"
    finally:
        with f.veh.server.locked() as v:
            v.params.set("COM_OBL_RC_ACT", 5)
    f.svc.call(f.svc.service.request_resume)
    _chasing(f, 15.0)


def test_pilot_override_is_never_fought(flight: Flight, caplog: pytest.LogCaptureFixture) -> None:
    f = flight
    _chasing(f)
    service = f.svc.service
    t_switch = time.monotonic()
    f.veh.server.pilot_mode_change("POSCTL")
    assert f.svc.wait_state("pilot_override", 5.0)
    sent = service.streamer.stats.sent
    assert not service.streamer.active.is_set()
    # nothing reaches PX4 any more, not even MAVSDK's re-sent last setpoint
    passive = _transition_time(f, "pilot_override", t_switch)
    assert _received_after(f, passive + 0.3, 1.5) == 0
    # the service does not take control back by itself
    assert not f.veh.wait(lambda: f.veh.mode_name() != "POSCTL", 3.0)
    assert service.streamer.stats.sent == sent
    assert f.svc.state == "pilot_override"
    # until the operator asks (SIGUSR1 in production); PX4 refuses the first OFFBOARD request
    # (acked ACCEPTED first, then rejected): the service sees the mode unchanged and retries
    f.veh.server.deny_offboard(1)
    f.svc.call(service.request_resume)
    caplog.set_level(logging.WARNING, logger="darhp.service.run")
    _chasing(f, 15.0)
    assert f.veh.mode_name() == "OFFBOARD"
    assert "OFFBOARD attempt 1 failed" in caplog.text


def test_stop_leaves_offboard_into_hold(flight: Flight) -> None:
    f = flight
    _chasing(f)
    assert f.svc.stop() == 0
    assert f.svc.visited()[-3:] == ["stopping", "holding", "stopped"]
    assert f.veh.wait(lambda: f.veh.mode_name() == "AUTO.LOITER", 3.0)
    grams = f.datagrams()
    assert any(g.startswith("STOPPING=1") for g in grams), grams


def test_harness_comms_helpers_are_loopback_only(comms_config) -> None:
    cfg = comms_config("tcp/127.0.0.1:1", listen=True)
    assert cfg.zenoh.listen_endpoints == ("tcp/127.0.0.1:1",) and not cfg.zenoh.auto_discovery
