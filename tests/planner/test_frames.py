"""ENU <-> NED: the one axis swap, tested both ways, and the map <-> local transform."""

import math

import numpy as np
import pytest

from darhp.planner.frames import MapFrame, enu_to_ned, ned_to_enu, yaw_enu_to_ned, yaw_ned_to_enu


def test_enu_to_ned_axes():
    # east 1, north 2, up 3 -> north 2, east 1, down -3
    np.testing.assert_array_equal(enu_to_ned(np.array([1.0, 2.0, 3.0])), [2.0, 1.0, -3.0])


def test_ned_to_enu_axes():
    np.testing.assert_array_equal(ned_to_enu(np.array([2.0, 1.0, -3.0])), [1.0, 2.0, 3.0])


def test_swap_is_involution_on_batches():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(5, 7, 3))
    np.testing.assert_array_equal(ned_to_enu(enu_to_ned(v)), v)


def test_swap_rejects_wrong_shape():
    with pytest.raises(ValueError, match=r"expected \(\.\.\., 3\)"):
        enu_to_ned(np.zeros((4, 2)))


@pytest.mark.parametrize(
    ("yaw_enu", "yaw_ned"),
    [(0.0, np.pi / 2), (np.pi / 2, 0.0), (np.pi, -np.pi / 2), (-np.pi / 2, -np.pi)],
)
def test_yaw_conventions(yaw_enu, yaw_ned):
    # ENU yaw 0 = facing east = NED yaw +90 deg; ENU yaw 90 deg = facing north = NED yaw 0.
    got = float(yaw_enu_to_ned(yaw_enu))
    assert np.isclose(np.cos(got), np.cos(yaw_ned)) and np.isclose(np.sin(got), np.sin(yaw_ned))
    assert -np.pi <= got < np.pi
    back = float(yaw_ned_to_enu(yaw_ned))
    assert np.isclose(np.cos(back), np.cos(yaw_enu)) and np.isclose(np.sin(back), np.sin(yaw_enu))


def test_map_frame_identity_is_axis_swap():
    f = MapFrame()
    p = np.array([3.0, -4.0, 5.0])
    np.testing.assert_allclose(f.point_to_ned(p), enu_to_ned(p))
    np.testing.assert_allclose(f.vector_to_ned(p), enu_to_ned(p))


def test_map_frame_offset_and_yaw_against_hand_computation():
    # Map rotated by +90 deg (map x points north in the local frame), origin 10 m east, 2 m up.
    f = MapFrame(offset_enu_m=np.array([10.0, 0.0, 2.0]), yaw_rad=np.pi / 2)
    p_map = np.array([1.0, 0.0, 0.0])  # 1 m along map x = 1 m north of the map origin
    # local ENU = (10, 1, 2) -> NED = (1, 10, -2)
    np.testing.assert_allclose(f.point_to_ned(p_map), [1.0, 10.0, -2.0], atol=1e-12)
    np.testing.assert_allclose(f.point_from_ned(np.array([1.0, 10.0, -2.0])), p_map, atol=1e-12)
    # a velocity along map x is northward: NED (1, 0, 0), unaffected by the offset
    np.testing.assert_allclose(f.vector_to_ned(p_map), [1.0, 0.0, 0.0], atol=1e-12)
    # facing map x (yaw 0 in the map) is facing north: NED yaw 0
    assert np.isclose(f.yaw_to_ned(0.0), 0.0, atol=1e-12)
    assert np.isclose(f.yaw_from_ned(0.0), 0.0, atol=1e-12)


def test_map_frame_round_trips():
    rng = np.random.default_rng(1)
    f = MapFrame(offset_enu_m=rng.normal(size=3) * 20, yaw_rad=0.7)
    p = rng.normal(size=(20, 3)) * 30
    np.testing.assert_allclose(f.point_from_ned(f.point_to_ned(p)), p, atol=1e-9)
    np.testing.assert_allclose(f.vector_from_ned(f.vector_to_ned(p)), p, atol=1e-9)
    for yaw in np.linspace(-3, 3, 13):
        assert np.isclose(f.yaw_from_ned(f.yaw_to_ned(yaw)), yaw, atol=1e-9)


# ----------------------------------------------------------------------------- geodetic
def _great_circle(lat0, lon0, lat1, lon1, r):
    """Independent reference: haversine distance and initial bearing (rad, from north)."""
    p0, p1, dl = math.radians(lat0), math.radians(lat1), math.radians(lon1 - lon0)
    h = math.sin((p1 - p0) / 2) ** 2 + math.cos(p0) * math.cos(p1) * math.sin(dl / 2) ** 2
    d = 2 * r * math.asin(math.sqrt(h))
    brg = math.atan2(
        math.sin(dl) * math.cos(p1),
        math.cos(p0) * math.sin(p1) - math.sin(p0) * math.cos(p1) * math.cos(dl),
    )
    return d, brg


@pytest.mark.parametrize(
    ("lat1", "lon1"), [(47.406742, 8.545594), (47.397742, 8.558), (47.39, 8.53), (47.5, 8.7)]
)
def test_geodetic_offsets_are_px4s_azimuthal_equidistant_projection(lat1, lon1):
    from darhp.planner.frames import PX4_EARTH_RADIUS_M, geodetic_to_ned_m, ned_to_geodetic

    home = (47.397742, 8.545594, 488.0)  # PX4 SITL's default home
    p = geodetic_to_ned_m(*home, lat1, lon1, home[2] + 12.0)
    d, brg = _great_circle(home[0], home[1], lat1, lon1, PX4_EARTH_RADIUS_M)
    assert math.hypot(p[0], p[1]) == pytest.approx(d, rel=1e-9)  # equidistant
    assert math.atan2(p[1], p[0]) == pytest.approx(brg, abs=1e-9)  # azimuthal
    assert p[2] == pytest.approx(-12.0)
    lat, lon, alt = ned_to_geodetic(*home, p)
    assert (lat, lon, alt) == pytest.approx((lat1, lon1, home[2] + 12.0), abs=1e-10)


def test_geodetic_round_trip_across_the_antimeridian_and_bad_input():
    from darhp.planner.frames import geodetic_to_ned_m, ned_to_geodetic

    ref = (-33.9, 179.999, 10.0)
    ned = np.array([5.0, 300.0, -1.0])
    np.testing.assert_allclose(geodetic_to_ned_m(*ref, *ned_to_geodetic(*ref, ned)), ned, atol=1e-6)
    assert ned_to_geodetic(*ref, np.zeros(3)) == pytest.approx(ref)
    with pytest.raises(ValueError, match="finite"):
        geodetic_to_ned_m(*ref, float("nan"), 8.5, 0.0)
