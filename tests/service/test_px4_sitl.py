"""The closed loop and each failsafe against a real PX4 SITL (SIH quadrotor), when
``DARHP_PX4_URL`` is set (CI skips them; ``service/README.md`` says how to run them).

PX4 must be on the ground and disarmed at the start (``PX4_FRESH=1 start.sh``). The tests
share one flight and run in file order: the full chase over zenoh with the simulated world
(map, actor cloud, poses and the map's geodetic origin, aligned through PX4's real
HOME_POSITION), target lost, a pilot (GCS) taking over, link loss, stop into HOLD, then
``darhp run`` as a process: restart in the air, SIGTERM, and PX4 stopped under it. What PX4
does is read from its own GCS link (a pymavlink sniffer on UDP 14550) and its shell
(``uorb top offboard_control_mode``: the rate PX4 receives setpoints at), independently of
MAVSDK. ``DARHP_PX4_ROOTFS`` (the build's rootfs) enables the shell checks, link loss and
the offboard-loss parameter; ``DARHP_PX4_SCRIPTS`` (start.sh/stop.sh) enables stopping PX4.
``DARHP_PX4_RESULTS`` names a JSON file for the measured numbers.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil

URL = os.environ.get("DARHP_PX4_URL", "")
pytestmark = [
    pytest.mark.px4_sitl,
    pytest.mark.skipif(
        not URL, reason="set DARHP_PX4_URL (e.g. udpin://0.0.0.0:14540) to fly a real PX4 SITL"
    ),
]
REPO = Path(__file__).resolve().parents[2]
RESULTS: dict[str, Any] = {}

# PX4's shell commands and a MAVLink sniffer on PX4's GCS link (UDP 14550), which sees what
# PX4 does independently of MAVSDK. ``DARHP_PX4_ROOTFS`` is the PX4 SITL build's ``rootfs``
# folder (for ``bin/px4-*`` shell commands: parameters, ``uorb top``, ``mavlink stop/start``);
# ``DARHP_PX4_SCRIPTS`` the folder with ``start.sh``/``stop.sh`` (to stop and start PX4 itself).
ROOTFS = os.environ.get("DARHP_PX4_ROOTFS", "")
SCRIPTS = os.environ.get("DARHP_PX4_SCRIPTS", "")
PX4_MODES = {
    0x00060000: "OFFBOARD",
    0x00030000: "POSCTL",
    0x03040000: "AUTO.LOITER",
    0x02040000: "AUTO.TAKEOFF",
    0x06040000: "AUTO.LAND",
    0x00020000: "ALTCTL",
    0x05040000: "AUTO.RTL",
}


def shell(*args: str, timeout_s: float = 10.0) -> str:
    """Run ``bin/px4-<args[0]> args[1:]`` in the rootfs; its stdout."""
    if not ROOTFS:
        raise RuntimeError("set DARHP_PX4_ROOTFS")
    out = subprocess.run(
        [str(Path(ROOTFS).parent / "bin" / f"px4-{args[0]}"), *args[1:]],
        cwd=ROOTFS,
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )
    return out.stdout + out.stderr


def offboard_rate_hz() -> float:
    """The rate PX4 receives offboard setpoints at (uORB offboard_control_mode), Hz."""
    text = re.sub(r"\x1b\[[0-9;]*[A-Za-z]", "", shell("uorb", "top", "-1", "offboard_control_mode"))
    for line in text.splitlines():
        parts = line.split()
        if parts and parts[0] == "offboard_control_mode" and len(parts) >= 4:
            return float(parts[3])
    return 0.0


def set_param(name: str, value: float) -> None:
    shell("param", "set", name, str(value))


@dataclass
class Sniffer:
    """Records PX4's heartbeat mode, local position and position target on the GCS link."""

    wait_for: Any = None  # the suite's ``wait_for`` fixture
    port: int = 14550
    modes: list[tuple[float, str, bool]] = field(default_factory=list)  # (monotonic, mode, armed)
    positions: list[tuple[float, tuple[float, float, float]]] = field(default_factory=list)
    targets: list[tuple[float, tuple[float, float, float]]] = field(default_factory=list)
    texts: list[tuple[float, str]] = field(default_factory=list)
    home: Any = None

    def __post_init__(self) -> None:
        self._stop = threading.Event()
        self._conn = mavutil.mavlink_connection(
            f"udpin:0.0.0.0:{self.port}", source_system=254, source_component=190
        )
        self._thread = threading.Thread(target=self._run, name="px4-sniffer", daemon=True)

    def __enter__(self) -> Sniffer:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self._conn.close()

    def _request(self) -> None:
        m = self._conn.mav
        for msg_id in (32, 85):  # LOCAL_POSITION_NED, POSITION_TARGET_LOCAL_NED at 20 Hz
            m.command_long_send(
                1, 1, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 50_000, 0, 0, 0, 0, 0
            )
        m.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 242, 0, 0, 0, 0, 0, 0)

    def _run(self) -> None:
        next_hb = 0.0
        requested = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb and self._conn.target_system:
                self._conn.mav.heartbeat_send(
                    mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0
                )
                next_hb = now + 1.0
                if now - requested > 5.0:
                    self._request()
                    requested = now
            msg = self._conn.recv_match(blocking=True, timeout=0.2)
            if msg is None:
                continue
            t = time.monotonic()
            kind = msg.get_type()
            if kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
                self.modes.append(
                    (
                        t,
                        PX4_MODES.get(msg.custom_mode, hex(msg.custom_mode)),
                        bool(msg.base_mode & 0x80),
                    )
                )
            elif kind == "LOCAL_POSITION_NED":
                self.positions.append((t, (msg.x, msg.y, msg.z)))
            elif kind == "POSITION_TARGET_LOCAL_NED":
                self.targets.append((t, (msg.x, msg.y, msg.z)))
            elif kind == "HOME_POSITION":
                self.home = msg
            elif kind == "STATUSTEXT":
                self.texts.append((t, msg.text))

    def mode(self) -> str | None:
        return self.modes[-1][1] if self.modes else None

    def first_mode_after(self, t0: float, exclude: str = "OFFBOARD") -> tuple[float, str] | None:
        for t, m, _ in list(self.modes):
            if t >= t0 and m != exclude:
                return t, m
        return None

    def wait(self, cond: Any, timeout_s: float) -> bool:
        return bool(self.wait_for(cond, timeout_s))


def _url(url: str) -> str:
    # accept the udp://:14540 spelling as well as MAVSDK's udpin://0.0.0.0:14540
    if url.startswith("udp://:"):
        return "udpin://0.0.0.0:" + url.rsplit(":", 1)[1]
    return url


def _record(name: str, **values: Any) -> None:
    RESULTS[name] = values
    path = os.environ.get("DARHP_PX4_RESULTS")
    if path:
        Path(path).write_text(json.dumps(RESULTS, indent=2, default=float))


class Flight:
    """Everything the tests share."""

    svc: Any
    world: Any
    sniffer: Any
    cfg: Any
    world_data: Any
    endpoint: str
    origin: Any


@pytest.fixture(scope="module")
def flight(free_port, wait_for, world_publisher, service_config, service_thread):
    from darhp.comms.map_origin import MapOriginPublisher
    from darhp.service.config import MapFrameConfig
    from darhp.sim.world.publisher import default_origin
    from darhp.sim.world.world import make_world

    f = Flight()
    f.world_data = make_world(0, points=50_000, duration_s=120.0)
    f.endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    with Sniffer(wait_for) as sniffer:
        assert sniffer.wait(lambda: sniffer.home is not None, 30.0), (
            "no HOME_POSITION on PX4's GCS link"
        )
        h = sniffer.home
        f.origin = default_origin(
            f.world_data, (h.latitude * 1e-7, h.longitude * 1e-7, h.altitude * 1e-3)
        )
        with (
            world_publisher(
                f.endpoint, f.world_data.track, map_cloud=f.world_data.background
            ) as world,
            MapOriginPublisher(world.session, world.cfg, f.origin),
        ):
            f.cfg = service_config(
                14540,
                f.endpoint,
                vehicle={
                    "address": _url(URL),
                    "connect_timeout_s": 30.0,
                    "health_timeout_s": 60.0,
                    "frame": MapFrameConfig(alignment="geodetic"),
                },
                safety={"geofence_radius_m": 80.0},
            )
            with service_thread(f.cfg) as svc:
                f.svc, f.world, f.sniffer = svc, world, sniffer
                yield f
                svc.stop()


def _chasing(f: Flight, timeout_s: float = 30.0) -> None:
    assert f.svc.wait_state("chasing", timeout_s), (
        f"not chasing: {f.svc.state}, {f.svc.visited()[-6:]}"
    )


def _shell_or_skip() -> None:

    if not ROOTFS:
        pytest.skip("set DARHP_PX4_ROOTFS to the PX4 build's rootfs for its shell commands")


def test_full_chase_over_zenoh_with_the_map(flight: Flight) -> None:
    from scipy.spatial import cKDTree

    f, svc = flight, flight.svc
    assert svc.wait_state("chasing", 180.0), f"never chased: {svc.visited()}"
    service = svc.service
    assert service.aligned and service.alignment["mode"] == "geodetic"
    # PX4's defaults (COM_OBL_RC_ACT 0: Position) are reported at start-up
    obl = service.px4_params.get("COM_OBL_RC_ACT")
    assert obl is not None
    assert (obl in (0, 1, 2)) == any(fd.param == "COM_OBL_RC_ACT" for fd in service.param_findings)
    assert service.warmup is not None and service.kernel_events_armed == 0
    f.world.start_walk()
    cfg = f.cfg
    tree = cKDTree(np.asarray(f.world_data.background.xyz, dtype=np.float64))
    t0 = time.monotonic()
    sent0 = service.streamer.stats.sent
    dists, clear, modes, rates, above_home = [], [], set(), [], []
    while time.monotonic() - t0 < 40.0:
        sp = service.streamer.last_setpoint_enu
        if sp is not None:
            above_home.append(float(sp.p_enu_m[2] - service.command_fence.home_enu_m[2]))
        vs = service._vehicle_state_enu()
        if vs is not None and time.monotonic() - t0 > 8.0:
            a = f.world.actor_p_enu_m() + np.array(
                [0.0, 0.0, cfg.planner.view_sphere.target_height_m]
            )
            dists.append(float(np.linalg.norm(vs.p_enu_m - a)))
            clear.append(float(tree.query(vs.p_enu_m)[0]))
            q, _ = service.fence.clip(vs.p_enu_m)
            assert np.linalg.norm(q - vs.p_enu_m) < 0.5
        modes.add(f.sniffer.mode())
        if ROOTFS and len(rates) < 3 and time.monotonic() - t0 > 10.0 * (len(rates) + 1):
            rates.append(offboard_rate_hz())
        time.sleep(0.2)
    st = service.streamer.stats
    iv = st.interval_summary()
    ps = service.planner_thread.stats.summary()
    # tracking: PX4's own position against its own position target, on its GCS link
    tp = [(t, np.array(p)) for t, p in f.sniffer.targets if t >= t0 + 8.0]
    pos = [(t, np.array(p)) for t, p in f.sniffer.positions if t >= t0 + 8.0]
    track_err = []
    if tp and pos:
        pt = np.array([t for t, _ in pos])
        pp = np.array([p for _, p in pos])
        for t, target in tp:
            i = int(np.clip(np.searchsorted(pt, t), 0, len(pt) - 1))
            track_err.append(float(np.linalg.norm(pp[i] - target)))
    _record(
        "chase",
        seconds=40.0,
        setpoints=st.sent - sent0,
        rate_hz=iv.get("rate_hz"),
        p50_ms=iv.get("p50_ms"),
        p99_ms=iv.get("p99_ms"),
        max_ms=iv.get("max_ms"),
        px4_offboard_rate_hz=rates,
        distance_to_actor_mean_m=float(np.mean(dists)),
        distance_to_actor_median_m=float(np.median(dists)),
        closest_to_map_m=float(np.min(clear)),
        px4_tracking_error_mean_m=float(np.mean(track_err)) if track_err else None,
        replans=ps["replans"],
        replan_ms_median=ps["replan_ms_median"],
        failures=ps["failures"],
        lambda_used=ps["lambda"],
        geofence_clips=st.geofence_clips,
        fence_updates=service.fence_updates,
        home_enu_m=[float(x) for x in service.fence.home_enu_m],
        setpoint_above_home_min_median_m=[float(np.min(above_home)), float(np.median(above_home))],
        command_fence_floor_m=service.command_fence.min_altitude_m,
        modes=sorted(m for m in modes if m),
        kernel_events_while_armed=service.kernel_events_armed,
        warmup_s=service.warmup.seconds,
        alignment=service.alignment,
        param_findings=[fd.text for fd in service.param_findings],
    )
    assert modes == {"OFFBOARD"}, modes
    assert ps["replans"] >= 5 and ps["lambda"] and ps["lambda"] > 0  # with the map
    assert abs(float(np.median(dists)) - cfg.planner.view_sphere.r_d_m) < 2.0
    assert min(clear) > 0.5
    assert service.kernel_events_armed == 0
    if rates:
        assert min(rates) >= 40.0, rates


def test_target_lost_holds_and_chases_again(flight: Flight) -> None:
    f = flight
    _chasing(f)
    t0 = time.monotonic()
    f.world.paused.set()
    try:
        assert f.svc.wait_state("target_lost", 5.0)
        detected = time.monotonic() - t0
        time.sleep(3.0)
        assert f.sniffer.mode() == "OFFBOARD" and f.svc.state == "target_lost"
    finally:
        f.world.paused.clear()
    _chasing(f, 15.0)
    _record(
        "target_lost",
        detected_after_s=detected,
        resumed_after_s=time.monotonic() - t0 - 3.0 - detected,
    )


def test_a_pilot_taking_over_is_not_fought_and_no_stale_setpoint_reaches_px4(
    flight: Flight,
) -> None:
    _shell_or_skip()
    from pymavlink import mavutil

    f = flight
    _chasing(f)
    assert offboard_rate_hz() > 20.0
    # a GCS switches PX4 to HOLD (AUTO.LOITER), as a pilot would
    t0 = time.monotonic()
    f.sniffer._conn.mav.command_long_send(
        1, 1, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 4, 3, 0, 0, 0, 0
    )
    assert f.svc.wait_state("pilot_override", 5.0), f.svc.visited()[-4:]
    passive = time.monotonic() - t0
    time.sleep(1.5)
    rate = offboard_rate_hz()  # MAVSDK's 20 Hz re-sending of the last setpoint ended too
    assert rate == 0.0, f"PX4 still receives setpoints at {rate} Hz"
    assert f.sniffer.mode() == "AUTO.LOITER"
    time.sleep(2.0)
    assert f.sniffer.mode() == "AUTO.LOITER" and f.svc.state == "pilot_override"
    f.svc.call(f.svc.service.request_resume)  # the operator's SIGUSR1
    _chasing(f, 20.0)
    _record("pilot_override", passive_after_s=passive, px4_offboard_rate_after_1_5_s_hz=rate)


def test_link_loss_then_resume_from_px4s_hold(flight: Flight) -> None:
    _shell_or_skip()

    f = flight
    _chasing(f)
    set_param("COM_OBL_RC_ACT", 5)  # the companion-computer setting deploy/README.md recommends
    t0 = time.monotonic()
    shell("mavlink", "stop", "-u", "14580")
    try:
        assert f.svc.wait_state("link_lost", 5.0), f.svc.visited()[-4:]
        detected = time.monotonic() - t0
        assert f.sniffer.wait(lambda: f.sniffer.mode() == "AUTO.LOITER", 5.0), f.sniffer.mode()
        px4_hold = (f.sniffer.first_mode_after(t0) or (float("nan"), ""))[0] - t0
        time.sleep(2.0)
        assert f.svc.state == "link_lost"  # no false "link back"
    finally:
        shell(
            "mavlink",
            "start",
            "-x",
            "-u",
            "14580",
            "-r",
            "4000000",
            "-f",
            "-m",
            "onboard",
            "-o",
            "14540",
        )
    t_back = time.monotonic()
    _chasing(f, 30.0)
    armed = all(a for t, _, a in f.sniffer.modes if t >= t0)
    assert armed
    _record(
        "link_loss",
        detected_after_s=detected,
        px4_hold_after_s=px4_hold,
        resumed_after_link_back_s=time.monotonic() - t_back,
    )


def test_stop_leaves_offboard_into_hold(flight: Flight) -> None:
    f = flight
    _chasing(f)
    t0 = time.monotonic()
    assert f.svc.stop() == 0
    assert f.svc.visited()[-3:] == ["stopping", "holding", "stopped"]
    assert f.sniffer.wait(lambda: f.sniffer.first_mode_after(t0) is not None, 5.0)
    t, mode = f.sniffer.first_mode_after(t0)
    assert mode == "AUTO.LOITER"
    _record("stop", hold_seen_after_s=t - t0)


# ------------------------------------------------------------------ darhp run as a process
def _config(tmp: Path, f: Flight) -> Path:
    p = tmp / "darhp.toml"
    p.write_text(f"""
[vehicle]
address = "{_url(URL)}"
connect_timeout_s = 30.0
health_timeout_s = 60.0
[vehicle.frame]
alignment = "geodetic"
[safety]
geofence_radius_m = 80.0
[comms.zenoh]
mode = "peer"
auto_discovery = false
connect_endpoints = ["{f.endpoint}"]
multicast_scouting = false
gossip_scouting = false
connect_retry_period_ms = 100
""")
    return p


def _start(config: Path, log: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "darhp", "-v", "run", "--config", str(config)],
        stdout=subprocess.DEVNULL,
        stderr=log.open("w"),
        cwd=REPO,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )


def test_restart_in_the_air_then_sigterm_holds(flight: Flight, tmp_path: Path) -> None:
    f = flight
    assert f.sniffer.mode() == "AUTO.LOITER"  # hovering after the previous test's stop
    config, log = _config(tmp_path, f), tmp_path / "run.log"
    t0 = time.monotonic()
    proc = _start(config, log)
    try:
        assert f.sniffer.wait(lambda: f.sniffer.mode() == "OFFBOARD", 90.0), log.read_text()[-3000:]
        took_over = time.monotonic() - t0
        time.sleep(8.0)
        assert all(a for t, _, a in f.sniffer.modes if t >= t0)
        t_term = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=15.0) == 0, log.read_text()[-3000:]
        assert f.sniffer.wait(lambda: f.sniffer.first_mode_after(t_term) is not None, 5.0)
        t_hold, mode = f.sniffer.first_mode_after(t_term)
        assert mode == "AUTO.LOITER"
        text = log.read_text()
        assert (
            "skipping arm and takeoff" in text
            and "SIGTERM: stopping (hold)" in text
            and "hold commanded" in text
        )
        _record(
            "restart_and_sigterm",
            took_over_after_start_s=took_over,
            sigterm_to_hold_seen_s=t_hold - t_term,
        )
    finally:
        if proc.poll() is None:
            proc.kill()


def test_px4_stopped_under_the_service(flight: Flight, tmp_path: Path) -> None:

    if not SCRIPTS:
        pytest.skip("set DARHP_PX4_SCRIPTS to the folder with PX4's start.sh/stop.sh")
    f = flight
    config, log = _config(tmp_path, f), tmp_path / "run.log"
    proc = _start(config, log)
    try:
        assert f.sniffer.wait(lambda: f.sniffer.mode() == "OFFBOARD", 90.0), log.read_text()[-3000:]
        time.sleep(3.0)
        t_stop = time.monotonic()
        subprocess.run([str(Path(SCRIPTS) / "stop.sh")], check=True, timeout=20)
        deadline = time.monotonic() + 10.0
        while "MAVLink link lost" not in log.read_text() and time.monotonic() < deadline:
            time.sleep(0.1)
        text = log.read_text()
        assert "MAVLink link lost" in text and proc.poll() is None
        time.sleep(3.0)
        text = log.read_text()
        # our own stream until the loss was detected fails too; after it, nothing may be sent
        failed_sends = text.split("MAVLink link lost", 1)[1].count("Sending message failed")
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=15.0) == 0, text[-3000:]
        assert "link is down" in log.read_text()
        _record(
            "px4_stopped",
            link_lost_logged_after_s=time.monotonic() - t_stop,
            mavsdk_sending_failed_lines=failed_sends,
        )
        assert failed_sends <= 5, f"{failed_sends} 'Sending message failed': MAVSDK kept re-sending"
    finally:
        if proc.poll() is None:
            proc.kill()
        env = dict(os.environ, PX4_FRESH="1")
        subprocess.run([str(Path(SCRIPTS) / "start.sh")], timeout=90, env=env)
