"""Camera mounting and attitude conversion of sim.eval.mission, against analytic answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from darhp.planner.geometry import rot_to_quat
from darhp.sim.eval.mission import (
    body_rotation_enu,
    camera_pose_from_body,
    flight_metrics,
    yaw_rotation,
)


def test_identity_px4_attitude_points_north():
    # PX4 q = identity: body FRD aligned with NED, nose north. In ENU the body x (forward)
    # is north, body y (left) is west, body z (up) is up.
    R = body_rotation_enu(np.array([1.0, 0, 0, 0]))
    np.testing.assert_allclose(R[:, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(R[:, 1], [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R[:, 2], [0, 0, 1], atol=1e-12)


def test_px4_yaw_east_gives_enu_yaw_zero():
    # NED yaw +90 deg (clockwise from north) = facing east = ENU yaw 0
    R_ned = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])  # rotation about NED z by +90 deg
    R = body_rotation_enu(rot_to_quat(R_ned))
    np.testing.assert_allclose(R, yaw_rotation(0.0), atol=1e-12)


@pytest.mark.parametrize("pitch_deg", [0.0, -20.0, -45.0])
def test_camera_axes_on_a_level_body(pitch_deg):
    p = math.radians(pitch_deg)
    yaw = math.radians(30.0)
    cam = camera_pose_from_body(np.array([1.0, 2, 3]), yaw_rotation(yaw), p)
    R = cam.R_world_cam
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    # optical axis: heading yaw, elevation pitch
    np.testing.assert_allclose(
        R[:, 2], [math.cos(yaw) * math.cos(p), math.sin(yaw) * math.cos(p), math.sin(p)], atol=1e-12
    )
    # image x to the right of the heading, horizontal; image y points downwards
    np.testing.assert_allclose(R[:, 0], [math.sin(yaw), -math.cos(yaw), 0.0], atol=1e-12)
    assert R[2, 1] < 0
    np.testing.assert_allclose(cam.eye_enu_m, [1, 2, 3])


def test_flight_metrics_on_a_known_path():
    t = np.linspace(0, 10, 101)
    p = np.stack([t, np.zeros_like(t), np.full_like(t, 2.0)], axis=1)  # 1 m/s east, 10 m
    v = np.tile([1.0, 0, 0], (101, 1))
    a = np.zeros((101, 3))
    a[50] = [0, 3.0, 4.0]
    actor = p + np.array([0, 5.0, 0])
    m = flight_metrics(t, p, v, a, actor)
    assert m["travel_distance_m"] == pytest.approx(10.0)
    assert m["speed_mean_m_s"] == pytest.approx(1.0)
    assert m["accel_max_m_s2"] == pytest.approx(5.0)
    assert m["accel_mean_m_s2"] == pytest.approx(5.0 / 101)
    assert m["mean_distance_to_actor_m"] == pytest.approx(5.0)


def test_map_clearance_metrics_against_brute_force():
    from darhp.sim.eval.mission import map_clearance_metrics

    rng = np.random.default_rng(0)
    wall = np.column_stack([np.full(2000, 3.0), rng.uniform(-5, 5, 2000), rng.uniform(0, 4, 2000)])
    t = np.linspace(0, 1, 201)
    path = np.stack(
        [t * 2.5, np.zeros_like(t), np.full_like(t, 2.0)], axis=1
    )  # ends 0.5 m from the wall
    m = map_clearance_metrics(path, wall, 1.0)
    d = np.min(np.linalg.norm(path[:, None, :] - wall[None, :, :], axis=2), axis=1)
    assert m["min_distance_to_map_m"] == pytest.approx(d.min(), abs=1e-9)
    assert m["frac_within_clearance"] == pytest.approx(np.mean(d < 1.0))


def test_start_pose_avoids_taking_off_next_to_an_obstacle():
    from types import SimpleNamespace

    from darhp.planner.clearance import build_clearance_field, pairs_clear
    from darhp.planner.cloud import RgbCloud
    from darhp.planner.config import PlannerConfig
    from darhp.planner.geometry import Pose
    from darhp.sim.eval.mission import MissionConfig, start_pose

    class Standing:  # an actor at the origin walking east: "behind" is west
        def pose_at(self, t_s):
            return Pose.from_xyz_yaw(np.zeros(3), 0.0)

        def velocity_at(self, t_s):
            return np.array([1.0, 0.0, 0.0])

    gy, gz = np.meshgrid(np.arange(-3, 3, 0.1), np.arange(0, 6, 0.1))
    wall = np.column_stack(
        [np.full(gy.size, -4.3), gy.ravel(), gz.ravel()]
    )  # 0.2 m behind the default start
    xyz = wall.astype(np.float32)
    world = SimpleNamespace(
        track=Standing(), background=RgbCloud(xyz, np.full((len(xyz), 3), 99, np.uint8))
    )
    cfg = PlannerConfig()
    far = np.array([[50.0, 50.0, 0.0]], np.float32)  # nothing near: the default start
    p_default, yaw_default = start_pose(
        SimpleNamespace(track=Standing(), background=RgbCloud(far, np.zeros((1, 3), np.uint8))),
        cfg,
        MissionConfig(),
    )
    assert p_default[0] == pytest.approx(-4.53, abs=0.01) and yaw_default == pytest.approx(
        0.0, abs=1e-9
    )
    p, yaw = start_pose(world, cfg, MissionConfig())
    field = build_clearance_field(xyz)
    low = np.array([p[0], p[1], 1.05])
    assert pairs_clear(field, low[None], p[None], 1.0)[0]  # the start and its climb keep 1 m
    assert np.hypot(p[0], p[1]) == pytest.approx(
        np.hypot(p_default[0], p_default[1]), abs=1e-9
    )  # still at r_d
    assert yaw == pytest.approx(math.atan2(-p[1], -p[0]), abs=1e-9)  # facing the actor
