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
def _meridian_arc_m(lat0_deg: float, lat1_deg: float, n: int = 20001) -> float:
    """Brute force: the integral of WGS-84's meridian radius of curvature."""
    from darhp.planner.frames import WGS84_A_M, WGS84_E2

    phi = np.radians(np.linspace(lat0_deg, lat1_deg, n))
    m = WGS84_A_M * (1 - WGS84_E2) / (1 - WGS84_E2 * np.sin(phi) ** 2) ** 1.5
    return float(np.trapezoid(m, phi))


def test_geodetic_offsets_match_the_ellipsoids_arcs_and_invert():
    from darhp.planner.frames import geodetic_to_ned_m, ned_to_geodetic

    home = (47.397742, 8.545594, 488.0)  # PX4 SITL's default home
    # north: the meridian arc (integrated); 1 mm over 1 km is the tangent-plane error budget
    lat1 = home[0] + 0.009  # about 1 km north
    p = geodetic_to_ned_m(*home, lat1, home[1], home[2] + 12.0)
    assert p[0] == pytest.approx(_meridian_arc_m(home[0], lat1), abs=1e-3)
    assert p[1] == pytest.approx(0.0, abs=1e-9) and p[2] == pytest.approx(-12.0)
    # east along the parallel: exactly the prime-vertical radius times cos(lat) times dlon
    from darhp.planner.frames import WGS84_A_M, WGS84_E2

    phi = math.radians(home[0])
    n = WGS84_A_M / math.sqrt(1 - WGS84_E2 * math.sin(phi) ** 2)
    e = geodetic_to_ned_m(*home, home[0], home[1] + 0.01, home[2])
    assert e[1] == pytest.approx(n * math.cos(phi) * math.radians(0.01), rel=1e-12) and abs(e[0]) < 1e-9
    # round trip, also across the antimeridian
    for ref, ned in ((home, np.array([-250.0, 410.0, 3.0])), ((-33.9, 179.999, 10.0), np.array([5.0, 300.0, -1.0]))):
        lat, lon, alt = ned_to_geodetic(*ref, ned)
        np.testing.assert_allclose(geodetic_to_ned_m(*ref, lat, lon, alt), ned, atol=1e-6)
    with pytest.raises(ValueError, match="finite"):
        geodetic_to_ned_m(*home, float("nan"), 8.5, 0.0)
