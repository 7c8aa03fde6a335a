"""Closed loop: the service flies S2's simulated PX4 over real MAVSDK/UDP, chasing an
actor published over a real zenoh session, with the real DA-RHP planner and a map.

About 20 s of chase after takeoff. Asserts the distance to the actor stays near r_d, the
vehicle stays in the geofence, the planner replans (with detectability on), the stream
runs at the configured rate, and the state is published on the status key.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from darhp.comms import codec

pytestmark = pytest.mark.slow

CHASE_S = 20.0
START_MAP_ENU_M = np.array(
    [-29.0, -12.0, 0.0]
)  # where the vehicle boots, in the map (5 m behind the actor)


@pytest.fixture(scope="module")
def world_data():
    from darhp.sim.world.world import make_world

    return make_world(0, points=30_000, duration_s=60.0)


def test_closed_loop_chase(world_data, closed_loop) -> None:
    from darhp.service.config import MapFrameConfig

    frame_cfg = {"frame": MapFrameConfig(offset_enu_m=tuple(float(x) for x in -START_MAP_ENU_M))}
    statuses: list[dict] = []
    lock = threading.Lock()
    with closed_loop(world_data.track, map_cloud=world_data.background, vehicle=frame_cfg) as (
        veh,
        world,
        svc,
    ):
        # listen to the status key like an operator would (the world's peer is the service's)

        def on_status(sample) -> None:
            with lock:
                statuses.append(codec.decode_status(sample.payload.to_bytes()))

        sub = world.session.declare_subscriber(svc.cfg.comms.key("status"), on_status)
        try:
            assert svc.wait_state("chasing", 60.0), f"never chased: {svc.visited()}"
            frame = svc.cfg.vehicle.frame.map_frame()
            service = svc.service
            # the first plan with the map (a cold numba cache compiles the renderer first)
            assert veh.wait(
                lambda: service.planner_thread.stats.lambda_used == svc.cfg.planner.lambda_detect,
                120.0,
            )
            world.start_walk()
            sent0 = service.streamer.stats.sent
            t0 = time.monotonic()
            samples = []
            while time.monotonic() - t0 < CHASE_S:
                truth = veh.truth()
                samples.append(
                    (
                        time.monotonic() - t0,
                        frame.point_from_ned(truth.position_ned_m),
                        world.actor_p_enu_m(),
                        svc.state,
                        truth.mode.name,
                    )
                )
                time.sleep(0.2)
            elapsed = time.monotonic() - t0
            sent = service.streamer.stats.sent - sent0
            stats = service.planner_thread.stats
            fence = service.fence
            assert svc.stop() == 0
            assert veh.mode_name() == "AUTO.LOITER"  # PX4 HOLD
        finally:
            sub.undeclare()

    states = {s for _, _, _, s, _ in samples}
    assert states <= {"chasing", "no_plan"}, states
    assert all(m == "OFFBOARD" for *_, m in samples)
    # distance to the actor centre (the view sphere is centred ~0.9 m above the feet)
    centre = np.array([0.0, 0.0, world_data.actor_body.centroid()[2]])
    d = np.array([np.linalg.norm(p - (a + centre)) for t, p, a, _, _ in samples if t > 6.0])
    r_d = svc.cfg.planner.view_sphere.r_d_m
    assert abs(float(np.median(d)) - r_d) < 1.5, (
        f"median distance {np.median(d):.2f} m, r_d {r_d} m"
    )
    assert d.max() < 2.5 * r_d, f"fell behind: max distance {d.max():.2f} m"
    # geofence: every sampled position inside (vehicle tracking error 0.5 m allowed)
    for _, p, _, _, _ in samples:
        q, _ = fence.clip(p)
        assert np.linalg.norm(q - p) < 0.5, f"outside the geofence at {p}"
    # the planner replanned, with detectability (a map was published)
    assert stats.replans >= 5, stats.summary()
    assert stats.lambda_used == svc.cfg.planner.lambda_detect
    assert stats.exceptions == 0
    # the stream runs at the configured rate (deadline scheduled; 20 % margin for a loaded CI box)
    rate = sent / elapsed
    assert rate > 0.8 * svc.cfg.offboard.setpoint_rate_hz, f"setpoint rate {rate:.1f} Hz"
    # the status key carried the flight
    with lock:
        seen = {s["state"] for s in statuses}
    assert "chasing" in seen and "stopped" in seen, seen


def test_geofence_and_max_speed_bound_the_chase(closed_loop, straight_track) -> None:
    """The actor walks out of a 10 m fence: the vehicle stops at the fence; speed <= 2 m/s."""
    track = straight_track(
        np.array([6.0, 0.0, 0.0]), 0.0, 25.0, 20.0
    )  # ~1.25 m/s east, out of the fence
    with closed_loop(
        track, safety={"geofence_radius_m": 10.0, "max_altitude_m": 4.0, "max_speed_m_s": 2.0}
    ) as (
        veh,
        world,
        svc,
    ):
        assert svc.wait_state("chasing", 60.0), f"never chased: {svc.visited()}"
        service = svc.service
        frame = svc.cfg.vehicle.frame.map_frame()
        assert veh.wait(lambda: service.planner_thread.stats.replans > 0, 60.0)
        world.start_walk()
        t0 = time.monotonic()
        assert veh.wait(lambda: service.streamer.stats.geofence_clips > 0, 30.0), (
            "the fence never clipped"
        )
        # then keep flying against the fence for a while
        veh.wait(lambda: time.monotonic() - t0 > 20.0, 25.0)
        log = veh.log_since(t0)
        svc.stop()
    home = service.home_enu_m
    speeds = []
    for (ta, _, _, pa), (tb, _, _, pb) in zip(log, log[1:]):
        speeds.append(np.linalg.norm(pb - pa) / (tb - ta))
    for _, mode, _, p_ned in log:
        p = frame.point_from_ned(p_ned)
        assert np.hypot(*(p[:2] - home[:2])) < 10.0 + 0.5, f"left the fence radius at {p}"
        assert p[2] - home[2] < 4.0 + 0.5, f"above the fence at {p}"
        assert mode == "OFFBOARD"
    # the jump limiter and the velocity clamp hold the setpoints to 2 m/s; the vehicle may
    # exceed that by its position-error term (PX4: MPC_XY_P x lag), hence the 1.5 factor
    assert max(speeds) < 2.0 * 1.5, f"max speed {max(speeds):.2f} m/s"
    assert float(np.median(speeds)) < 2.0
    # and it did end up at the fence, facing away from home towards the actor
    last = frame.point_from_ned(log[-1][3])
    assert np.hypot(*(last[:2] - home[:2])) > 8.0
