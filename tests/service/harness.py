"""Closed-loop test harness: S2's simulated vehicle over real UDP, a world publishing over
a real zenoh session on a test-specific loopback endpoint, and the service running in its
own thread (its own asyncio loop), so faults can be injected from the test.

Not a test module (no test_ prefix); the closed-loop tests import it.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import socket
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import zenoh

from darhp.comms.config import CommsConfig, ZenohConfig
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


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def comms_config(endpoint: str, *, listen: bool) -> CommsConfig:
    """Peer on loopback only, no discovery: one side listens on ``endpoint``, the other connects."""
    z = ZenohConfig(
        mode="peer",
        auto_discovery=False,
        listen_endpoints=(endpoint,) if listen else (),
        connect_endpoints=() if listen else (endpoint,),
        multicast_scouting=False,
        gossip_scouting=False,
        connect_retry_period_ms=100,
    )
    return CommsConfig(zenoh=z)


def service_config(vehicle_port: int, endpoint: str, **overrides: Any) -> DarhpConfig:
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
        "comms": comms_config(endpoint, listen=False),
    }
    cfg = DarhpConfig(**sections)
    for name, values in overrides.items():
        cfg = dataclasses.replace(cfg, **{name: dataclasses.replace(getattr(cfg, name), **values)})
    return cfg


def straight_track(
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
        self, endpoint: str, track: ActorTrack, *, map_cloud: Any = None, rate_hz: float = 10.0
    ) -> None:
        self.cfg = comms_config(endpoint, listen=True)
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
    """S2's SimVehicle behind its MavlinkServer on test ports; ``port`` is where the service listens."""

    def __init__(
        self,
        *,
        params: dict[str, float] | None = None,
        sim: SimVehicle | None = None,
        **server_kwargs: Any,
    ) -> None:
        self.port = free_port()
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

    def wait(self, predicate: Callable[[], bool], timeout_s: float, poll_s: float = 0.05) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(poll_s)
        return predicate()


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


@contextlib.contextmanager
def closed_loop(
    track: ActorTrack | None = None,
    *,
    map_cloud: Any = None,
    planner: Any = None,
    vehicle_kwargs: dict[str, Any] | None = None,
    **cfg_overrides: Any,
) -> Iterator[tuple[Vehicle, World, ServiceThread]]:
    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    if track is None:
        track = straight_track(np.array([6.0, 0.0, 0.0]), 0.0, 40.0, 40.0)
    with (
        Vehicle(**(vehicle_kwargs or {})) as vehicle,
        World(endpoint, track, map_cloud=map_cloud) as world,
    ):
        cfg = service_config(vehicle.port, endpoint, **cfg_overrides)
        with ServiceThread(cfg, planner=planner) as svc:
            yield vehicle, world, svc
