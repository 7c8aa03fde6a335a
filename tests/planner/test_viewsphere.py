"""Tests of planner.viewsphere: exact distance r_d, layout, minimum altitude."""

from __future__ import annotations

import numpy as np
import pytest

from darhp.planner.errors import InputError
from darhp.planner.geometry import Pose
from darhp.planner.viewsphere import (
    ViewSphereParams,
    actor_center_enu_m,
    view_sphere,
    view_spheres,
    view_spheres_at,
)


def test_default_is_eight_viewpoints_at_r_d_on_one_ring():
    p = ViewSphereParams()
    c = np.array([3.0, -2.0, 0.9])
    v = view_sphere(c, p)
    assert v.shape == (8, 3) and p.size == 8
    np.testing.assert_allclose(np.linalg.norm(v - c, axis=1), p.r_d_m, rtol=0, atol=1e-12)
    # one elevation ring: all at c_z + r_d sin(25 deg), azimuths 45 deg apart from east
    np.testing.assert_allclose(v[:, 2], c[2] + 5.0 * np.sin(np.deg2rad(25.0)), atol=1e-12)
    az = np.arctan2(v[:, 1] - c[1], v[:, 0] - c[0])
    np.testing.assert_allclose(np.unwrap(az), np.arange(8) * np.pi / 4, atol=1e-12)


def test_rings_and_azimuths_are_configurable():
    p = ViewSphereParams(
        r_d_m=7.5,
        n_azimuth=6,
        elevations_deg=(10.0, 40.0, 70.0),
        azimuth_offset_deg=15.0,
        min_altitude_m=-100.0,
    )
    c = np.array([0.0, 0.0, 10.0])
    v = view_sphere(c, p)
    assert v.shape == (18, 3)
    np.testing.assert_allclose(np.linalg.norm(v - c, axis=1), 7.5, rtol=0, atol=1e-12)
    el = np.rad2deg(np.arcsin((v[:, 2] - c[2]) / 7.5))
    np.testing.assert_allclose(np.sort(np.unique(np.round(el, 9))), [10.0, 40.0, 70.0], atol=1e-9)
    az = np.rad2deg(np.arctan2(v[:6, 1], v[:6, 0]))
    np.testing.assert_allclose(
        az,
        15.0 + 60.0 * np.arange(6) - np.where(15.0 + 60.0 * np.arange(6) > 180, 360, 0),
        atol=1e-9,
    )


def test_low_candidates_are_lifted_along_the_sphere():
    # actor centre at 0.9 m; the -10 deg ring would sit at 0.03 m, under the 1.5 m floor
    p = ViewSphereParams(elevations_deg=(-10.0, 25.0), min_altitude_m=1.5)
    c = np.array([1.0, 2.0, 0.9])
    v = view_sphere(c, p)
    assert v.shape == (16, 3)
    assert np.all(v[:, 2] >= 1.5)
    np.testing.assert_allclose(np.linalg.norm(v - c, axis=1), 5.0, rtol=0, atol=1e-12)
    lifted = v[:8]
    np.testing.assert_allclose(lifted[:, 2], 1.5, atol=1e-12)
    # azimuths kept
    np.testing.assert_allclose(
        np.unwrap(np.arctan2(lifted[:, 1] - 2.0, lifted[:, 0] - 1.0)),
        np.arange(8) * np.pi / 4,
        atol=1e-12,
    )


def test_low_candidates_dropped_or_merged():
    c = np.array([0.0, 0.0, 0.9])
    drop = view_sphere(c, ViewSphereParams(elevations_deg=(-10.0, 25.0), below_min_altitude="drop"))
    assert drop.shape == (8, 3) and np.all(drop[:, 2] >= 1.5)
    # two rings both under the floor lift to the same elevation: duplicates merged
    merged = view_sphere(c, ViewSphereParams(elevations_deg=(-20.0, -10.0)))
    assert merged.shape == (8, 3)
    # floor above the whole sphere: nothing left
    assert view_sphere(c, ViewSphereParams(min_altitude_m=10.0)).shape == (0, 3)


def test_actor_centre_is_origin_plus_target_height():
    p = ViewSphereParams(target_height_m=1.1)
    pose = Pose.from_xyz_yaw(np.array([4.0, 5.0, 0.2]), 1.0)
    np.testing.assert_allclose(actor_center_enu_m(pose, p), [4.0, 5.0, 1.3])
    layers = view_spheres([pose, pose], p)
    assert len(layers) == 2
    np.testing.assert_allclose(np.linalg.norm(layers[0] - [4.0, 5.0, 1.3], axis=1), 5.0, atol=1e-12)


def test_bad_parameters_raise():
    with pytest.raises(InputError, match="r_d_m"):
        ViewSphereParams(r_d_m=0.0)
    with pytest.raises(InputError, match="below_min_altitude"):
        ViewSphereParams(below_min_altitude="clamp")
    with pytest.raises(InputError, match="elevations_deg"):
        ViewSphereParams(elevations_deg=())
    with pytest.raises(InputError, match="centre"):
        view_sphere(np.array([0.0, np.nan, 0.0]), ViewSphereParams())


def test_view_spheres_at_equals_one_sphere_per_centre():
    rng = np.random.default_rng(4)
    centres = np.column_stack(
        [rng.uniform(-20, 20, (6, 2)), rng.uniform(-1.0, 6.0, 6)]
    )  # some need lifting
    for params in (
        ViewSphereParams(),
        ViewSphereParams(elevations_deg=(15.0, 40.0), n_azimuth=12),
        ViewSphereParams(elevations_deg=(-10.0, 25.0)),
        ViewSphereParams(below_min_altitude="drop"),
    ):
        for cs in (
            centres,
            centres + np.array([0.0, 0.0, 10.0]),
        ):  # the second set: all above the floor
            got = view_spheres_at(cs, params)
            assert len(got) == len(cs)
            for c, g in zip(cs, got):
                np.testing.assert_array_equal(g, view_sphere(c, params))
    with pytest.raises(InputError, match="expected finite"):
        view_spheres_at(np.zeros((2, 2)), ViewSphereParams())
