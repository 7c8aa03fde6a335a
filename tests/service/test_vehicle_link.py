"""MAVSDK adapter helpers: heading from the attitude quaternion, home and altitude."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from darhp.planner.geometry import quat_to_rot
from darhp.service.vehicle_link import Kinematics, VehicleTelemetry, yaw_from_quaternion_ned


@pytest.mark.parametrize("yaw_deg", [0.0, 30.0, 90.0, 179.0, -120.0])
@pytest.mark.parametrize(("roll_deg", "pitch_deg"), [(0.0, 0.0), (10.0, -15.0)])
def test_yaw_from_quaternion_matches_the_body_x_axis(yaw_deg: float, roll_deg: float, pitch_deg: float) -> None:
    # FRD body -> NED, ZYX Euler (yaw, pitch, roll) as PX4 reports it
    y, p, r = (math.radians(a) for a in (yaw_deg, pitch_deg, roll_deg))
    cy, sy, cp, sp, cr, sr = math.cos(y / 2), math.sin(y / 2), math.cos(p / 2), math.sin(p / 2), math.cos(r / 2), math.sin(r / 2)
    q = np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                  cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])
    x_axis = quat_to_rot(q)[:, 0]  # body x in NED
    expected = math.atan2(x_axis[1], x_axis[0])  # heading of its horizontal projection (east over north)
    assert yaw_from_quaternion_ned(*q) == pytest.approx(expected, abs=1e-9)
    assert yaw_from_quaternion_ned(*q) == pytest.approx(math.radians(yaw_deg), abs=1e-9)


def test_home_from_home_position_or_from_the_relative_altitude() -> None:
    t = VehicleTelemetry()
    assert t.home() is None
    t.kinematics = Kinematics(np.array([3.0, 4.0, -10.0]), np.zeros(3), time.monotonic())
    t.relative_altitude_m = 9.5
    home = t.home()
    assert home is not None and "below the vehicle" in home.source
    np.testing.assert_allclose(home.p_ned_m, [3.0, 4.0, -0.5])
    assert t.altitude_above_home_m() == pytest.approx(9.5)
    t.home_ned_m = np.array([0.0, 0.0, 0.2])
    assert t.home().source == "HOME_POSITION"
    assert t.altitude_above_home_m() == pytest.approx(10.2)


def test_telemetry_age() -> None:
    t = VehicleTelemetry()
    assert t.age_s() == math.inf
    t.touch()
    assert 0.0 <= t.age_s() < 1.0 and t.messages == 1
