"""The one place where ENU (map, zenoh, planner) meets NED (PX4).

``enu_to_ned`` is the single axis swap; it is its own inverse, so ``ned_to_enu`` is the
same function. ``MapFrame`` relates the ENU map frame to PX4's local NED frame (origin at
the EKF origin) by a yaw about the vertical and an offset, and routes every conversion
through ``enu_to_ned``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .geometry import wrap_angle


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    """Swap axes ENU <-> NED for vectors (..., 3): (x, y, z) -> (y, x, -z).

    The map is an involution, so the same function converts NED back to ENU.
    """
    a = np.asarray(v, dtype=np.float64)
    if a.shape[-1] != 3:
        raise ValueError(f"vector has shape {a.shape}; expected (..., 3)")
    return np.stack([a[..., 1], a[..., 0], -a[..., 2]], axis=-1)


ned_to_enu = enu_to_ned


def yaw_enu_to_ned(yaw_enu_rad: float | np.ndarray) -> float | np.ndarray:
    """ENU heading (CCW from east) -> NED heading (CW from north), wrapped to [-pi, pi)."""
    return wrap_angle(np.pi / 2 - np.asarray(yaw_enu_rad))


yaw_ned_to_enu = yaw_enu_to_ned  # pi/2 - x is also an involution


@dataclass(frozen=True, slots=True)
class MapFrame:
    """Transform between the ENU map frame and PX4's local NED frame.

    local_enu = Rz(yaw_rad) @ p_map + offset_enu_m, then p_ned = enu_to_ned(local_enu).

    Attributes
    ----------
    offset_enu_m : (3,) position of the map origin in PX4's local frame, expressed in ENU.
    yaw_rad : rotation of the map axes relative to the local ENU axes (CCW, about up).
    """

    offset_enu_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "offset_enu_m", np.asarray(self.offset_enu_m, dtype=np.float64).reshape(3)
        )

    def _rz(self) -> np.ndarray:
        c, s = np.cos(self.yaw_rad), np.sin(self.yaw_rad)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def point_to_ned(self, p_map_enu_m: np.ndarray) -> np.ndarray:
        return enu_to_ned(np.asarray(p_map_enu_m) @ self._rz().T + self.offset_enu_m)

    def point_from_ned(self, p_ned_m: np.ndarray) -> np.ndarray:
        return (ned_to_enu(p_ned_m) - self.offset_enu_m) @ self._rz()

    def vector_to_ned(self, v_map_enu: np.ndarray) -> np.ndarray:
        """Free vectors (velocity, acceleration): rotation and axis swap, no offset."""
        return enu_to_ned(np.asarray(v_map_enu) @ self._rz().T)

    def vector_from_ned(self, v_ned: np.ndarray) -> np.ndarray:
        return ned_to_enu(v_ned) @ self._rz()

    def yaw_to_ned(self, yaw_map_enu_rad: float) -> float:
        return float(yaw_enu_to_ned(yaw_map_enu_rad + self.yaw_rad))

    def yaw_from_ned(self, yaw_ned_rad: float) -> float:
        return float(wrap_angle(yaw_ned_to_enu(yaw_ned_rad) - self.yaw_rad))


# ----------------------------------------------------------------------------- geodetic
PX4_EARTH_RADIUS_M = 6371000.0  # the sphere PX4's local frame is projected on


def geodetic_to_ned_m(
    ref_lat_deg: float,
    ref_lon_deg: float,
    ref_alt_m: float,
    lat_deg: float,
    lon_deg: float,
    alt_m: float,
) -> np.ndarray:
    """(3,) NED position, metres, of a geodetic point relative to a reference point, as PX4
    places it in its local frame: the azimuthal equidistant projection on a sphere of radius
    ``PX4_EARTH_RADIUS_M`` about the reference (the horizontal distance is the great-circle
    distance, the direction its initial bearing); down is the altitude difference (both
    altitudes in one datum, PX4: AMSL).
    """
    vals = (ref_lat_deg, ref_lon_deg, ref_alt_m, lat_deg, lon_deg, alt_m)
    if not all(math.isfinite(float(v)) for v in vals):
        raise ValueError(f"geodetic points must be finite, got {vals}")
    lat0, lon0 = math.radians(ref_lat_deg), math.radians(ref_lon_deg)
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    dlon = lon - lon0
    cos_c = math.sin(lat0) * math.sin(lat) + math.cos(lat0) * math.cos(lat) * math.cos(dlon)
    c = math.acos(min(1.0, max(-1.0, cos_c)))  # angular distance
    k = c / math.sin(c) if c > 0 else 1.0
    north = k * (math.cos(lat0) * math.sin(lat) - math.sin(lat0) * math.cos(lat) * math.cos(dlon))
    east = k * math.cos(lat) * math.sin(dlon)
    return np.array([north * PX4_EARTH_RADIUS_M, east * PX4_EARTH_RADIUS_M, -(alt_m - ref_alt_m)])


def ned_to_geodetic(
    ref_lat_deg: float, ref_lon_deg: float, ref_alt_m: float, p_ned_m: np.ndarray
) -> tuple[float, float, float]:
    """(lat_deg, lon_deg, alt_m) of the point ``p_ned_m`` (3,) metres NED from the reference;
    the inverse of ``geodetic_to_ned_m``."""
    p = np.asarray(p_ned_m, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(p)):
        raise ValueError(f"NED offset must be finite, got {p}")
    x, y = float(p[0]) / PX4_EARTH_RADIUS_M, float(p[1]) / PX4_EARTH_RADIUS_M
    lat0, lon0 = math.radians(ref_lat_deg), math.radians(ref_lon_deg)
    c = math.hypot(x, y)
    if c == 0.0:
        lat, lon = lat0, lon0
    else:
        sin_c, cos_c = math.sin(c), math.cos(c)
        lat = math.asin(cos_c * math.sin(lat0) + x * sin_c * math.cos(lat0) / c)
        lon = lon0 + math.atan2(y * sin_c, c * math.cos(lat0) * cos_c - x * math.sin(lat0) * sin_c)
    lon_deg = (math.degrees(lon) + 180.0) % 360.0 - 180.0
    return math.degrees(lat), lon_deg, ref_alt_m - float(p[2])
