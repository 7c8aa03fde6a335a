"""Yaw profile: point the camera's optical axis (body x) at the actor, rate limited, unwrapped.

The paper decides yaw "by heading the optical axis of drone to the actual center of the actor
in a myopic way". Here, at each sample time ``t_k`` the wanted heading is the ENU bearing from
the camera position to the actor's predicted centre, ``atan2(dy, dx)``. Starting from the
current yaw ``yaw0`` at ``t_0``, each step turns the *shortest way* from the previous yaw
towards that bearing, by at most ``yaw_rate_max * (t_k - t_{k-1})``. The result is a
continuous ("unwrapped") angle: it never jumps by 2 pi and may leave (-pi, pi] after whole
turns; wrap it only at the MAVSDK boundary.

Between samples the yaw is interpolated linearly, so :meth:`YawTrajectory.yaw_rate` is the
exact derivative of :meth:`YawTrajectory.yaw` and never exceeds the limit. Sample densely
(:attr:`YawParams.samples_per_s`, 10 Hz by default) for a smooth turn.

When the actor is (almost) straight below or above the camera (horizontal range below
``min_range_m``) the bearing is undefined and the previous heading is held.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import _stage_kernels as _sk
from .errors import InputError

__all__ = ["YawParams", "YawTrajectory", "yaw_profile"]


@dataclass(frozen=True, slots=True)
class YawParams:
    """Yaw configuration (TOML table ``[planner.yaw]``).

    Attributes
    ----------
    yaw_rate_max_deg_s : float
        Yaw-rate limit, degrees per second (> 0).
    min_horizontal_range_m : float
        Below this horizontal camera-actor distance the bearing is undefined; hold heading.
    samples_per_s : float
        Density of the yaw samples the planner evaluates along a plan (Hz).
    """

    yaw_rate_max_deg_s: float = 90.0
    min_horizontal_range_m: float = 0.1
    samples_per_s: float = 10.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.yaw_rate_max_deg_s) and self.yaw_rate_max_deg_s > 0):
            raise InputError(f"yaw_rate_max_deg_s must be positive, got {self.yaw_rate_max_deg_s}")
        if not (np.isfinite(self.min_horizontal_range_m) and self.min_horizontal_range_m >= 0):
            raise InputError(
                f"min_horizontal_range_m must be >= 0, got {self.min_horizontal_range_m}"
            )
        if not (np.isfinite(self.samples_per_s) and self.samples_per_s > 0):
            raise InputError(f"samples_per_s must be positive, got {self.samples_per_s}")

    @property
    def yaw_rate_max_rad_s(self) -> float:
        """The rate limit in rad/s."""
        return float(np.deg2rad(self.yaw_rate_max_deg_s))


@dataclass(frozen=True, slots=True)
class YawTrajectory:
    """Piecewise-linear unwrapped yaw, ENU radians (counter-clockwise from east).

    Outside the sample range (as :class:`planner.trajectory.PolyTrajectory`): before
    ``t_start`` the state at the start (start yaw, first segment's rate); after ``t_end`` the
    last yaw held with zero rate.

    Attributes
    ----------
    times : np.ndarray, shape (M,)
        Strictly increasing sample times, s.
    yaw_rad : np.ndarray, shape (M,)
        Unwrapped yaw at the samples; ``yaw_rad[0]`` is the initial yaw.
    bearing_rad : np.ndarray, shape (M,)
        The unlimited pointing bearing at each sample, unwrapped near ``yaw_rad`` (diagnostics).
    """

    times: np.ndarray
    yaw_rad: np.ndarray
    bearing_rad: np.ndarray

    def __post_init__(self) -> None:
        t = np.array(self.times, dtype=np.float64)
        y = np.array(self.yaw_rad, dtype=np.float64)
        b = np.array(self.bearing_rad, dtype=np.float64)
        if t.ndim != 1 or t.shape[0] < 1 or y.shape != t.shape or b.shape != t.shape:
            raise InputError(
                f"times {t.shape}, yaw_rad {y.shape}, bearing_rad {b.shape}: expected equal (M,), M >= 1"
            )
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(y)) and np.all(np.isfinite(b))):
            raise InputError("yaw trajectory contains NaN or inf")
        if np.any(np.diff(t) <= 0):
            raise InputError("yaw times must be strictly increasing")
        for name, a in (("times", t), ("yaw_rad", y), ("bearing_rad", b)):
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    @classmethod
    def _trusted(
        cls, times: np.ndarray, yaw_rad: np.ndarray, bearing_rad: np.ndarray
    ) -> YawTrajectory:
        """From float64 arrays (M,) already known to be finite, with strictly increasing
        times (e.g. ``yaw_profile``'s own): no checks, no copies; they are made read-only."""
        traj = object.__new__(cls)
        for name, a in (("times", times), ("yaw_rad", yaw_rad), ("bearing_rad", bearing_rad)):
            a.setflags(write=False)
            object.__setattr__(traj, name, a)
        return traj

    @property
    def t_start(self) -> float:
        return float(self.times[0])

    @property
    def t_end(self) -> float:
        return float(self.times[-1])

    def _rates(self) -> np.ndarray:
        if self.times.shape[0] == 1:
            return np.zeros(1)
        return np.diff(self.yaw_rad) / np.diff(self.times)  # (M-1,)

    def yaw(self, t: float | np.ndarray) -> float | np.ndarray:
        """Unwrapped yaw (rad) at ``t``: scalar -> float, array (K,) -> (K,)."""
        if isinstance(t, float):  # one sample (the setpoint stream): no array round trip
            if not math.isfinite(t):
                raise InputError("t contains NaN or inf")
            if self.times.shape[0] == 1:
                return float(self.yaw_rad[0])
            return float(np.interp(t, self.times, self.yaw_rad))
        tt = np.asarray(t, dtype=np.float64)
        if not np.all(np.isfinite(tt)):
            raise InputError("t contains NaN or inf")
        if self.times.shape[0] == 1:
            out = np.full(tt.shape, self.yaw_rad[0])
        else:
            out = np.interp(tt, self.times, self.yaw_rad)  # clamps to the end values outside
        return float(out) if out.ndim == 0 else out

    def yaw_rate(self, t: float | np.ndarray) -> float | np.ndarray:
        """Yaw rate (rad/s) at ``t``, the derivative of :meth:`yaw` (right-continuous at samples)."""
        if isinstance(t, float):
            if not math.isfinite(t):
                raise InputError("t contains NaN or inf")
            tt = np.asarray(t)
        else:
            tt = np.asarray(t, dtype=np.float64)
            if not np.all(np.isfinite(tt)):
                raise InputError("t contains NaN or inf")
        times = self.times
        if (
            tt.ndim == 0 and times.shape[0] > 1
        ):  # one sample (the setpoint stream): one segment's slope
            ts = float(t)
            if ts >= times[-1]:
                return 0.0
            i = min(max(int(np.searchsorted(times, ts, side="right")) - 1, 0), times.shape[0] - 2)
            y = self.yaw_rad
            return float((y[i + 1] - y[i]) / (times[i + 1] - times[i]))
        rates = self._rates()
        if self.times.shape[0] == 1:
            out = np.zeros(tt.shape)
        else:
            idx = np.clip(np.searchsorted(self.times, tt, side="right") - 1, 0, rates.shape[0] - 1)
            out = np.where(tt >= self.times[-1], 0.0, rates[idx])
        return float(out) if out.ndim == 0 else out


def yaw_profile(
    times: np.ndarray,
    cam_p_enu_m: np.ndarray,
    target_p_enu_m: np.ndarray,
    yaw0_rad: float,
    yaw_rate_max_rad_s: float,
    *,
    min_range_m: float = 0.1,
) -> YawTrajectory:
    """Rate-limited, unwrapped yaw that points body x from the camera at the actor.

    Parameters
    ----------
    times : np.ndarray, shape (M,)
        Strictly increasing sample times, s; ``times[0]`` is now.
    cam_p_enu_m : np.ndarray, shape (M, 3)
        Planned camera (vehicle) positions at ``times``, ENU m.
    target_p_enu_m : np.ndarray, shape (M, 3)
        Predicted actor centres at ``times``, ENU m.
    yaw0_rad : float
        Current yaw (ENU, any branch; the result continues from it).
    yaw_rate_max_rad_s : float
        Yaw-rate limit (> 0).
    min_range_m : float
        Horizontal range below which the bearing is undefined and the heading is held.

    Returns
    -------
    YawTrajectory
        ``yaw_rad[0] == yaw0_rad``; later samples point at the actor whenever the rate limit
        allows it.
    """
    t = np.asarray(times, dtype=np.float64)
    cam = np.asarray(cam_p_enu_m, dtype=np.float64)
    tgt = np.asarray(target_p_enu_m, dtype=np.float64)
    if t.ndim != 1 or t.shape[0] < 1:
        raise InputError(f"times has shape {t.shape}; expected (M,) with M >= 1")
    m = t.shape[0]
    if cam.shape != (m, 3) or tgt.shape != (m, 3):
        raise InputError(
            f"cam_p_enu_m {cam.shape} / target_p_enu_m {tgt.shape}; expected ({m}, 3) each"
        )
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(cam)) and np.all(np.isfinite(tgt))):
        raise InputError("yaw_profile inputs contain NaN or inf")
    if np.any(np.diff(t) <= 0):
        raise InputError("times must be strictly increasing")
    if not np.isfinite(yaw0_rad):
        raise InputError(f"yaw0_rad must be finite, got {yaw0_rad}")
    if not (np.isfinite(yaw_rate_max_rad_s) and yaw_rate_max_rad_s > 0):
        raise InputError(f"yaw_rate_max_rad_s must be positive, got {yaw_rate_max_rad_s}")
    # fresh writable C arrays: the kernel's one signature (and the result owns its times)
    t = np.array(t, order="C")
    return _pointing(
        t,
        np.array(cam, order="C"),
        np.array(tgt, order="C"),
        float(yaw0_rad),
        float(yaw_rate_max_rad_s),
        float(min_range_m),
    )


def _pointing(
    times: np.ndarray,
    cam_p_enu_m: np.ndarray,
    target_p_enu_m: np.ndarray,
    yaw0_rad: float,
    yaw_rate_max_rad_s: float,
    min_range_m: float,
) -> YawTrajectory:
    """``yaw_profile`` for inputs the caller made itself and knows to be valid (the
    planner: its own sample times, spline positions and predicted centres, all finite
    float64, C-contiguous, writable): no checks, no copies."""
    yaw, bearing = _sk.yaw_track(
        times, cam_p_enu_m, target_p_enu_m, yaw0_rad, yaw_rate_max_rad_s, min_range_m
    )
    return YawTrajectory._trusted(times, yaw, bearing)
