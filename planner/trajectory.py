"""Piecewise-polynomial position trajectories: the type the smoother returns and the service flies.

A :class:`PolyTrajectory` has knot times ``t_0 < ... < t_N`` and, per segment
``[t_i, t_{i+1}]``, one polynomial per ENU axis in *local* time ``tau = t - t_i`` (local time
keeps the powers of ``tau`` small, so the coefficients stay well conditioned)::

    x(t) = sum_k coefficients[i, k, :] * tau**k

The helpers here are shared with :mod:`planner.smoothing`, which builds its QP from the same
rows: ``derivative_rows(order, d, tau) @ c`` is the ``d``-th derivative of ``sum_k c_k tau^k``
and ``jerk_cost_matrix(order, T)`` the Gram matrix of the jerk integral over ``[0, T]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from math import factorial

import numpy as np

from . import _stage_kernels as _sk
from .errors import InputError

__all__ = ["PolyTrajectory", "derivative_rows", "falling_factorials", "jerk_cost_matrix"]


def _falling_table(size: int) -> np.ndarray:
    """F[d, k] = k! / (k - d)! for k >= d else 0; shape (size, size), read-only."""
    F = np.zeros((size, size))
    for d in range(size):
        for k in range(d, size):
            F[d, k] = factorial(k) / factorial(k - d)
    F.setflags(write=False)
    return F


_FALLING = _falling_table(12)  # a constant (read-only), covers order <= 11


def falling_factorials(order: int) -> np.ndarray:
    """F (order+1, order+1) with F[d, k] = k! / (k - d)! (0 for k < d)."""
    if order < _FALLING.shape[0]:
        return _FALLING[: order + 1, : order + 1]
    return _falling_table(order + 1)


def derivative_rows(order: int, d: int, tau: float | np.ndarray) -> np.ndarray:
    """Row(s) r with ``r @ c`` = d-th derivative of ``sum_k c_k tau^k`` at tau; shape (..., order+1)."""
    tau_a = np.asarray(tau, dtype=np.float64)
    k = np.arange(order + 1)
    powers = np.maximum(k - d, 0)
    return falling_factorials(order)[d] * np.power(tau_a[..., None], powers)


def jerk_cost_matrix(order: int, duration_s: float) -> np.ndarray:
    """Q (order+1, order+1) with c^T Q c = integral_0^T (d^3/dtau^3 sum_k c_k tau^k)^2 dtau."""
    a = falling_factorials(order)[3]  # k (k-1) (k-2), zero for k < 3
    k = np.arange(order + 1)
    e = np.maximum(k[:, None] + k[None, :] - 5, 1)  # exponent of T after integrating tau^(j+k-6)
    return np.outer(a, a) * np.power(float(duration_s), e) / e


@dataclass(frozen=True, slots=True)
class PolyTrajectory:
    """Piecewise polynomial position trajectory, ENU metres, absolute time in seconds.

    Segment ``i`` covers ``[times[i], times[i+1])`` and evaluates
    ``sum_k coefficients[i, k, :] * (t - times[i])**k``.

    Outside ``[t_start, t_end]`` (a safe hold for a flight controller):

    - ``t < t_start`` (clock jitter, a plan stamped slightly ahead): the state *at* t_start —
      position, velocity, acceleration and jerk of the start, which is the vehicle's state when
      the plan was made, so the setpoint stays continuous with what the vehicle is doing.
    - ``t > t_end``: hover at the end position, zero velocity, acceleration and jerk. The
      receding-horizon planner replans long before the end; if it stops, this never commands
      the vehicle into space that was not planned (no extrapolation).

    Attributes
    ----------
    times : np.ndarray, shape (N+1,)
        Strictly increasing knot times, seconds.
    coefficients : np.ndarray, shape (N, order+1, 3)
        Local-time polynomial coefficients per segment and axis.
    """

    times: np.ndarray
    coefficients: np.ndarray

    def __post_init__(self) -> None:
        t = np.array(self.times, dtype=np.float64)
        c = np.array(self.coefficients, dtype=np.float64)
        if t.ndim != 1 or t.shape[0] < 2:
            raise InputError(f"times has shape {t.shape}; expected (N+1,) with N >= 1")
        if c.ndim != 3 or c.shape[0] != t.shape[0] - 1 or c.shape[2] != 3 or c.shape[1] < 1:
            raise InputError(
                f"coefficients have shape {c.shape}; expected ({t.shape[0] - 1}, order+1, 3)"
            )
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(c))):
            raise InputError("trajectory times/coefficients contain NaN or inf")
        if np.any(np.diff(t) <= 0):
            raise InputError("trajectory times must be strictly increasing")
        t.setflags(write=False)
        c.setflags(write=False)
        object.__setattr__(self, "times", t)
        object.__setattr__(self, "coefficients", c)

    @classmethod
    def _trusted(cls, times: np.ndarray, coefficients: np.ndarray) -> PolyTrajectory:
        """From arrays already checked (finite, increasing float64 times (N+1,), finite
        float64 coefficients (N, K, 3)), e.g. the smoother's own solution: no re-checks.
        Both are copied (the caller keeps its arrays) and made read-only."""
        t = times.copy()
        c = np.array(coefficients, dtype=np.float64)
        t.setflags(write=False)
        c.setflags(write=False)
        traj = object.__new__(cls)
        object.__setattr__(traj, "times", t)
        object.__setattr__(traj, "coefficients", c)
        return traj

    @property
    def t_start(self) -> float:
        return float(self.times[0])

    @property
    def t_end(self) -> float:
        return float(self.times[-1])

    @property
    def order(self) -> int:
        return int(self.coefficients.shape[1] - 1)

    def derivative(self, t: float | np.ndarray, d: int) -> np.ndarray:
        """d-th time derivative at ``t``: scalar t -> (3,), array (M,) -> (M, 3)."""
        t_arr = np.asarray(t, dtype=np.float64)
        scalar = t_arr.ndim == 0
        tt = t_arr.reshape(1) if scalar else t_arr
        if tt.ndim != 1:
            raise InputError(f"t has shape {t_arr.shape}; expected scalar or (M,)")
        if not np.isfinite(tt).all():
            raise InputError("t contains NaN or inf")
        if d < 0:
            raise InputError(f"derivative order must be >= 0, got {d}")
        if d > self.order:
            zeros = np.zeros((tt.shape[0], 3))
            return zeros[0] if scalar else zeros
        times = self.times
        after = tt > times[-1]
        tq = np.clip(tt, times[0], times[-1])
        n_seg = self.coefficients.shape[0]
        idx = np.searchsorted(times, tq, side="right") - 1
        np.clip(idx, 0, n_seg - 1, out=idx)
        tau = tq - times[idx]
        rows = derivative_rows(self.order, d, tau)  # (M, K)
        out = np.einsum("mk,mka->ma", rows, self.coefficients[idx])
        if after.any():
            if d == 0:
                out[after] = self.coefficients[-1].T @ derivative_rows(
                    self.order, 0, times[-1] - times[-2]
                )
            else:
                out[after] = 0.0
        return out[0] if scalar else out

    def state(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position (3,), velocity (3,), acceleration (3,)) at one time ``t_s``: the same
        values as :meth:`position`, :meth:`velocity` and :meth:`acceleration`, in one
        evaluation (the setpoint stream's call)."""
        t = float(t_s)
        if not math.isfinite(t):
            raise InputError(f"t {t_s} is not finite")
        pva = _sk.poly_state(self.times, self.coefficients, t)  # one compiled evaluation
        return pva[0], pva[1], pva[2]

    def position(self, t: float | np.ndarray) -> np.ndarray:
        """Position p_enu_m: scalar t -> (3,), array (M,) -> (M, 3)."""
        return self.derivative(t, 0)

    def velocity(self, t: float | np.ndarray) -> np.ndarray:
        """Velocity v_enu_m_s, same shapes as :meth:`position`."""
        return self.derivative(t, 1)

    def acceleration(self, t: float | np.ndarray) -> np.ndarray:
        """Acceleration a_enu_m_s2, same shapes as :meth:`position`."""
        return self.derivative(t, 2)

    def jerk(self, t: float | np.ndarray) -> np.ndarray:
        """Jerk (m/s^3), same shapes as :meth:`position`."""
        return self.derivative(t, 3)

    def jerk_integral(self) -> float:
        """integral_{t_start}^{t_end} ||x'''(t)||^2 dt, exact."""
        total = 0.0
        for i in range(self.coefficients.shape[0]):
            q = jerk_cost_matrix(self.order, float(self.times[i + 1] - self.times[i]))
            c = self.coefficients[i]
            total += float(np.einsum("ka,kl,la->", c, q, c))
        return total
