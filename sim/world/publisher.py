"""``darhp sim world``: publish the simulated actor and both clouds over zenoh.

Everything goes out through ``comms.inputs.InputPublisher`` on the comms keys, so a real
PX4 SITL (or a drone on the bench) can be flown against a simulated actor:

- ``target/pose``: noisy, lossy observations from ``sim.world.actor.ObservationModel`` at
  ``--rate-hz`` (sim time runs in real time);
- ``target/cloud``: the actor appearance cloud P_a (actor body frame), and
- ``map/cloud``: the background P_b (ENU map frame), both on start and again every
  ``--map-period`` seconds (late subscribers also get them at once by query);
- ``map/origin``: the map's geodetic origin (``comms.map_origin``), for a service with
  ``[vehicle.frame] alignment = "geodetic"``. ``--origin LAT,LON,ALT`` sets it; by default it
  is placed so that a PX4 whose home is ``--vehicle-home`` (PX4 SITL's default) boots
  ``START_BEHIND_M`` behind the actor's first position, facing its walk.

Stamps: sim time t = 0 is the wall clock (UNIX time) at start, so stamps are
``t0_unix + t`` like ROS stamps (``--stamp-origin zero`` publishes plain sim time). Runs until
the walk ends (``--duration``, default the track's) or SIGINT/SIGTERM.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import zenoh

from ...comms.config import CommsConfig
from ...comms.inputs import InputPublisher
from ...comms.map_origin import MapOrigin, MapOriginPublisher
from ...planner.frames import enu_to_ned, ned_to_geodetic

PX4_SITL_HOME = (47.397742, 8.545594, 488.0)  # PX4 SITL's default home (lat, lon, alt AMSL)
START_BEHIND_M = 5.0

log = logging.getLogger(__name__)


def default_origin(
    world: object, vehicle_home: tuple[float, float, float] = PX4_SITL_HOME
) -> MapOrigin:
    """The map origin that puts a vehicle booting at ``vehicle_home`` (lat, lon, alt AMSL)
    ``START_BEHIND_M`` behind the actor's first position (on the map's z = 0), map axes east
    and north."""
    pose = world.track.pose_at(0.0)  # type: ignore[attr-defined]
    heading = pose.rotation[:, 0]  # the body x axis: the walking direction
    h = np.array([heading[0], heading[1], 0.0])
    h = h / max(float(np.linalg.norm(h)), 1e-9)
    start = np.asarray(pose.p_enu_m, dtype=np.float64) - START_BEHIND_M * h
    start[2] = 0.0
    lat, lon, alt = ned_to_geodetic(*vehicle_home, enu_to_ned(-start))
    return MapOrigin(lat, lon, alt)


@dataclass
class WorldStats:
    """What the world publisher sent: poses, map publications and its duration."""

    poses: int = 0
    map_publications: int = 0
    duration_s: float = 0.0


def run_world(
    session: zenoh.Session,
    cfg: CommsConfig,
    world: object,
    observer: object,
    *,
    duration_s: float,
    tick_hz: float,
    map_period_s: float = 5.0,
    stamp_origin_s: float = 0.0,
    stop: threading.Event | None = None,
    clock: Callable[[], float] = time.monotonic,
    on_start: Callable[[], None] | None = None,
    origin: MapOrigin | None = None,
) -> WorldStats:
    """Publish the world until ``duration_s`` of sim time has passed or ``stop`` is set.

    Parameters
    ----------
    world : sim.world.World (``background``, ``actor_body``, ``track``).
    observer : sim.world.actor.ObservationModel (``between(track, t0_s, t1_s)``).
    tick_hz : loop rate; every observation arriving in a tick is published once.
    stamp_origin_s : added to sim time to make the message stamps.
    origin : the map's geodetic origin, published on ``map/origin`` (None: not published).
    """
    stop = stop or threading.Event()
    stats = WorldStats()
    bg, actor, track = world.background, world.actor_body, world.track  # type: ignore[attr-defined]
    period = 1.0 / tick_hz
    with contextlib.ExitStack() as stack:
        pub = stack.enter_context(InputPublisher(session, cfg))
        if origin is not None:
            stack.enter_context(MapOriginPublisher(session, cfg, origin))
        t_start = clock()
        pub.publish_map(bg, stamp_origin_s)
        pub.publish_actor_cloud(actor, stamp_origin_s)
        stats.map_publications += 1
        next_map = map_period_s
        if on_start is not None:
            on_start()
        last_t = -1.0
        next_tick = t_start
        while not stop.is_set():
            t = clock() - t_start
            for _arrival, obs in observer.between(track, last_t, min(t, duration_s)):  # type: ignore[attr-defined]
                shifted = type(obs)(obs.stamp_s + stamp_origin_s, obs.pose)
                pub.publish_pose(shifted)
                stats.poses += 1
            last_t = min(t, duration_s)
            if map_period_s > 0 and t >= next_map:
                pub.republish_clouds()
                stats.map_publications += 1
                next_map += map_period_s
            if t >= duration_s:
                break
            next_tick += period
            delay = next_tick - clock()
            if delay < -period:  # fell behind (a slow machine): skip ahead, do not burst
                next_tick = clock()
            elif delay > 0 and stop.wait(delay):
                break
        stats.duration_s = clock() - t_start
    return stats
