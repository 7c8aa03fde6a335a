"""Map-to-PX4 alignment through PX4's home (issue 12 §3): the map source publishes the map's
geodetic origin on ``map/origin``; the service places it in PX4's local frame through
HOME_POSITION before arming, and refuses to arm when the map cannot be inside the geofence."""

from __future__ import annotations

import numpy as np
import pytest

from darhp.comms.map_origin import MapOrigin, MapOriginPublisher
from darhp.planner.frames import enu_to_ned, ned_to_geodetic
from darhp.service.config import MapFrameConfig
from darhp.sim.vehicle.px4 import DEFAULT_HOME_LAT_LON_ALT

pytestmark = pytest.mark.slow
START_MAP_ENU_M = np.array(
    [-29.0, -12.0, 0.0]
)  # where the drone boots, in the sim world's map (5 m behind the actor)


@pytest.fixture(scope="module")
def world_data():
    from darhp.sim.world.world import make_world

    return make_world(0, points=30_000, duration_s=60.0)


def origin_for(start_enu_m: np.ndarray) -> MapOrigin:
    """The map origin on the Earth when the drone boots at ``start_enu_m`` of the map, at PX4
    SITL's default home (the EKF origin, local NED 0)."""
    lat, lon, alt = ned_to_geodetic(*DEFAULT_HOME_LAT_LON_ALT, enu_to_ned(-start_enu_m))
    return MapOrigin(lat, lon, alt)


def test_geodetic_origin_from_zenoh_aligns_the_map_and_the_chase_flies(
    world_data, closed_loop
) -> None:
    frame = {"frame": MapFrameConfig(alignment="geodetic")}
    with closed_loop(world_data.track, map_cloud=world_data.background, vehicle=frame) as (
        veh,
        world,
        svc,
    ):
        with MapOriginPublisher(world.session, world.cfg, origin_for(START_MAP_ENU_M)):
            assert svc.wait_state("chasing", 90.0), f"never chased: {svc.visited()}"
            service = svc.service
            assert service.aligned and service.alignment["source"] == svc.cfg.comms.key(
                "map_origin"
            )
            # the map origin sits at minus the start position in PX4's local frame (the sim
            # boots at local 0; 1 cm: the float32 of HOME_POSITION's local fields)
            np.testing.assert_allclose(service.frame.offset_enu_m, -START_MAP_ENU_M, atol=0.01)
            # the vehicle is where the map says: its map position is the start, lifted by the takeoff
            p = service._vehicle_state_enu().p_enu_m
            assert np.linalg.norm(p[:2] - START_MAP_ENU_M[:2]) < 1.5
            assert service._alignment_problems() == []
            assert svc.stop() == 0


def test_a_map_outside_the_geofence_refuses_to_arm_with_a_clear_message(
    world_data, closed_loop
) -> None:
    far = origin_for(
        START_MAP_ENU_M + np.array([0.0, 2000.0, 0.0])
    )  # the map is 2 km north of the drone
    frame = {
        "frame": MapFrameConfig(
            alignment="geodetic", map_origin_lat_lon_alt=(far.lat_deg, far.lon_deg, far.alt_amsl_m)
        )
    }
    with closed_loop(world_data.track, map_cloud=world_data.background, vehicle=frame) as (
        veh,
        world,
        svc,
    ):
        assert svc.wait_state("failed", 60.0), svc.visited()
        service = svc.service
        assert svc.stop() == 3
        assert "arming" not in svc.visited()
        reason = service.sm.history[-1].reason
        assert (
            "refusing to arm" in reason
            and "outside the 40 m geofence" in reason
            and "[vehicle.frame]" in reason
        )
        assert not any(armed for _, _, armed, _ in veh.log)
