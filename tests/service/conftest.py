"""Fixtures of the service tests: the closed-loop harness (the shared ones are in
tests/conftest.py).

The simulated vehicle over real UDP (``sim_vehicle``), a world publishing over a real zenoh
session on a test-specific loopback endpoint (``world_publisher``), and the service running
in its own thread with its own asyncio loop (``service_thread``), so faults can be injected
from the test; ``closed_loop`` starts all three. ``service_config`` is the defaults with the
test's ports and short timeouts, ``straight_track`` a walk along a line. Each fixture gives
the class or function, so one test can start several.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
import zenoh

from darhp.comms.config import CommsConfig
from darhp.comms.inputs import InputPublisher
from darhp.comms.session import open_session
from darhp.planner.geometry import Pose, StampedPose
from darhp.service.config import (
    DarhpConfig,
    OffboardConfig,
    SafetyConfig,
    ServiceConfig,
    VehicleConfig,
)
from darhp.service.run import FlightService
from darhp.service.sdnotify import SdNotifier
from darhp.sim.vehicle.mavlink_server import MavlinkServer
from darhp.sim.vehicle.px4 import SimVehicle
from darhp.sim.vehicle.px4 import VehicleConfig as SimVehicleConfig
from darhp.sim.world.actor import ActorTrack, actor_cloud

PX4_HOME_ALT_WANDER_M = (
    0.6  # std of HOME_POSITION's altitude in flight on PX4 SITL (45 s, 2.2 m range)
)


def _service_config(comms_cfg: CommsConfig, vehicle_port: int, **overrides: Any) -> DarhpConfig:
    """Defaults except the test-specific ports, short timeouts and any ``section=dict`` overrides."""
    sections: dict[str, Any] = {
        "vehicle": VehicleConfig(
            address=f"udpin://127.0.0.1:{vehicle_port}",
            connect_timeout_s=20.0,
            health_timeout_s=20.0,
            takeoff_altitude_m=3.0,
        ),
        "offboard": OffboardConfig(),
        "safety": SafetyConfig(geofence_radius_m=40.0),
        "service": ServiceConfig(status_rate_hz=5.0),
        "comms": comms_cfg,
    }
    cfg = DarhpConfig(**sections)
    for name, values in overrides.items():
        cfg = dataclasses.replace(cfg, **{name: dataclasses.replace(getattr(cfg, name), **values)})
    return cfg


def _straight_track(
    start_enu_m: np.ndarray, heading_rad: float, length_m: float, duration_s: float
) -> ActorTrack:
    end = start_enu_m + length_m * np.array([np.cos(heading_rad), np.sin(heading_rad), 0.0])
    return ActorTrack(np.stack([start_enu_m, end]), duration_s=duration_s, max_speed_m_s=1.3)


class World:
    """Publishes actor poses (10 Hz, stamps = time.time()), the actor cloud and optionally a map.

    ``paused`` stops the observations (the 'target lost' fault). The actor stands at the
    start of its track until ``start_walk()``; ``actor_p_enu_m()`` gives the truth.
    """

    def __init__(
        self,
        cfg: CommsConfig,
        track: ActorTrack,
        *,
        map_cloud: Any = None,
        rate_hz: float = 10.0,
    ) -> None:
        self.cfg = cfg
        self.track = track
        self.map_cloud = map_cloud
        self.rate_hz = rate_hz
        self.paused = threading.Event()
        self._stop = threading.Event()
        self.session: zenoh.Session | None = None
        self.t0_wall = time.time()
        self.published = 0
        self.walking = False
        self._thread = threading.Thread(target=self._run, name="test-world", daemon=True)

    def __enter__(self) -> World:
        self.session = open_session(self.cfg)
        self.pub = InputPublisher(self.session, self.cfg)
        self.pub.publish_actor_cloud(actor_cloud(1500, 0), time.time())
        if self.map_cloud is not None:
            self.pub.publish_map(self.map_cloud, time.time())
        self.t0_wall = time.time()
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2.0)
        with contextlib.suppress(Exception):
            self.pub.close()
        if self.session is not None:
            self.session.close()

    def start_walk(self) -> None:
        self.t0_wall = time.time()
        self.walking = True

    def _track_time(self, wall_s: float) -> float:
        return wall_s - self.t0_wall if self.walking else 0.0

    def actor_p_enu_m(self, wall_s: float | None = None) -> np.ndarray:
        return self.track.pose_at(
            self._track_time(time.time() if wall_s is None else wall_s)
        ).p_enu_m

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            if not self.paused.is_set():
                now = time.time()
                pose = self.track.pose_at(self._track_time(now))
                self.pub.publish_pose(StampedPose(now, Pose(pose.p_enu_m, pose.q_wxyz)))
                self.published += 1
            next_t += period
            self._stop.wait(max(0.0, next_t - time.monotonic()))


class Vehicle:
    """The SimVehicle behind its MavlinkServer on test ports; ``port`` (a free UDP port) is
    where the service listens."""

    def __init__(
        self,
        port: int,
        *,
        wait_for: Callable[..., bool],
        params: dict[str, float] | None = None,
        sim: SimVehicle | None = None,
        **server_kwargs: Any,
    ) -> None:
        self.port = port
        self._wait_for = wait_for
        if sim is None:
            sim = SimVehicle(SimVehicleConfig(params=dict(params or {})))
        server_kwargs.setdefault(
            "home_alt_wander_m", PX4_HOME_ALT_WANDER_M
        )  # as PX4 SITL in flight
        self.server = MavlinkServer(
            sim,
            bind_host="127.0.0.1",
            bind_port=0,
            target=("127.0.0.1", self.port),
            **server_kwargs,
        )
        self.log: list[
            tuple[float, str, bool, np.ndarray]
        ] = []  # (monotonic, mode, armed, p_ned_m) at 10 Hz
        self._stop = threading.Event()
        self._sampler = threading.Thread(target=self._sample, name="test-vehicle-log", daemon=True)

    def __enter__(self) -> Vehicle:
        self.server.start()
        self._sampler.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._sampler.join(2.0)
        self.server.stop()

    def _sample(self) -> None:
        while not self._stop.wait(0.1):
            s = self.truth()
            self.log.append((time.monotonic(), s.mode.name, bool(s.armed), s.position_ned_m.copy()))

    def log_since(self, t0: float) -> list[tuple[float, str, bool, np.ndarray]]:
        return [e for e in list(self.log) if e[0] >= t0]

    def truth(self) -> Any:
        with self.server.locked() as v:
            return v.state

    def setpoints_received(self) -> int:
        """Offboard setpoints the simulated PX4 has received (valid ones)."""
        with self.server.locked() as v:
            return int(v.offboard_setpoints_received)

    def mode_name(self) -> str:
        with self.server.locked() as v:
            return v.mode.name

    def wait(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Poll ``predicate`` until true or ``timeout_s`` (the suite's ``wait_for``)."""
        return self._wait_for(predicate, timeout_s)


class ServiceThread:
    """Runs ``FlightService(cfg).run()`` in a thread with its own asyncio loop."""

    def __init__(
        self, cfg: DarhpConfig, *, planner: Any = None, notifier: SdNotifier | None = None
    ) -> None:
        self.cfg = cfg
        self.planner = planner
        self.notifier = notifier or SdNotifier({})
        self.service: FlightService | None = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self.exit_code: int | None = None
        self.error: BaseException | None = None
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._main, name="test-service", daemon=True)

    def _main(self) -> None:
        async def go() -> int:
            self.loop = asyncio.get_running_loop()
            self.service = FlightService(self.cfg, planner=self.planner, notifier=self.notifier)
            self._ready.set()
            return await self.service.run()

        try:
            self.exit_code = asyncio.run(go())
        except Exception as e:  # reported to the test
            self.error = e
            self._ready.set()
            raise

    def __enter__(self) -> ServiceThread:
        self._thread.start()
        assert self._ready.wait(10.0), "service did not start"
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stop(self, timeout_s: float = 10.0) -> int | None:
        if self.service is not None and self.loop is not None and self._thread.is_alive():
            self.loop.call_soon_threadsafe(self.service.request_stop, "test stop")
        self._thread.join(timeout_s)
        return self.exit_code

    def call(self, fn: Callable[[], Any]) -> None:
        assert self.loop is not None
        self.loop.call_soon_threadsafe(fn)

    @property
    def state(self) -> str:
        return self.service.sm.state.value if self.service is not None else "none"

    def wait_state(self, states: set[str] | str, timeout_s: float) -> bool:
        want = {states} if isinstance(states, str) else set(states)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.state in want:
                return True
            if not self._thread.is_alive():
                return False
            time.sleep(0.05)
        return self.state in want

    def visited(self) -> list[str]:
        assert self.service is not None
        return [tr.dst.value for tr in self.service.sm.history]


class NotifySocket:
    """An abstract AF_UNIX datagram socket standing in for systemd's notify socket
    (``address`` is what ``NOTIFY_SOCKET`` gets); a thread reads it all the time, as systemd
    does. ``received`` is every datagram so far, ``datagrams()`` those since its last call."""

    def __init__(self) -> None:
        self.name = f"darhp-test-{uuid.uuid4().hex}"
        self.address = "@" + self.name
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(b"\0" + self.name.encode())
        self.sock.settimeout(0.2)
        self.received: list[str] = []
        self._unread: list[str] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._reader = threading.Thread(target=self._read, name="test-notify", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                g = self.sock.recv(4096).decode()
            except TimeoutError:
                continue
            with self._lock:
                self.received.append(g)
                self._unread.append(g)

    def datagrams(self) -> list[str]:
        """Datagrams received since the last call."""
        with self._lock:
            out, self._unread = self._unread, []
        return out

    def close(self) -> None:
        self._stop.set()
        self._reader.join(1.0)
        self.sock.close()


@pytest.fixture(scope="module")
def notify_socket() -> Iterator[NotifySocket]:
    """A ``NotifySocket`` for the module's tests."""
    sock = NotifySocket()
    yield sock
    sock.close()


@pytest.fixture(scope="session")
def service_config(comms_config: Callable[..., CommsConfig]) -> Callable[..., DarhpConfig]:
    """``service_config(vehicle_port, endpoint, **{section: {key: value}})``: the service's
    config for a test (it connects to the world's ``endpoint``)."""

    def make(vehicle_port: int, endpoint: str, **overrides: Any) -> DarhpConfig:
        return _service_config(comms_config(endpoint, listen=False), vehicle_port, **overrides)

    return make


@pytest.fixture(scope="session")
def straight_track() -> Callable[..., ActorTrack]:
    """``straight_track(start_enu_m, heading_rad, length_m, duration_s)``."""
    return _straight_track


@pytest.fixture(scope="session")
def sim_vehicle(
    free_port: Callable[..., int], wait_for: Callable[..., bool]
) -> Callable[..., Vehicle]:
    """``sim_vehicle(params=..., sim=..., **server_kwargs)``: a ``Vehicle`` on a free UDP port."""

    def make(**kwargs: Any) -> Vehicle:
        return Vehicle(free_port(socket.SOCK_DGRAM), wait_for=wait_for, **kwargs)

    return make


@pytest.fixture(scope="session")
def world_publisher(comms_config: Callable[..., CommsConfig]) -> Callable[..., World]:
    """``world_publisher(endpoint, track, map_cloud=..., rate_hz=...)``: a ``World`` that
    listens on ``endpoint``."""

    def make(endpoint: str, track: ActorTrack, **kwargs: Any) -> World:
        return World(comms_config(endpoint, listen=True), track, **kwargs)

    return make


@pytest.fixture(scope="session")
def service_thread() -> type[ServiceThread]:
    """``service_thread(cfg, planner=..., notifier=...)``: the service in its own thread."""
    return ServiceThread


@pytest.fixture(scope="session")
def closed_loop(
    free_port: Callable[..., int],
    sim_vehicle: Callable[..., Vehicle],
    world_publisher: Callable[..., World],
    service_config: Callable[..., DarhpConfig],
) -> Callable[..., contextlib.AbstractContextManager[tuple[Vehicle, World, ServiceThread]]]:
    """``with closed_loop(track, map_cloud=..., planner=..., vehicle_kwargs=..., **cfg_overrides)
    as (vehicle, world, service)``: the vehicle, a world walking ``track`` (default: 40 m east
    in 40 s) and the service configured for both."""

    @contextlib.contextmanager
    def run(
        track: ActorTrack | None = None,
        *,
        map_cloud: Any = None,
        planner: Any = None,
        vehicle_kwargs: dict[str, Any] | None = None,
        **cfg_overrides: Any,
    ) -> Iterator[tuple[Vehicle, World, ServiceThread]]:
        endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
        if track is None:
            track = _straight_track(np.array([6.0, 0.0, 0.0]), 0.0, 40.0, 40.0)
        with (
            sim_vehicle(**(vehicle_kwargs or {})) as vehicle,
            world_publisher(endpoint, track, map_cloud=map_cloud) as world,
        ):
            cfg = service_config(vehicle.port, endpoint, **cfg_overrides)
            with ServiceThread(cfg, planner=planner) as svc:
                yield vehicle, world, svc

    return run
