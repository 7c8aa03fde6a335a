"""Geofence and speed limits applied to every setpoint before it reaches the vehicle.

All positions are in the ENU map frame (x east, y north, z up, metres). The fence is a
vertical cylinder around home: a horizontal radius and a band of altitudes measured
above home. Velocities are m/s, accelerations m/s^2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class Geofence:
    """A cylinder around home in the ENU map frame.

    Attributes
    ----------
    home_enu_m : (3,) home position in the map, metres.
    radius_m : horizontal radius from home, metres (> 0).
    min_altitude_m, max_altitude_m : allowed band of height above home, metres.
    """

    home_enu_m: np.ndarray
    radius_m: float
    min_altitude_m: float
    max_altitude_m: float

    def __post_init__(self) -> None:
        home = np.asarray(self.home_enu_m, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(home)):
            raise ValueError(f"geofence home {home} is not finite")
        if not self.radius_m > 0:
            raise ValueError(f"geofence radius_m must be > 0, got {self.radius_m}")
        if not self.max_altitude_m > self.min_altitude_m:
            raise ValueError(
                f"geofence max_altitude_m ({self.max_altitude_m}) must exceed "
                f"min_altitude_m ({self.min_altitude_m})"
            )
        object.__setattr__(self, "home_enu_m", home)

    def shrunk(self, margin_m: float) -> Geofence:
        """The fence moved ``margin_m`` inwards on every side (setpoints are kept there so
        the vehicle's tracking overshoot stays inside the real fence)."""
        return Geofence(
            self.home_enu_m,
            self.radius_m - margin_m,
            self.min_altitude_m + margin_m,
            self.max_altitude_m - margin_m,
        )

    def contains(self, p_enu_m: np.ndarray, *, tol_m: float = 1e-9) -> bool:
        """True if the point (3,) lies inside the fence (boundary included, within ``tol_m``)."""
        d = np.asarray(p_enu_m, dtype=np.float64) - self.home_enu_m
        return bool(
            np.hypot(d[0], d[1]) <= self.radius_m + tol_m
            and self.min_altitude_m - tol_m <= d[2] <= self.max_altitude_m + tol_m
        )

    def clip(self, p_enu_m: np.ndarray) -> tuple[np.ndarray, bool]:
        """Closest point of the fence to ``p_enu_m`` (3,), and whether it had to move.

        The cylinder is convex and its horizontal and vertical constraints are separable,
        so clipping the horizontal offset to the radius and the height to the band gives
        the Euclidean projection.
        """
        p = np.asarray(p_enu_m, dtype=np.float64).reshape(3)
        d = p - self.home_enu_m
        out = d.copy()
        r = float(np.hypot(d[0], d[1]))
        if r > self.radius_m:
            out[:2] *= self.radius_m / r
        out[2] = min(max(d[2], self.min_altitude_m), self.max_altitude_m)
        moved = bool(np.any(np.abs(out - d) > 1e-12))
        return out + self.home_enu_m, moved


def clamp_norm(v: np.ndarray, max_norm: float) -> tuple[np.ndarray, bool]:
    """Scale ``v`` (3,) down to ``max_norm`` if it is longer; returns (vector, clamped)."""
    v = np.asarray(v, dtype=np.float64).reshape(3)
    n = float(np.linalg.norm(v))
    if n > max_norm:
        return v * (max_norm / n), True
    return v, False


def limit_step(
    p_prev_enu_m: np.ndarray | None, p_enu_m: np.ndarray, max_step_m: float
) -> tuple[np.ndarray, bool]:
    """Move from ``p_prev_enu_m`` towards ``p_enu_m`` by at most ``max_step_m``.

    This bounds how far a position setpoint may jump between two consecutive ticks; with
    ``max_step_m = max_speed_m_s * period_s`` a trajectory within the speed limit passes
    unchanged and a jump (a new plan starting elsewhere) becomes a slew at max speed.
    """
    p = np.asarray(p_enu_m, dtype=np.float64).reshape(3)
    if p_prev_enu_m is None:
        return p, False
    prev = np.asarray(p_prev_enu_m, dtype=np.float64).reshape(3)
    step, limited = clamp_norm(p - prev, max_step_m)
    return prev + step, limited
