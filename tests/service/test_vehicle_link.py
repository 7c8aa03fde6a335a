"""MAVSDK adapter helpers: heading from the attitude quaternion, home and altitude."""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest

from darhp.planner.geometry import quat_to_rot
from darhp.service.config import VehicleConfig
from darhp.service.vehicle_link import (
    Kinematics,
    VehicleLink,
    VehicleTelemetry,
    yaw_from_quaternion_ned,
)


@pytest.mark.parametrize("yaw_deg", [0.0, 30.0, 90.0, 179.0, -120.0])
@pytest.mark.parametrize(("roll_deg", "pitch_deg"), [(0.0, 0.0), (10.0, -15.0)])
def test_yaw_from_quaternion_matches_the_body_x_axis(
    yaw_deg: float, roll_deg: float, pitch_deg: float
) -> None:
    # FRD body -> NED, ZYX Euler (yaw, pitch, roll) as PX4 reports it
    y, p, r = (math.radians(a) for a in (yaw_deg, pitch_deg, roll_deg))
    cy, sy, cp, sp, cr, sr = (
        math.cos(y / 2),
        math.sin(y / 2),
        math.cos(p / 2),
        math.sin(p / 2),
        math.cos(r / 2),
        math.sin(r / 2),
    )
    q = np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )
    x_axis = quat_to_rot(q)[:, 0]  # body x in NED
    expected = math.atan2(
        x_axis[1], x_axis[0]
    )  # heading of its horizontal projection (east over north)
    assert yaw_from_quaternion_ned(*q) == pytest.approx(expected, abs=1e-9)
    assert yaw_from_quaternion_ned(*q) == pytest.approx(math.radians(yaw_deg), abs=1e-9)


class _Home:
    def __init__(
        self, n: float, e: float, d: float, lat: float = 47.4, lon: float = 8.5, alt: float = 488.0
    ) -> None:
        self.local_north_m, self.local_east_m, self.local_down_m = n, e, d
        self.latitude_deg, self.longitude_deg, self.absolute_altitude_m = lat, lon, alt


def test_home_only_from_home_position_never_guessed_below_the_vehicle() -> None:
    link = VehicleLink(VehicleConfig())
    t = link.telemetry
    t.kinematics = Kinematics(np.array([3.0, 4.0, -10.0]), np.zeros(3), time.monotonic())
    t.relative_altitude_m = 9.5
    # issue 12: the old fallback put home below the vehicle, 11.6 m off after a restart in the air
    assert t.home() is None
    assert t.altitude_above_home_m() == pytest.approx(9.5)  # PX4's own relative altitude until then
    link._on_home(_Home(float("nan"), 0.0, 0.0))  # no local position: ignored
    assert t.home() is None
    link._on_home(_Home(0.0, 0.0, 0.2))
    home = t.home()
    assert home is not None and home.has_global and home.lat_deg == 47.4
    np.testing.assert_allclose(home.p_ned_m, [0.0, 0.0, 0.2])
    assert t.altitude_above_home_m() == pytest.approx(10.2)
    link._on_home(_Home(0.3, 0.0, 0.2))  # the same home re-sent (below HOME_MOVED_M)
    assert t.home() is home and t.home_updates == 0
    # in flight PX4 SITL re-sends home with its altitude wandering (down and AMSL together)
    for d in (0.5, 1.78, -0.39):
        link._on_home(_Home(0.0, 0.0, d, alt=489.83 - d))
    assert (
        t.home() is home and t.home_updates == 0 and t.home_altitude_spread_m == pytest.approx(1.58)
    )
    assert t.latest_home is not None and t.latest_home.p_ned_m[2] == pytest.approx(-0.39)
    link._on_home(_Home(3.0, 4.0, 0.2))  # a new home (DO_SET_HOME, re-armed elsewhere)
    assert t.home_updates == 1 and t.home() is not home
    np.testing.assert_allclose(t.home_ned_m, [3.0, 4.0, 0.2], atol=1e-6)


def test_the_connection_state_is_not_telemetry() -> None:
    """Issue 12: MAVSDK's is_connected_state() turning False counted as telemetry, so a lost
    link looked back 1.4 s later ("link back ... but no heartbeat yet")."""
    link = VehicleLink(VehicleConfig())
    t = link.telemetry

    async def values(*vs):
        for v in vs:
            yield v

    async def go() -> None:
        await link._consume(values(True, False), link._on_connected, telemetry=False)
        assert t.messages == 0 and t.age_s() == math.inf and t.connected is False
        await link._consume(values(object()), lambda v: None)
        assert t.messages == 1 and t.age_s() < 1.0

    asyncio.run(go())


def test_telemetry_age() -> None:
    t = VehicleTelemetry()
    assert t.age_s() == math.inf
    t.touch()
    assert 0.0 <= t.age_s() < 1.0 and t.messages == 1
