"""Foundation types: poses, clouds, pinhole camera and look-at poses."""

import numpy as np
import pytest

from darhp.planner.camera import CameraPose, PinholeCamera
from darhp.planner.cloud import RgbCloud
from darhp.planner.errors import CloudError, InputError
from darhp.planner.geometry import (
    Pose,
    StampedPose,
    quat_to_rot,
    quat_to_yaw,
    rot_to_quat,
    yaw_to_quat,
)


def test_quaternion_rotation_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        R = quat_to_rot(q)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.isclose(np.linalg.det(R), 1.0)
        np.testing.assert_allclose(rot_to_quat(R), q, atol=1e-9)


def test_yaw_quaternion_rotates_x_to_heading():
    for yaw in (-2.5, 0.0, 0.3, 1.7):
        R = quat_to_rot(yaw_to_quat(yaw))
        np.testing.assert_allclose(R @ [1, 0, 0], [np.cos(yaw), np.sin(yaw), 0], atol=1e-12)
        assert np.isclose(quat_to_yaw(yaw_to_quat(yaw)), yaw)


def test_pose_rejects_non_unit_and_nan():
    with pytest.raises(InputError, match="not unit"):
        Pose(np.zeros(3), np.array([2.0, 0, 0, 0]))
    with pytest.raises(InputError, match="NaN"):
        Pose(np.array([np.nan, 0, 0]), np.array([1.0, 0, 0, 0]))
    with pytest.raises(InputError, match="shape"):
        Pose(np.zeros(2), np.array([1.0, 0, 0, 0]))
    with pytest.raises(InputError, match="not finite"):
        StampedPose(float("nan"), Pose.from_xyz_yaw(np.zeros(3)))


def test_pose_apply_matches_matrix():
    pose = Pose.from_xyz_yaw(np.array([1.0, 2.0, 3.0]), np.pi / 2)
    np.testing.assert_allclose(pose.apply(np.array([[1.0, 0, 0]])), [[1.0, 3.0, 3.0]], atol=1e-12)


def _cloud(n=10):
    rng = np.random.default_rng(0)
    return RgbCloud(
        rng.normal(size=(n, 3)).astype(np.float32), rng.integers(0, 256, (n, 3), dtype=np.uint8)
    )


def test_cloud_validation_messages():
    with pytest.raises(CloudError, match=r"shape \(5, 4\); expected \(N, 3\) xyz"):
        RgbCloud(np.zeros((5, 4)), np.zeros((5, 3), np.uint8))
    with pytest.raises(CloudError, match="empty"):
        RgbCloud(np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    with pytest.raises(CloudError, match="NaN or inf"):
        RgbCloud(np.array([[0, 0, np.inf]]), np.zeros((1, 3), np.uint8))
    with pytest.raises(CloudError, match="3 colours"):
        RgbCloud(np.zeros((2, 3)), np.zeros((3, 3), np.uint8))
    with pytest.raises(CloudError, match="uint8"):
        RgbCloud(np.zeros((1, 3)), np.full((1, 3), 300))


def test_cloud_is_read_only():
    c = _cloud()
    with pytest.raises(ValueError):
        c.xyz[0, 0] = 1.0


def test_voxel_downsample_against_brute_force():
    rng = np.random.default_rng(3)
    xyz = rng.uniform(-2, 2, size=(2000, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (2000, 3), dtype=np.uint8)
    out = RgbCloud(xyz, rgb).voxel_downsample(0.5)
    groups: dict[tuple, list[int]] = {}
    for i, k in enumerate(map(tuple, np.floor(xyz / np.float32(0.5)).astype(int))):
        groups.setdefault(k, []).append(i)
    assert len(out) == len(groups)
    expected = np.array(
        sorted(
            xyz[idx].astype(np.float64).mean(axis=0).round(4).tolist() for idx in groups.values()
        )
    )
    got = np.array(sorted(out.xyz.astype(np.float64).round(4).tolist()))
    np.testing.assert_allclose(got, expected, atol=2e-4)


def test_transformed_cloud():
    c = _cloud()
    pose = Pose.from_xyz_yaw(np.array([5.0, 0, 0]), np.pi)
    t = c.transformed(pose)
    np.testing.assert_allclose(t.xyz[:, 0], 5.0 - c.xyz[:, 0], atol=1e-5)
    np.testing.assert_array_equal(t.rgb, c.rgb)


def test_camera_intrinsics_from_fov():
    cam = PinholeCamera(64, 48, np.deg2rad(120))
    # the image edge sits at the half-FOV angle
    assert np.isclose(np.degrees(np.arctan(cam.cx / cam.fx)) * 2, 120.0)
    uv = cam.project(np.array([[0.0, 0.0, 5.0], [np.tan(np.deg2rad(60)) * 5, 0, 5.0]]))
    np.testing.assert_allclose(uv, [[32, 24], [64, 24]], atol=1e-9)


def test_look_at_optical_axis_and_no_roll():
    eye = np.array([0.0, -5.0, 3.0])
    target = np.array([0.0, 0.0, 1.0])
    pose = CameraPose.look_at(eye, target)
    R = pose.R_world_cam
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    d = (target - eye) / np.linalg.norm(target - eye)
    np.testing.assert_allclose(pose.optical_axis, d, atol=1e-12)
    assert abs(R[2, 0]) < 1e-12  # image x horizontal: no roll
    assert R[2, 1] < 0  # image y (down) points downwards in the world
    pc = pose.world_to_cam(target[None, :])
    np.testing.assert_allclose(pc[0, :2], 0.0, atol=1e-12)
    assert pc[0, 2] > 0
    with pytest.raises(InputError, match="coincide"):
        CameraPose.look_at(eye, eye)


def test_from_yaw_pitch():
    pose = CameraPose.from_yaw_pitch(np.zeros(3), np.pi / 2, -np.pi / 6)
    np.testing.assert_allclose(pose.optical_axis, [0, np.cos(np.pi / 6), -0.5], atol=1e-12)
