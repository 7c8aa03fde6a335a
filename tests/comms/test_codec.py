"""Round trips per message type and every malformed-payload rejection of comms.codec."""

from __future__ import annotations

import numpy as np
import pytest

from darhp.comms import codec
from darhp.comms.errors import (
    CloudFieldError,
    CloudSizeError,
    FrameError,
    MalformedCdr,
    NonFiniteValue,
    QuaternionError,
)
from darhp.planner.cloud import RgbCloud
from darhp.planner.geometry import Pose, StampedPose, quat_to_rot

TS = codec.typestore()


def _cloud(n: int, seed: int = 0) -> RgbCloud:
    rng = np.random.default_rng(seed)
    return RgbCloud(
        rng.uniform(-50, 50, (n, 3)).astype(np.float32),
        rng.integers(0, 256, (n, 3), dtype=np.uint8),
    )


def _pose_msg(x=1.0, y=2.0, z=3.0, q=(1.0, 0.0, 0.0, 0.0), frame="map", sec=10, nsec=5):
    T = TS.types
    return T[codec.POSE_STAMPED](
        header=T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame
        ),
        pose=T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=x, y=y, z=z),
            orientation=T["geometry_msgs/msg/Quaternion"](w=q[0], x=q[1], y=q[2], z=q[3]),
        ),
    )


def _ser(msg, typename):
    return bytes(TS.serialize_cdr(msg, typename))


# ---------------------------------------------------------------- round trips


def test_pose_round_trip_keeps_stamp_position_and_rotation():
    q = np.array([0.3, -0.2, 0.5, 0.7])
    q /= np.linalg.norm(q)
    sp = StampedPose(1765700000.123456789, Pose(np.array([1.5, -2.25, 30.0]), q))
    data = codec.encode_pose(sp, "map")
    assert data[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation header
    out = codec.decode_pose(data, expected_frame="map")
    # float64 UNIX seconds carry ~0.24 us of resolution at 1.7e9 s
    assert out.stamp_s == pytest.approx(sp.stamp_s, abs=1e-6)
    np.testing.assert_array_equal(out.pose.p_enu_m, sp.pose.p_enu_m)
    np.testing.assert_allclose(out.pose.rotation, quat_to_rot(q), atol=1e-12)


def test_pose_bytes_match_a_hand_built_rosbags_message():
    sp = StampedPose(10.000000005, Pose(np.array([1.0, 2.0, 3.0]), np.array([1.0, 0, 0, 0])))
    assert codec.encode_pose(sp, "map") == _ser(_pose_msg(), codec.POSE_STAMPED)


def test_stamp_conversion_carries_nanoseconds():
    assert codec.stamp_to_ros(1.9999999999) == (2, 0)
    assert codec.stamp_to_ros(3.25) == (3, 250_000_000)
    assert codec.stamp_from_ros(3, 250_000_000) == 3.25


def test_cloud_round_trip_is_exact():
    c = _cloud(5000)
    out = codec.decode_cloud(codec.encode_cloud(c, 12.5, "actor"), expected_frame="actor")
    assert out.stamp_s == 12.5 and out.frame_id == "actor"
    np.testing.assert_array_equal(out.cloud.xyz, c.xyz)
    np.testing.assert_array_equal(out.cloud.rgb, c.rgb)


def _pc2(
    xyz,
    rgb,
    *,
    big=False,
    point_step=16,
    offsets=(0, 4, 8, 12),
    color_name="rgb",
    color_type=codec.FLOAT32,
    height=1,
    row_pad=0,
    fields=None,
    frame="map",
):
    """A PointCloud2 built by hand (independently of encode_cloud) from (N,3) arrays."""
    n = xyz.shape[0]
    width = n // height
    o = ">" if big else "<"
    rec = np.zeros(
        n,
        dtype={
            "names": ["x", "y", "z", "c"],
            "formats": [o + "f4"] * 3 + [o + "u4"],
            "offsets": list(offsets),
            "itemsize": point_step,
        },
    )
    rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    rgbu = rgb.astype(np.uint32)
    rec["c"] = (0xFF << 24) | (rgbu[:, 0] << 16) | (rgbu[:, 1] << 8) | rgbu[:, 2]
    rows = rec.view(np.uint8).reshape(height, width * point_step)
    if row_pad:
        rows = np.concatenate([rows, np.full((height, row_pad), 0xAB, np.uint8)], axis=1)
    T = TS.types
    if fields is None:
        fields = [(a, off, codec.FLOAT32) for a, off in zip("xyz", offsets)] + [
            (color_name, offsets[3], color_type)
        ]
    msg = T[codec.POINT_CLOUD2](
        header=T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id=frame
        ),
        height=height,
        width=width,
        fields=[
            T["sensor_msgs/msg/PointField"](name=nm, offset=off, datatype=dt, count=1)
            for nm, off, dt in fields
        ],
        is_bigendian=big,
        point_step=point_step,
        row_step=width * point_step + row_pad,
        data=np.ascontiguousarray(rows).reshape(-1),
        is_dense=True,
    )
    return _ser(msg, codec.POINT_CLOUD2)


@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"big": True},
        {"point_step": 32, "offsets": (16, 20, 24, 0)},  # padding and reordered fields
        {"color_name": "rgba", "color_type": codec.UINT32},
        {"height": 4, "row_pad": 8},  # organised cloud with row padding
        {"height": 4, "row_pad": 0, "big": True},
    ],
)
def test_foreign_pointcloud2_layouts_decode_to_the_same_points(kwargs):
    c = _cloud(400, seed=3)
    out = codec.decode_cloud(_pc2(c.xyz, c.rgb, **kwargs))
    np.testing.assert_array_equal(out.cloud.xyz, c.xyz)
    np.testing.assert_array_equal(out.cloud.rgb, c.rgb)


def test_path_round_trip():
    t = np.linspace(100.0, 104.0, 9)
    p = np.column_stack([t - 100, np.sin(t), np.full(9, 5.0)])
    yaw = np.linspace(-3.0, 3.0, 9)
    out = codec.decode_path(codec.encode_path(99.5, t, p, yaw))
    assert out.stamp_s == 99.5
    np.testing.assert_allclose(out.times_s, t, atol=1e-9)
    np.testing.assert_array_equal(out.p_enu_m, p)
    # q = (cos(yaw/2), 0, 0, sin(yaw/2))
    np.testing.assert_allclose(out.q_wxyz[:, 0], np.cos(yaw / 2), atol=1e-12)
    np.testing.assert_allclose(out.q_wxyz[:, 3], np.sin(yaw / 2), atol=1e-12)


def test_setpoint_round_trip():
    class Sp:
        p_enu_m = np.array([1.0, 2.0, 3.0])
        v_enu_m_s = np.array([0.5, -0.25, 0.125])
        yaw_rad = 2.5
        yaw_rate_rad_s = -0.3

    out = codec.decode_setpoint(codec.encode_setpoint(Sp(), 7.0))
    assert out.stamp_s == 7.0
    np.testing.assert_allclose(out.p_enu_m, Sp.p_enu_m)
    np.testing.assert_allclose(out.v_enu_m_s, Sp.v_enu_m_s)
    assert out.yaw_rad == pytest.approx(2.5, abs=1e-12)
    assert out.yaw_rate_rad_s == -0.3


def test_status_round_trip_converts_numpy_and_nonfinite():
    status = {
        "state": "TRACKING",
        "replan_hz": np.float64(2.5),
        "scores": np.array([0.1, 0.2]),
        "bad": float("nan"),
    }
    out = codec.decode_status(codec.encode_status(status))
    assert out == {"state": "TRACKING", "replan_hz": 2.5, "scores": [0.1, 0.2], "bad": None}


# ---------------------------------------------------------------- rejections


@pytest.mark.parametrize("cut", [0, 3, 10, 40, 75])
def test_truncated_pose_is_malformed(cut):
    data = codec.encode_pose(StampedPose(1.0, Pose.from_xyz_yaw(np.zeros(3))), "map")
    with pytest.raises(MalformedCdr):
        codec.decode_pose(data[:cut])


def test_wrong_type_is_malformed():
    cloud_bytes = codec.encode_cloud(_cloud(10), 1.0, "map")
    with pytest.raises(MalformedCdr, match="PoseStamped"):
        codec.decode_pose(cloud_bytes)
    with pytest.raises(MalformedCdr):
        codec.decode_cloud(codec.encode_status({"a": 1}))
    with pytest.raises(MalformedCdr, match="encapsulation"):
        codec.decode_pose(b"\xff\xff\x00\x00" + bytes(72))


@pytest.mark.parametrize(
    "kwargs",
    [{"x": float("nan")}, {"z": float("inf")}, {"q": (float("nan"), 0.0, 0.0, 0.0)}],
)
def test_nonfinite_pose_is_rejected(kwargs):
    with pytest.raises(NonFiniteValue):
        codec.decode_pose(_ser(_pose_msg(**kwargs), codec.POSE_STAMPED))


def test_non_unit_quaternion_is_rejected():
    with pytest.raises(QuaternionError, match="norm 0.9"):
        codec.decode_pose(_ser(_pose_msg(q=(0.9, 0.0, 0.0, 0.0)), codec.POSE_STAMPED))
    with pytest.raises(QuaternionError):
        codec.decode_pose(_ser(_pose_msg(q=(0.0, 0.0, 0.0, 0.0)), codec.POSE_STAMPED))


def test_wrong_frame_is_rejected_and_empty_expectation_accepts_any():
    data = _ser(_pose_msg(frame="odom"), codec.POSE_STAMPED)
    with pytest.raises(FrameError, match="'odom'"):
        codec.decode_pose(data, expected_frame="map")
    assert codec.decode_pose(data, expected_frame=None).pose.p_enu_m[0] == 1.0


def test_cloud_size_limits():
    c = _cloud(101)
    with pytest.raises(CloudSizeError, match="limit is 100"):
        codec.decode_cloud(codec.encode_cloud(c, 1.0, "map"), max_points=100)
    empty = _pc2(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8))
    with pytest.raises(CloudSizeError, match="empty"):
        codec.decode_cloud(empty)
    with pytest.raises(MalformedCdr, match="exceeds"):
        codec.decode_cloud(codec.encode_cloud(c, 1.0, "map"), max_payload_bytes=1000)


def test_cloud_field_errors():
    c = _cloud(20)
    xyzc = [("x", 0, codec.FLOAT32), ("y", 4, codec.FLOAT32), ("z", 8, codec.FLOAT32)]
    with pytest.raises(CloudFieldError, match="no packed 'rgb'"):
        codec.decode_cloud(_pc2(c.xyz, c.rgb, fields=xyzc))
    with pytest.raises(CloudFieldError, match="'y'"):
        codec.decode_cloud(
            _pc2(c.xyz, c.rgb, fields=[xyzc[0], xyzc[2], ("rgb", 12, codec.FLOAT32)])
        )
    mistyped = [("x", 0, codec.FLOAT64), *xyzc[1:], ("rgb", 12, codec.FLOAT32)]
    with pytest.raises(CloudFieldError, match="datatype 8"):
        codec.decode_cloud(_pc2(c.xyz, c.rgb, fields=mistyped))
    with pytest.raises(CloudFieldError, match="'rgb' has datatype 2"):
        codec.decode_cloud(_pc2(c.xyz, c.rgb, color_type=codec.UINT8))
    beyond = [*xyzc, ("rgb", 14, codec.FLOAT32)]
    with pytest.raises(CloudFieldError, match="does not fit"):
        codec.decode_cloud(_pc2(c.xyz, c.rgb, fields=beyond))


def test_cloud_data_shorter_than_declared_is_rejected():
    c = _cloud(20)
    msg = TS.deserialize_cdr(codec.encode_cloud(c, 1.0, "map"), codec.POINT_CLOUD2)
    msg.data = msg.data[:-16].copy()
    with pytest.raises(CloudFieldError, match="expected row_step"):
        codec.decode_cloud(_ser(msg, codec.POINT_CLOUD2))
    msg = TS.deserialize_cdr(codec.encode_cloud(c, 1.0, "map"), codec.POINT_CLOUD2)
    msg.row_step = 10
    with pytest.raises(CloudFieldError, match="row_step 10"):
        codec.decode_cloud(_ser(msg, codec.POINT_CLOUD2))


def test_nonfinite_points_reject_or_drop():
    xyz = _cloud(30).xyz.copy()
    rgb = _cloud(30).rgb
    xyz[[3, 17], 1] = np.nan
    xyz[5, 2] = np.inf
    data = _pc2(xyz, rgb)
    with pytest.raises(NonFiniteValue, match="3 of 30"):
        codec.decode_cloud(data)
    out = codec.decode_cloud(data, drop_nonfinite=True)
    keep = np.isfinite(xyz).all(axis=1)
    assert out.dropped_points == 3
    np.testing.assert_array_equal(out.cloud.xyz, xyz[keep])
    np.testing.assert_array_equal(out.cloud.rgb, rgb[keep])


def test_cloud_frame_checked():
    with pytest.raises(FrameError):
        codec.decode_cloud(codec.encode_cloud(_cloud(5), 1.0, "map"), expected_frame="actor")


@pytest.mark.parametrize("extra", [1, 2, 3])
def test_trailing_bytes_after_a_valid_message_are_rejected(extra):
    # issue 12: rosbags tolerates up to 3 trailing bytes (room for DDS padding); a payload we
    # or rosbags serialised has exactly serialize_cdr's length, so they are garbage
    pose = codec.encode_pose(StampedPose(5.0, Pose.from_xyz_yaw(np.zeros(3))), "map")
    cloud = codec.encode_cloud(
        RgbCloud(np.zeros((3, 3), np.float32), np.zeros((3, 3), np.uint8)), 5.0, "map"
    )
    for payload, decode in ((pose, codec.decode_pose), (cloud, codec.decode_cloud)):
        assert len(payload) == len(
            codec.typestore().serialize_cdr(
                codec.typestore().deserialize_cdr(
                    payload,
                    codec.POSE_STAMPED if decode is codec.decode_pose else codec.POINT_CLOUD2,
                ),
                codec.POSE_STAMPED if decode is codec.decode_pose else codec.POINT_CLOUD2,
            )
        )
        decode(payload)
        for tail in (b"\x00" * extra, b"\xab" * extra):
            with pytest.raises(MalformedCdr, match=f"{extra} byte"):
                decode(payload + tail)


def test_declared_xcdr_end_padding_is_accepted():
    # Fast DDS / Cyclone pad a sample to 4 bytes and declare it in the options' low bits
    plain = codec.encode_status({"state": "HOLD"})  # 4 + 4 + 17 bytes: 3 to pad
    pad = (-len(plain)) % 4
    assert pad
    padded = plain[:3] + bytes([pad]) + plain[4:] + b"\x00" * pad
    assert codec.decode_status(padded) == {"state": "HOLD"}
    with pytest.raises(MalformedCdr, match="declares"):
        codec.decode_status(plain[:3] + bytes([pad]) + plain[4:] + b"\x01" * pad)  # not zero
    with pytest.raises(MalformedCdr, match="declares"):
        codec.decode_status(plain + b"\x00" * pad)  # padding not declared
