"""Rigid-body helpers: quaternions (w, x, y, z), rotations and poses in ENU.

Conventions
-----------
- ``q_wxyz`` is a unit quaternion rotating body-frame vectors into the world (ENU) frame.
- ``yaw_rad`` (ENU) is the heading of the body x axis, counter-clockwise from east.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import InputError

QUAT_NORM_TOL = 1e-3


def _as_vec(name: str, v: object, n: int) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (n,):
        raise InputError(f"{name} has shape {a.shape}; expected ({n},)")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name} contains NaN or inf: {a}")
    return a


def quat_to_rot(q_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a unit quaternion (w, x, y, z)."""
    w, x, y, z = (float(c) for c in q_wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) with w >= 0 of a rotation matrix (3, 3)."""
    R = np.asarray(R, dtype=np.float64)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = np.array(
            [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
        )
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = np.array(
            [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
        )
    elif R[1, 1] > R[2, 2]:
        s = np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = np.array(
            [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
        )
    else:
        s = np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = np.array(
            [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
        )
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def yaw_to_quat(yaw_rad: float) -> np.ndarray:
    """Quaternion (w, x, y, z) of a rotation by ``yaw_rad`` about the world z (up) axis."""
    half = 0.5 * float(yaw_rad)
    return np.array([math.cos(half), 0.0, 0.0, math.sin(half)])


def quat_to_yaw(q_wxyz: np.ndarray) -> float:
    """ENU yaw (rad, CCW from east) of the body x axis of a quaternion (w, x, y, z)."""
    w, x, y, z = (float(c) for c in q_wxyz)
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angle(s) to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True, slots=True)
class Pose:
    """A rigid pose in the ENU world: body -> world.

    Attributes
    ----------
    p_enu_m : (3,) float64, position of the body origin in the world, metres.
    q_wxyz : (4,) float64, unit quaternion rotating body vectors into the world.
    """

    p_enu_m: np.ndarray
    q_wxyz: np.ndarray

    def __post_init__(self) -> None:
        p = _as_vec("pose position", self.p_enu_m, 3)
        q = _as_vec("pose quaternion", self.q_wxyz, 4)
        n = float(np.linalg.norm(q))
        if abs(n - 1.0) > QUAT_NORM_TOL:
            raise InputError(f"pose quaternion is not unit (norm {n:.6f}); expected |q| = 1")
        object.__setattr__(self, "p_enu_m", p)
        object.__setattr__(self, "q_wxyz", q / n)

    @classmethod
    def _trusted(cls, p_enu_m: np.ndarray, q_wxyz: np.ndarray) -> Pose:
        """A pose from arrays already known to be a finite (3,) float64 position and a unit
        (4,) float64 quaternion (e.g. a fit's output): no checks, no copies. Internal use."""
        pose = object.__new__(cls)
        object.__setattr__(pose, "p_enu_m", p_enu_m)
        object.__setattr__(pose, "q_wxyz", q_wxyz)
        return pose

    @staticmethod
    def from_xyz_yaw(p_enu_m: np.ndarray, yaw_rad: float = 0.0) -> Pose:
        return Pose(np.asarray(p_enu_m, dtype=np.float64), yaw_to_quat(yaw_rad))

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) rotation body -> world."""
        return quat_to_rot(self.q_wxyz)

    @property
    def yaw_rad(self) -> float:
        return quat_to_yaw(self.q_wxyz)

    def apply(self, points_body: np.ndarray) -> np.ndarray:
        """Map body-frame points (N, 3) into the world frame (N, 3)."""
        pts = np.asarray(points_body)
        return pts @ self.rotation.T.astype(pts.dtype, copy=False) + self.p_enu_m.astype(
            pts.dtype, copy=False
        )


@dataclass(frozen=True, slots=True)
class StampedPose:
    """An observed actor pose.

    Attributes
    ----------
    stamp_s : float, time of the observation in seconds (the clock of the inputs: ROS
        header stamp for zenoh inputs, sim time in simulation).
    pose : Pose, actor body -> ENU map.
    """

    stamp_s: float
    pose: Pose

    def __post_init__(self) -> None:
        if not np.isfinite(self.stamp_s):
            raise InputError(f"observation stamp {self.stamp_s} is not finite")


@dataclass(frozen=True, slots=True)
class VehicleState:
    """The drone's state in the ENU map frame (converted from PX4 NED by ``frames.MapFrame``).

    Attributes
    ----------
    p_enu_m : (3,) position, metres.
    v_enu_m_s : (3,) velocity, m/s.
    a_enu_m_s2 : (3,) acceleration, m/s^2 (zeros if unknown).
    yaw_rad : heading of the body x axis, ENU (CCW from east).
    """

    p_enu_m: np.ndarray
    v_enu_m_s: np.ndarray
    a_enu_m_s2: np.ndarray
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "p_enu_m", _as_vec("vehicle position", self.p_enu_m, 3))
        object.__setattr__(self, "v_enu_m_s", _as_vec("vehicle velocity", self.v_enu_m_s, 3))
        object.__setattr__(self, "a_enu_m_s2", _as_vec("vehicle acceleration", self.a_enu_m_s2, 3))
        if not np.isfinite(self.yaw_rad):
            raise InputError("vehicle yaw is not finite")
