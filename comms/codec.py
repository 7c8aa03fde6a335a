"""ROS 2 CDR payloads <-> darhp types, with validation on decode.

Payloads are CDR bytes with their 4-byte encapsulation header, serialised by ``rosbags``
(ROS 2 Jazzy type definitions), so that zenoh-bridge-ros2dds carries them to and from ROS 2
unchanged.

===================== ================================ ===================================
darhp                 ROS 2 type                       frame
===================== ================================ ===================================
StampedPose           geometry_msgs/msg/PoseStamped    map (ENU, metres)
RgbCloud (map P_b)    sensor_msgs/msg/PointCloud2      map (ENU, metres)
RgbCloud (actor P_a)  sensor_msgs/msg/PointCloud2      actor body frame (metres)
plan / viewpoints     nav_msgs/msg/Path                map (ENU)
setpoint              nav_msgs/msg/Odometry            map; child_frame_id = map too, so
                                                       the twist is ENU velocity + yaw rate
status                std_msgs/msg/String              JSON object
===================== ================================ ===================================

PointCloud2 layout: fields ``x``, ``y``, ``z`` FLOAT32 (count 1) and a packed colour field
``rgb`` (or ``rgba``) of FLOAT32 or UINT32 (PCL convention: the 32-bit word
``0xAARRGGBB``; alpha is ignored). Any ``point_step`` (padding, extra fields), ``row_step``
with row padding, ``height > 1`` (organised clouds) and either endianness are accepted. We
encode x, y, z, rgb (FLOAT32) with point_step 16, height 1, little endian, is_dense true.

Decoding raises a ``comms.errors.DecodeError`` subclass whose ``reason`` names the check.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Protocol

import numpy as np
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_typestore

from ..planner.cloud import RgbCloud
from ..planner.errors import InputError
from ..planner.geometry import Pose, StampedPose, yaw_to_quat
from .errors import (
    CloudFieldError,
    CloudSizeError,
    FrameError,
    MalformedCdr,
    NonFiniteValue,
    QuaternionError,
)

POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"
PATH = "nav_msgs/msg/Path"
ODOMETRY = "nav_msgs/msg/Odometry"
STRING = "std_msgs/msg/String"

MAX_POSE_BYTES = 64 * 1024  # a PoseStamped is ~80 bytes; anything near this is not one

# sensor_msgs/msg/PointField datatypes
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
_FIELD_SIZE = {INT8: 1, UINT8: 1, INT16: 2, UINT16: 2, INT32: 4, UINT32: 4, FLOAT32: 4, FLOAT64: 8}


@lru_cache(maxsize=1)
def typestore() -> Any:
    """The rosbags typestore (ROS 2 Jazzy message definitions) used for every payload."""
    return get_typestore(Stores.ROS2_JAZZY)


def _serialize(msg: object, typename: str) -> bytes:
    return bytes(typestore().serialize_cdr(msg, typename, little_endian=True))


def _deserialize(data: bytes | memoryview, typename: str, max_bytes: int | None = None) -> Any:
    n = len(data)
    if max_bytes is not None and n > max_bytes:
        raise MalformedCdr(
            f"{typename} payload of {n} bytes exceeds the limit of {max_bytes} bytes"
        )
    if n < 4 or bytes(data[:2]) not in (b"\x00\x00", b"\x00\x01"):
        raise MalformedCdr(f"not a {typename} CDR payload ({n} bytes): bad encapsulation header")
    ts = typestore()
    try:
        msgdef = ts.get_msgdef(typename)
        func = msgdef.deserialize_cdr_le if data[1] else msgdef.deserialize_cdr_be
        message, pos = func(memoryview(data)[4:], 0, msgdef.cls, ts)
    except (
        SerdeError,
        ValueError,
        IndexError,
        TypeError,
        OverflowError,
        MemoryError,
        KeyError,
        struct.error,
        UnicodeDecodeError,
    ) as exc:
        raise MalformedCdr(f"not a valid {typename} CDR payload ({n} bytes): {exc}") from exc
    trailing = n - 4 - pos
    if trailing:
        _check_padding(data, trailing, typename)
    return message


def _check_padding(data: bytes | memoryview, trailing: int, typename: str) -> None:
    """Bytes after the message are legitimate only as XCDR end padding: the encapsulation
    options' two low bits declare how many (DDS-XTypes 7.6.3.1.2; Fast DDS and Cyclone DDS
    pad a sample to a multiple of 4 and say so), they are zero, and the payload then ends
    on a 4-byte boundary. rosbags (and our encoder) pad nothing and declare 0, so for them
    any trailing byte is garbage."""
    declared = data[3] & 0x03
    n = len(data)
    if trailing != declared or n % 4 != 0 or any(data[n - trailing :]):
        raise MalformedCdr(
            f"{typename} payload has {trailing} byte(s) after the message; the encapsulation "
            f"declares {declared} byte(s) of padding"
        )


# ----------------------------------------------------------------------------- stamps/headers


def stamp_to_ros(stamp_s: float) -> tuple[int, int]:
    """(sec, nanosec) of a time in seconds (rounded to the nanosecond)."""
    if not math.isfinite(stamp_s):
        raise NonFiniteValue(f"stamp {stamp_s} is not finite")
    total_ns = round(stamp_s * 1e9)
    sec, nsec = divmod(total_ns, 1_000_000_000)
    return int(sec), int(nsec)


def stamp_from_ros(sec: int, nanosec: int) -> float:
    """Seconds of a builtin_interfaces/Time."""
    return float(sec) + float(nanosec) * 1e-9


def _header(stamp_s: float, frame_id: str) -> Any:
    ts = typestore()
    sec, nsec = stamp_to_ros(stamp_s)
    return ts.types["std_msgs/msg/Header"](
        stamp=ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame_id
    )


def _check_header(header: Any, expected_frame: str | None, what: str) -> float:
    if expected_frame and header.frame_id != expected_frame:
        raise FrameError(f"{what} has frame_id {header.frame_id!r}; expected {expected_frame!r}")
    if not 0 <= header.stamp.nanosec < 1_000_000_000:
        raise MalformedCdr(f"{what} stamp nanosec {header.stamp.nanosec} out of range")
    return stamp_from_ros(header.stamp.sec, header.stamp.nanosec)


# ----------------------------------------------------------------------------- poses


def _pose_msg(pose: Pose) -> Any:
    ts = typestore()
    p = pose.p_enu_m
    w, x, y, z = (float(c) for c in pose.q_wxyz)
    return ts.types["geometry_msgs/msg/Pose"](
        position=ts.types["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
        orientation=ts.types["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w),
    )


def _pose_from_msg(msg: Any, quat_norm_tolerance: float, what: str) -> Pose:
    p = np.array([msg.position.x, msg.position.y, msg.position.z], dtype=np.float64)
    o = msg.orientation
    q = np.array([o.w, o.x, o.y, o.z], dtype=np.float64)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        raise NonFiniteValue(f"{what} has a NaN/inf position {p} or orientation {q}")
    with np.errstate(over="ignore"):  # a huge quaternion is rejected below, not warned about
        n = float(np.linalg.norm(q))
    if not abs(n - 1.0) <= quat_norm_tolerance:
        raise QuaternionError(
            f"{what} orientation is not a unit quaternion (norm {n:.6f}, tolerance {quat_norm_tolerance})"
        )
    try:
        return Pose(p, q / n)
    except InputError as exc:  # unreachable after the checks above; keep the contract
        raise QuaternionError(f"{what}: {exc}") from exc


def encode_pose(pose: StampedPose, frame_id: str = "map") -> bytes:
    """geometry_msgs/msg/PoseStamped CDR of an (ENU, map-frame) stamped pose."""
    msg = typestore().types[POSE_STAMPED](
        header=_header(pose.stamp_s, frame_id), pose=_pose_msg(pose.pose)
    )
    return _serialize(msg, POSE_STAMPED)


def decode_pose(
    data: bytes | memoryview,
    *,
    expected_frame: str | None = "map",
    quat_norm_tolerance: float = 1e-3,
) -> StampedPose:
    """Decode and validate a geometry_msgs/msg/PoseStamped.

    Raises
    ------
    MalformedCdr, FrameError, NonFiniteValue, QuaternionError
    """
    msg = _deserialize(data, POSE_STAMPED, max_bytes=MAX_POSE_BYTES)
    stamp_s = _check_header(msg.header, expected_frame, "pose")
    return StampedPose(stamp_s, _pose_from_msg(msg.pose, quat_norm_tolerance, "pose"))


# ----------------------------------------------------------------------------- clouds


@dataclass(frozen=True, slots=True)
class StampedCloud:
    """A decoded PointCloud2: stamp (s), frame_id and the cloud (frame given by frame_id)."""

    stamp_s: float
    frame_id: str
    cloud: RgbCloud
    dropped_points: int = 0


def _point_field(name: str, offset: int, datatype: int) -> Any:
    return typestore().types["sensor_msgs/msg/PointField"](
        name=name, offset=offset, datatype=datatype, count=1
    )


def encode_cloud(cloud: RgbCloud, stamp_s: float, frame_id: str) -> bytes:
    """sensor_msgs/msg/PointCloud2 CDR (x, y, z, rgb FLOAT32; point_step 16; height 1)."""
    n = len(cloud)
    buf = np.empty((n, 4), dtype="<f4")
    buf[:, :3] = cloud.xyz
    rgb = cloud.rgb.astype(np.uint32)
    packed = (rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]
    buf.view("<u4")[:, 3] = packed
    ts = typestore()
    msg = ts.types[POINT_CLOUD2](
        header=_header(stamp_s, frame_id),
        height=1,
        width=n,
        fields=[
            _point_field("x", 0, FLOAT32),
            _point_field("y", 4, FLOAT32),
            _point_field("z", 8, FLOAT32),
            _point_field("rgb", 12, FLOAT32),
        ],
        is_bigendian=False,
        point_step=16,
        row_step=16 * n,
        data=buf.reshape(-1).view(np.uint8),
        is_dense=True,
    )
    return _serialize(msg, POINT_CLOUD2)


def _find_field(fields: Sequence[Any], names: tuple[str, ...]) -> Any:
    """The first PointField named one of ``names``, or None."""
    for f in fields:
        if f.name in names:
            return f
    return None


def decode_cloud(
    data: bytes | memoryview,
    *,
    expected_frame: str | None = None,
    max_points: int = 2_000_000,
    max_payload_bytes: int | None = None,
    drop_nonfinite: bool = False,
) -> StampedCloud:
    """Decode and validate a sensor_msgs/msg/PointCloud2 into an ``RgbCloud``.

    The point records are read through a numpy structured view of the CDR buffer (no copy);
    the (N, 3) xyz and rgb arrays are the one copy.

    Parameters
    ----------
    data : CDR bytes with encapsulation header.
    expected_frame : required ``header.frame_id`` (None or "" accepts any).
    max_points : more points (width * height) than this are rejected.
    drop_nonfinite : drop points with NaN/inf coordinates instead of rejecting the cloud.

    Raises
    ------
    MalformedCdr, FrameError, CloudSizeError, CloudFieldError, NonFiniteValue
    """
    msg = _deserialize(data, POINT_CLOUD2, max_bytes=max_payload_bytes)
    stamp_s = _check_header(msg.header, expected_frame, "cloud")
    width, height = int(msg.width), int(msg.height)
    n = width * height
    if n == 0:
        raise CloudSizeError(f"cloud is empty (width {width}, height {height})")
    if n > max_points:
        raise CloudSizeError(f"cloud has {n} points; the limit is {max_points}")
    fx, fy, fz = (_find_field(msg.fields, (c,)) for c in "xyz")
    fc = _find_field(msg.fields, ("rgb", "rgba"))
    names = [f.name for f in msg.fields]
    for axis, f in zip("xyz", (fx, fy, fz)):
        if f is None:
            raise CloudFieldError(f"cloud has no {axis!r} field (fields {names})")
        if f.datatype != FLOAT32 or f.count != 1:
            raise CloudFieldError(
                f"cloud field {axis!r} has datatype {f.datatype} count {f.count}; expected FLOAT32 (7) x1"
            )
    if fc is None:
        raise CloudFieldError(f"cloud has no packed 'rgb' or 'rgba' field (fields {names})")
    if fc.datatype not in (FLOAT32, UINT32, INT32) or fc.count != 1:
        raise CloudFieldError(
            f"cloud field {fc.name!r} has datatype {fc.datatype}; expected FLOAT32 or UINT32 x1"
        )
    step = int(msg.point_step)
    for f in (fx, fy, fz, fc):
        if f.offset < 0 or f.offset + 4 > step:
            raise CloudFieldError(
                f"cloud field {f.name!r} at offset {f.offset} does not fit point_step {step}"
            )
    row_step = int(msg.row_step)
    if row_step < width * step:
        raise CloudFieldError(f"cloud row_step {row_step} < width {width} * point_step {step}")
    buf = np.asarray(msg.data)
    if buf.dtype != np.uint8 or buf.ndim != 1:
        raise CloudFieldError("cloud data is not a byte array")
    if buf.size < row_step * height:
        raise CloudFieldError(
            f"cloud data has {buf.size} bytes; expected row_step {row_step} * height {height}"
        )
    order = ">" if msg.is_bigendian else "<"
    spec: Any = {
        "names": ["x", "y", "z", "c"],
        "formats": [order + "f4"] * 3 + [order + "u4"],
        "offsets": [fx.offset, fy.offset, fz.offset, fc.offset],
        "itemsize": step,
    }
    rec = np.dtype(spec)
    if row_step == width * step or height == 1:
        points = np.ndarray((n,), dtype=rec, buffer=buf, offset=0, strides=(step,))
    else:
        rows = np.ndarray((height, width), dtype=rec, buffer=buf, strides=(row_step, step))
        points = rows.reshape(-1)  # copies only for padded organised clouds
    xyz = np.empty((n, 3), dtype=np.float32)
    xyz[:, 0] = points["x"]
    xyz[:, 1] = points["y"]
    xyz[:, 2] = points["z"]
    c = points["c"]
    rgb = np.empty((n, 3), dtype=np.uint8)
    rgb[:, 0] = (c >> 16) & 0xFF
    rgb[:, 1] = (c >> 8) & 0xFF
    rgb[:, 2] = c & 0xFF
    dropped = 0
    if not np.isfinite(xyz).all():  # the cheap test first; per-point only when needed
        finite = np.isfinite(xyz).all(axis=1)
        bad = int(n - np.count_nonzero(finite))
        if not drop_nonfinite:
            raise NonFiniteValue(f"cloud has {bad} of {n} points with NaN/inf coordinates")
        xyz, rgb, dropped = xyz[finite], rgb[finite], bad
        if len(xyz) == 0:
            raise CloudSizeError(f"cloud has no finite points ({n} NaN/inf)")
    return StampedCloud(stamp_s, str(msg.header.frame_id), RgbCloud(xyz, rgb), dropped)


# ----------------------------------------------------------------------------- outputs


def encode_path(
    stamp_s: float,
    times_s: np.ndarray,
    p_enu_m: np.ndarray,
    yaw_rad: np.ndarray | None = None,
    frame_id: str = "map",
) -> bytes:
    """nav_msgs/msg/Path of M poses.

    Parameters
    ----------
    stamp_s : path header stamp (when the plan was made), s.
    times_s : (M,) stamp of each pose (its time along the plan), s.
    p_enu_m : (M, 3) positions, ENU map frame, metres.
    yaw_rad : (M,) ENU headings (quaternion about z), or None for identity orientation.
    """
    t = np.asarray(times_s, dtype=np.float64).reshape(-1)
    p = np.asarray(p_enu_m, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] != t.shape[0]:
        raise ValueError(f"path positions have shape {p.shape}; expected ({t.shape[0]}, 3)")
    yaws = (
        np.zeros(t.shape[0])
        if yaw_rad is None
        else np.asarray(yaw_rad, dtype=np.float64).reshape(-1)
    )
    if yaws.shape != t.shape:
        raise ValueError(f"path yaw has shape {yaws.shape}; expected {t.shape}")
    ts = typestore()
    poses = [
        ts.types[POSE_STAMPED](
            header=_header(float(t[i]), frame_id),
            pose=_pose_msg(Pose(p[i], yaw_to_quat(float(yaws[i])))),
        )
        for i in range(t.shape[0])
    ]
    return _serialize(ts.types[PATH](header=_header(stamp_s, frame_id), poses=poses), PATH)


@dataclass(frozen=True, slots=True)
class DecodedPath:
    """A decoded nav_msgs/Path: stamp, frame and the poses' times, positions and attitudes (ENU)."""

    stamp_s: float
    frame_id: str
    times_s: np.ndarray  # (M,)
    p_enu_m: np.ndarray  # (M, 3)
    q_wxyz: np.ndarray  # (M, 4)


def decode_path(data: bytes | memoryview, *, expected_frame: str | None = "map") -> DecodedPath:
    """Decode a nav_msgs/msg/Path (for tools and tests)."""
    msg = _deserialize(data, PATH)
    stamp_s = _check_header(msg.header, expected_frame, "path")
    m = len(msg.poses)
    times = np.array(
        [stamp_from_ros(ps.header.stamp.sec, ps.header.stamp.nanosec) for ps in msg.poses]
    )
    pos = np.array(
        [[ps.pose.position.x, ps.pose.position.y, ps.pose.position.z] for ps in msg.poses]
    ).reshape(m, 3)
    q = np.array(
        [
            [
                ps.pose.orientation.w,
                ps.pose.orientation.x,
                ps.pose.orientation.y,
                ps.pose.orientation.z,
            ]
            for ps in msg.poses
        ]
    ).reshape(m, 4)
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(q))):
        raise NonFiniteValue("path has NaN/inf poses")
    return DecodedPath(stamp_s, str(msg.header.frame_id), times.reshape(m), pos, q)


class SetpointLike(Protocol):
    """What ``encode_setpoint`` reads (planner.rhp.Setpoint satisfies it)."""

    p_enu_m: np.ndarray
    v_enu_m_s: np.ndarray
    yaw_rad: float
    yaw_rate_rad_s: float


@dataclass(frozen=True, slots=True)
class DecodedSetpoint:
    """A decoded setpoint (nav_msgs/Odometry): position, velocity, yaw and yaw rate, ENU."""

    stamp_s: float
    p_enu_m: np.ndarray  # (3,)
    v_enu_m_s: np.ndarray  # (3,)
    yaw_rad: float
    yaw_rate_rad_s: float


def encode_setpoint(setpoint: SetpointLike, stamp_s: float, frame_id: str = "map") -> bytes:
    """nav_msgs/msg/Odometry of a setpoint: pose = position + yaw quaternion (map, ENU);
    twist = ENU velocity and yaw rate about z (child_frame_id is the map frame too)."""
    ts = typestore()
    p = np.asarray(setpoint.p_enu_m, dtype=np.float64).reshape(3)
    v = np.asarray(setpoint.v_enu_m_s, dtype=np.float64).reshape(3)
    vec3 = ts.types["geometry_msgs/msg/Vector3"]
    msg = ts.types[ODOMETRY](
        header=_header(stamp_s, frame_id),
        child_frame_id=frame_id,
        pose=ts.types["geometry_msgs/msg/PoseWithCovariance"](
            pose=_pose_msg(Pose(p, yaw_to_quat(float(setpoint.yaw_rad)))), covariance=np.zeros(36)
        ),
        twist=ts.types["geometry_msgs/msg/TwistWithCovariance"](
            twist=ts.types["geometry_msgs/msg/Twist"](
                linear=vec3(x=float(v[0]), y=float(v[1]), z=float(v[2])),
                angular=vec3(x=0.0, y=0.0, z=float(setpoint.yaw_rate_rad_s)),
            ),
            covariance=np.zeros(36),
        ),
    )
    return _serialize(msg, ODOMETRY)


def decode_setpoint(
    data: bytes | memoryview, *, expected_frame: str | None = "map"
) -> DecodedSetpoint:
    """Decode a setpoint published by ``encode_setpoint``."""
    msg = _deserialize(data, ODOMETRY)
    stamp_s = _check_header(msg.header, expected_frame, "setpoint")
    pose = _pose_from_msg(msg.pose.pose, 1e-3, "setpoint")
    lin = msg.twist.twist.linear
    v = np.array([lin.x, lin.y, lin.z])
    yr = float(msg.twist.twist.angular.z)
    if not (np.all(np.isfinite(v)) and math.isfinite(yr)):
        raise NonFiniteValue("setpoint has NaN/inf velocity or yaw rate")
    return DecodedSetpoint(stamp_s, pose.p_enu_m, v, pose.yaw_rad, yr)


def _jsonable(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None  # JSON has no NaN/inf
    return value


def encode_status(status: Mapping[str, Any]) -> bytes:
    """std_msgs/msg/String holding a JSON object (numpy values converted, NaN/inf -> null)."""
    text = json.dumps(_jsonable(status), separators=(",", ":"), default=str, allow_nan=False)
    return _serialize(typestore().types[STRING](data=text), STRING)


def decode_status(data: bytes | memoryview) -> dict[str, Any]:
    """The JSON object of a status String."""
    msg = _deserialize(data, STRING)
    try:
        obj = json.loads(msg.data)
    except json.JSONDecodeError as exc:
        raise MalformedCdr(f"status is not JSON: {exc}") from exc
    if not isinstance(obj, dict):
        raise MalformedCdr("status JSON is not an object")
    return obj
