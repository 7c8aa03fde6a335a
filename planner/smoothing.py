"""Smooth, dynamically feasible chase trajectory through the DAG's viewpoints (paper IV-B).

Given knot times ``t_0 < ... < t_N``, viewpoints ``w_1..w_N`` (one per knot after t_0) and
the vehicle's state at t_0, find a piecewise polynomial x(t) (degree ``order``, one piece per
``[t_i, t_{i+1}]``, in *local* time ``tau = t - t_i`` for conditioning) minimising::

    integral_{t_0}^{t_N} ||x'''(t)||^2 dt  +  rho * sum_i ||x(t_i) - w_i||^2

subject to x(t_0) = p0, x'(t_0) = v0, x''(t_0) = a0, continuity of derivatives 0..C at the
interior knots, and optionally |x'_k| <= v_max_k, |x''_k| <= a_max_k (per axis k) and
z >= z_min at ``samples_per_segment`` sample points in each segment.

Choices
-------
- **C4 continuity with order 5 (default).** For the paper's problem (no limits) the
  Euler-Lagrange equation gives x^(6) = 0 between knots and continuity of x..x'''' at each
  knot (only x^(5) jumps, by the waypoint "force" rho (x(t_i) - w_i)). So the exact
  minimiser over *all* smooth functions is a C4 piecewise quintic: with order 5 and C4 the
  QP loses nothing, and the setpoint's jerk is continuous. ``continuity`` can be lowered
  (down to 2) to give the inequality constraints more freedom.
- **One QP per axis.** Cost and constraints do not couple x, y and z (limits are per axis,
  the altitude bound only touches z), so the joint Hessian is block diagonal and the joint
  problem is exactly three independent QPs of ``N * (order + 1)`` variables. Solving them
  separately is cheaper (3 n^3 instead of 27 n^3 for a dense factorisation) and reports
  which axis failed.
- **Limits at samples.** Samples are at ``tau = T_i * s / S`` for ``s = 1..S`` (never at t_0,
  where the state is fixed by the vehicle). Between samples a limit may be exceeded slightly.
- **Soft limits (default).** A vehicle already over the speed limit, or below the altitude
  floor, cannot satisfy hard limits at the first samples (8 m/s cannot become 6 m/s within
  0.2 s at 4 m/s^2), and a hard QP would then leave the vehicle without a plan. So each bound
  kind gets one slack per segment with a stiff quadratic penalty (``slack_weight`` s^2):
  slacks are zero while no limit binds, within ~1e-3 of zero when one binds in a feasible
  problem, and otherwise only the segments that must violate do, by about the least amount;
  the result says so (``"solved_relaxed"``, ``limit_excess``, ``detail``).
  ``soft_limits=False`` gives the hard QP.

Half-spaces (collision repair)
------------------------------
:func:`smooth_joint` solves the same problem as :func:`smooth_with_params` (same cost, same
soft limits) as **one** ProxSuite QP over all three axes, because a :class:`HalfSpace`
``normal . x(t_s) >= offset_m`` couples x, y and z. :mod:`planner.safety` uses it to push a
spline that clips the map back to the safe side of separating planes.

Beyond its time range, :class:`PolyTrajectory` holds safely (see its docstring).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from math import factorial

import numpy as np

from .errors import InputError
from .qp import QpProblem, QpSolution, solve_qp

__all__ = [
    "HalfSpace",
    "PolyTrajectory",
    "SmoothResult",
    "SmoothingParams",
    "build_spline_qp",
    "jerk_cost_matrix",
    "smooth",
    "smooth_joint",
    "smooth_with_params",
]

AXES = ("x", "y", "z")
# a slack above this (m/s, m/s^2 or m) counts as a relaxed limit; below it is the quadratic
# penalty's give on a binding limit (multiplier / (2 slack_weight)), not an infeasible start
_RELAXED_TOL = 1e-3


@dataclass(frozen=True, slots=True)
class SmoothingParams:
    """Configuration of the smoothing QP (TOML table ``[planner.smoothing]``).

    Attributes
    ----------
    order : int
        Polynomial degree per segment (>= 3).
    continuity : int
        Highest derivative continuous at interior knots (2 <= continuity <= order - 1).
    rho : float
        Waypoint weight, units 1/s^5 (the jerk integral is m^2/s^5, the waypoint term m^2).
        With 1 s segments, rho = 1000 keeps the curve within a few centimetres to decimetres of
        the viewpoints for typical chase manoeuvres.
    v_max_m_s : float or None
        Per-axis speed limit |v_k| at the samples (None: unconstrained).
    a_max_m_s2 : float or None
        Per-axis acceleration limit |a_k| at the samples.
    z_min_m : float or None
        Minimum altitude (ENU z) at the samples.
    samples_per_segment : int
        Constraint sample points per segment.
    soft_limits : bool
        Soft limits with per-segment slacks (see :func:`smooth`), so a vehicle that starts over
        a limit or below the floor still gets a plan (status ``"solved_relaxed"``).
    slack_weight : float
        Quadratic penalty weight of a slack (per (m/s)^2, (m/s^2)^2 or m^2). A binding limit
        is widened by its multiplier / (2 slack_weight): ~3e-4 m/s in a hard-braking test at
        1e8, below the 1e-3 reporting threshold. 1e10 made ProxQP stall on infeasible starts.
    qp_eps_abs : float
        ProxQP absolute tolerance.
    qp_max_iter : int
        ProxQP outer-iteration cap (an infeasible hard problem runs to it: keep it modest).
    """

    order: int = 5
    continuity: int = 4
    rho: float = 1000.0
    v_max_m_s: float | None = 6.0
    a_max_m_s2: float | None = 4.0
    z_min_m: float | None = 1.0
    samples_per_segment: int = 5
    soft_limits: bool = True
    slack_weight: float = 1e8
    qp_eps_abs: float = 1e-7
    qp_max_iter: int = 100

    def __post_init__(self) -> None:
        _check_structure(self.order, self.continuity, self.samples_per_segment)
        if not (np.isfinite(self.rho) and self.rho > 0):
            raise InputError(f"rho must be positive and finite, got {self.rho}")
        for name in ("v_max_m_s", "a_max_m_s2"):
            v = getattr(self, name)
            if v is not None and not (np.isfinite(v) and v > 0):
                raise InputError(f"{name} must be positive and finite or None, got {v}")
        if self.z_min_m is not None and not np.isfinite(self.z_min_m):
            raise InputError(f"z_min_m must be finite or None, got {self.z_min_m}")
        if not (np.isfinite(self.slack_weight) and self.slack_weight > 0):
            raise InputError(f"slack_weight must be positive, got {self.slack_weight}")
        if not (self.qp_eps_abs > 0 and self.qp_max_iter >= 1):
            raise InputError("qp_eps_abs must be > 0 and qp_max_iter >= 1")


def _check_structure(order: int, continuity: int, samples_per_segment: int) -> None:
    if order < 3:
        raise InputError(f"order must be >= 3 (jerk is minimised), got {order}")
    if not 2 <= continuity <= order - 1:
        raise InputError(f"continuity must be in [2, order - 1] = [2, {order - 1}], got {continuity}")
    if samples_per_segment < 1:
        raise InputError(f"samples_per_segment must be >= 1, got {samples_per_segment}")


def _falling_table(size: int) -> np.ndarray:
    """F[d, k] = k! / (k - d)! for k >= d else 0; shape (size, size), read-only."""
    F = np.zeros((size, size))
    for d in range(size):
        for k in range(d, size):
            F[d, k] = factorial(k) / factorial(k - d)
    F.setflags(write=False)
    return F


_FALLING = _falling_table(12)  # a constant (read-only), covers order <= 11


def _falling_factorials(order: int) -> np.ndarray:
    """F[d, k] = k! / (k - d)! for 0 <= d, k <= order."""
    if order < _FALLING.shape[0]:
        return _FALLING[: order + 1, : order + 1]
    return _falling_table(order + 1)


def _deriv_row(order: int, d: int, tau: float | np.ndarray) -> np.ndarray:
    """Row(s) r with r @ c = d-th derivative of sum_k c_k tau^k at tau; shape (..., order+1)."""
    tau_a = np.asarray(tau, dtype=np.float64)
    k = np.arange(order + 1)
    powers = np.maximum(k - d, 0)
    return _falling_factorials(order)[d] * np.power(tau_a[..., None], powers)


def jerk_cost_matrix(order: int, duration_s: float) -> np.ndarray:
    """Q (order+1, order+1) with c^T Q c = integral_0^T (d^3/dtau^3 sum_k c_k tau^k)^2 dtau."""
    a = _falling_factorials(order)[3]  # k (k-1) (k-2), zero for k < 3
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
            raise InputError(f"coefficients have shape {c.shape}; expected ({t.shape[0] - 1}, order+1, 3)")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(c))):
            raise InputError("trajectory times/coefficients contain NaN or inf")
        if np.any(np.diff(t) <= 0):
            raise InputError("trajectory times must be strictly increasing")
        t.setflags(write=False)
        c.setflags(write=False)
        object.__setattr__(self, "times", t)
        object.__setattr__(self, "coefficients", c)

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
        tt = np.atleast_1d(t_arr)
        if tt.ndim != 1:
            raise InputError(f"t has shape {t_arr.shape}; expected scalar or (M,)")
        if not np.all(np.isfinite(tt)):
            raise InputError("t contains NaN or inf")
        if d < 0:
            raise InputError(f"derivative order must be >= 0, got {d}")
        if d > self.order:
            zeros = np.zeros((tt.shape[0], 3))
            return zeros[0] if scalar else zeros
        after = tt > self.times[-1]
        tq = np.clip(tt, self.times[0], self.times[-1])
        n_seg = self.coefficients.shape[0]
        idx = np.clip(np.searchsorted(self.times, tq, side="right") - 1, 0, n_seg - 1)
        tau = tq - self.times[idx]
        rows = _deriv_row(self.order, d, tau)  # (M, K)
        out = np.einsum("mk,mka->ma", rows, self.coefficients[idx])
        if d == 0:
            if np.any(after):
                out[after] = self.coefficients[-1].T @ _deriv_row(self.order, 0, self.times[-1] - self.times[-2])
        else:
            out[after] = 0.0
        return out[0] if scalar else out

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


@dataclass(frozen=True, slots=True)
class SmoothResult:
    """Outcome of :func:`smooth`.

    Attributes
    ----------
    status : str
        ``"solved"``; ``"solved_relaxed"`` when soft limits had to be widened (see
        ``detail``/``limit_excess``); or the first failing axis' QP status
        (``"max_iter_reached"``, ``"primal_infeasible"``, ...; see :mod:`planner.qp`).
    ok : bool
        All three axes solved (``"solved"`` or ``"solved_relaxed"``).
    trajectory : PolyTrajectory or None
        None unless ``ok``.
    cost : float
        Objective value (jerk integral + rho * waypoint residuals), summed over axes; NaN if not ok.
    iterations : int
        ProxQP iterations summed over axes.
    axis_status : tuple[str, str, str]
        Status of the x, y and z QPs.
    primal_residual : float
        Largest constraint violation of the QPs as posed (with slacks, if soft).
    limit_excess : float
        Largest amount by which a soft limit was widened (m/s, m/s^2 or m; 0 if none).
    detail : str
        Human-readable summary, e.g. ``"z: max_iter_reached (violation 3.2)"``.
    """

    status: str
    ok: bool
    trajectory: PolyTrajectory | None
    cost: float
    iterations: int
    axis_status: tuple[str, ...]
    primal_residual: float
    limit_excess: float
    detail: str


@dataclass(frozen=True, slots=True)
class _SplineStructure:
    """The parts of the smoothing QP that depend only on the knot times (shared by all axes)."""

    H: np.ndarray  # (n, n) 2 (jerk Gram + rho E^T E)
    E: np.ndarray  # (N, n) rows evaluating x(t_i), i = 1..N
    A: np.ndarray  # (n_eq, n) initial conditions then continuity rows
    rows: dict[int, np.ndarray]  # derivative order -> (N * S, n) sample rows
    rho: float


def _spline_structure(
    times: np.ndarray, order: int, rho: float, continuity: int, samples_per_segment: int
) -> _SplineStructure:
    t = np.asarray(times, dtype=np.float64)
    n_seg = t.shape[0] - 1
    K = order + 1
    n = n_seg * K
    dur = np.diff(t)
    H = np.zeros((n, n))
    E = np.zeros((n_seg, n))
    for i in range(n_seg):
        sl = slice(i * K, (i + 1) * K)
        e = _deriv_row(order, 0, dur[i])
        E[i, sl] = e
        H[sl, sl] = 2.0 * (jerk_cost_matrix(order, dur[i]) + rho * np.outer(e, e))
    n_eq = 3 + (n_seg - 1) * (continuity + 1)
    A = np.zeros((n_eq, n))
    F = _falling_factorials(order)
    A[:3, :K] = F[:3] * (np.arange(K)[None, :] == np.arange(3)[:, None])  # d-th derivative at tau = 0
    ds = np.arange(continuity + 1)
    start_rows = F[: continuity + 1] * (np.arange(K)[None, :] == ds[:, None])
    for i in range(1, n_seg):
        r = 3 + (i - 1) * (continuity + 1)
        end_rows = F[: continuity + 1] * np.power(dur[i - 1], np.maximum(np.arange(K)[None, :] - ds[:, None], 0))
        A[r : r + continuity + 1, (i - 1) * K : i * K] = end_rows
        A[r : r + continuity + 1, i * K : (i + 1) * K] = -start_rows
    S = samples_per_segment
    taus = dur[:, None] * (np.arange(1, S + 1) / S)[None, :]  # (n_seg, S)
    rows: dict[int, np.ndarray] = {}
    for d in (0, 1, 2):
        R = np.zeros((n_seg * S, n))
        vals = _deriv_row(order, d, taus)  # (n_seg, S, K)
        for i in range(n_seg):
            R[i * S : (i + 1) * S, i * K : (i + 1) * K] = vals[i]
        rows[d] = R
    return _SplineStructure(H=0.5 * (H + H.T), E=E, A=A, rows=rows, rho=float(rho))


def _assemble(
    st: _SplineStructure,
    targets: np.ndarray,
    initial_state: np.ndarray,
    v_max: float | None,
    a_max: float | None,
    p_min: float | None,
    slack_weight: float | None = None,
) -> QpProblem:
    """One axis' QP. With ``slack_weight`` the limits are soft: one slack variable per bound
    kind and segment (appended after the coefficients, kind-major) widens that segment's bound,
    at a cost ``slack_weight * s^2``. (A linear exact penalty with ``s >= 0`` rows made ProxQP
    take 25-60 iterations even when no limit binds; the quadratic one keeps the 2 of the hard
    QP there, at the price of widening a *binding* bound by multiplier / (2 slack_weight).)"""
    n_c = st.H.shape[0]
    n_seg = st.E.shape[0]
    m = st.rows[0].shape[0]
    S = m // n_seg
    kinds = [(d, lim) for d, lim in ((1, v_max), (2, a_max), (0, p_min)) if lim is not None]
    soft = slack_weight is not None and bool(kinds)
    n_s = len(kinds) * n_seg if soft else 0
    n = n_c + n_s
    H = st.H
    g = -2.0 * st.rho * (targets @ st.E)
    A = st.A
    if soft:
        assert slack_weight is not None
        H = np.zeros((n, n))
        H[:n_c, :n_c] = st.H
        H[n_c:, n_c:] = np.eye(n_s) * (2.0 * slack_weight)
        g = np.concatenate([g, np.zeros(n_s)])
        A = np.hstack([st.A, np.zeros((st.A.shape[0], n_s))])
    b = np.zeros(A.shape[0])
    b[:3] = initial_state
    blocks: list[np.ndarray] = []
    lows: list[np.ndarray] = []
    ups: list[np.ndarray] = []
    inf = np.full(m, np.inf)
    for j, (d, lim) in enumerate(kinds):
        R = st.rows[d]
        if soft:
            E_s = np.zeros((m, n_s))
            E_s[np.arange(m), j * n_seg + np.arange(m) // S] = 1.0  # sample -> its segment's slack
            if d == 0:  # floor: x + s >= p_min
                blocks.append(np.hstack([R, E_s]))
                lows.append(np.full(m, lim))
                ups.append(inf)
            else:  # |x^(d)| <= lim + s as two one-sided rows
                blocks.append(np.hstack([R, -E_s]))
                lows.append(-inf)
                ups.append(np.full(m, lim))
                blocks.append(np.hstack([R, E_s]))
                lows.append(np.full(m, -lim))
                ups.append(inf)
        elif d == 0:
            blocks.append(R)
            lows.append(np.full(m, lim))
            ups.append(inf)
        else:
            blocks.append(R)
            lows.append(np.full(m, -lim))
            ups.append(np.full(m, lim))
    C = np.concatenate(blocks) if blocks else np.zeros((0, n))
    lo_a = np.concatenate(lows) if lows else np.zeros(0)
    up_a = np.concatenate(ups) if ups else np.zeros(0)
    return QpProblem(H=H, g=g, A=A, b=b, C=C, l=lo_a, u=up_a)


def build_spline_qp(
    times: np.ndarray,
    targets: np.ndarray,
    initial_state: np.ndarray,
    *,
    order: int = 5,
    rho: float,
    continuity: int = 4,
    samples_per_segment: int = 5,
    v_max: float | None = None,
    a_max: float | None = None,
    p_min: float | None = None,
) -> QpProblem:
    """Matrices of the smoothing QP for **one axis**.

    Variables are ``c[i * (order+1) + k]``, the coefficient of ``tau**k`` of segment ``i`` in
    local time ``tau = t - times[i]``. The QP's objective ``1/2 c^T H c + g^T c`` equals the
    problem's cost minus the constant ``rho * sum(targets**2)``.

    Parameters
    ----------
    times : np.ndarray, shape (N+1,)
        Strictly increasing knot times, s.
    targets : np.ndarray, shape (N,)
        Waypoint coordinate for knots 1..N, m.
    initial_state : np.ndarray, shape (3,)
        Position, velocity and acceleration at times[0] (m, m/s, m/s^2).
    order, rho, continuity, samples_per_segment
        See :class:`SmoothingParams`.
    v_max, a_max : float, optional
        Symmetric velocity / acceleration bounds at the samples.
    p_min : float, optional
        Lower position bound at the samples (the altitude floor on z).

    Returns
    -------
    QpProblem
        Equality rows: 3 initial conditions (p, v, a), then ``continuity + 1`` rows per
        interior knot. Inequality rows in blocks of ``N * samples_per_segment`` (segment-major
        samples): velocity, then acceleration, then position, each block only if its bound is
        given.
    """
    _check_structure(order, continuity, samples_per_segment)
    t = np.asarray(times, dtype=np.float64)
    w = np.asarray(targets, dtype=np.float64)
    x0 = np.asarray(initial_state, dtype=np.float64)
    if t.ndim != 1 or t.shape[0] < 2 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise InputError(f"times must be (N+1,) finite and strictly increasing, got shape {t.shape}")
    n_seg = t.shape[0] - 1
    if w.shape != (n_seg,) or x0.shape != (3,):
        raise InputError(f"targets {w.shape} / initial_state {x0.shape}; expected ({n_seg},) / (3,)")
    if not (np.isfinite(rho) and rho > 0):
        raise InputError(f"rho must be positive and finite, got {rho}")
    st = _spline_structure(t, order, rho, continuity, samples_per_segment)
    return _assemble(st, w, x0, v_max, a_max, p_min)


def _per_axis(name: str, v: float | np.ndarray | None) -> np.ndarray | None:
    if v is None:
        return None
    a = np.broadcast_to(np.asarray(v, dtype=np.float64), (3,)) if np.ndim(v) == 0 else np.asarray(v, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or np.any(a <= 0):
        raise InputError(f"{name} must be a positive number or (3,) per-axis array, got {v!r}")
    return a


def _vec3(name: str, v: np.ndarray) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise InputError(f"{name} must be a finite (3,) ENU vector, got shape {a.shape}")
    return a


def _check_problem(
    times: np.ndarray, waypoints: np.ndarray, p0: np.ndarray, v0: np.ndarray, a0: np.ndarray, rho: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validated times (N+1,), waypoints (N, 3) and initial state (3 derivatives, 3 axes)."""
    t = np.asarray(times, dtype=np.float64)
    if t.ndim != 1 or t.shape[0] < 2:
        raise InputError(f"times has shape {t.shape}; expected (N+1,) with N >= 1")
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise InputError("times must be finite and strictly increasing")
    n_seg = t.shape[0] - 1
    w = np.asarray(waypoints, dtype=np.float64)
    if w.shape != (n_seg, 3) or not np.all(np.isfinite(w)):
        raise InputError(f"waypoints have shape {w.shape} (or NaN); expected ({n_seg}, 3) finite ENU metres")
    state = np.stack([_vec3("p0", p0), _vec3("v0", v0), _vec3("a0", a0)])  # (3 derivs, 3 axes)
    if not (np.isfinite(rho) and rho > 0):
        raise InputError(f"rho must be positive and finite, got {rho}")
    return t, w, state


def _relaxed_notes(
    axis: int, bounds: tuple[float | None, ...], slack: np.ndarray, n_seg: int
) -> tuple[list[str], float]:
    """Which soft limits of one axis were widened (slacks laid out as in :func:`_assemble`)."""
    if slack.size == 0:
        return [], 0.0
    rows = slack.reshape(-1, n_seg)
    names = [name for name, b in zip(("velocity", "acceleration", "altitude floor"), bounds) if b is not None]
    notes: list[str] = []
    excess = 0.0
    for name, row in zip(names, rows):
        for i in np.flatnonzero(row > _RELAXED_TOL):
            notes.append(f"{AXES[axis]} {name} limit relaxed by {row[i]:.3g} in segment {i}")
            excess = max(excess, float(row[i]))
    return notes, excess


def _resample(previous: PolyTrajectory, times: np.ndarray, order: int) -> np.ndarray:
    """Least-squares fit of the previous plan's positions on the new segments: (N, K, 3)."""
    K = order + 1
    m = 2 * K
    u = np.linspace(0.0, 1.0, m)
    out = np.empty((times.shape[0] - 1, K, 3))
    for i in range(times.shape[0] - 1):
        T = times[i + 1] - times[i]
        taus = u * T
        V = _deriv_row(order, 0, taus)  # (m, K)
        P = previous.position(times[i] + taus)  # (m, 3)
        out[i] = np.linalg.lstsq(V, P, rcond=None)[0]
    return out


def smooth(
    times: np.ndarray,
    waypoints: np.ndarray,
    p0: np.ndarray,
    v0: np.ndarray,
    a0: np.ndarray,
    *,
    order: int = 5,
    rho: float,
    continuity: int = 4,
    v_max: float | np.ndarray | None = None,
    a_max: float | np.ndarray | None = None,
    z_min: float | None = None,
    samples_per_segment: int = 5,
    warm_start: PolyTrajectory | SmoothResult | None = None,
    soft_limits: bool = True,
    slack_weight: float = 1e8,
    eps_abs: float = 1e-7,
    max_iter: int = 100,
) -> SmoothResult:
    """Solve the smoothing QP (see module docstring) with ProxSuite, one axis at a time.

    Parameters
    ----------
    times : np.ndarray, shape (N+1,)
        Knot times t_0..t_N, s, strictly increasing; t_0 is "now".
    waypoints : np.ndarray, shape (N, 3)
        Viewpoints w_1..w_N for t_1..t_N, ENU m.
    p0, v0, a0 : np.ndarray, shape (3,)
        Vehicle position (m), velocity (m/s), acceleration (m/s^2) at t_0, ENU.
    order, rho, continuity, samples_per_segment
        See :class:`SmoothingParams`.
    v_max, a_max : float or np.ndarray (3,), optional
        Per-axis |velocity| / |acceleration| bounds at the samples.
    z_min : float, optional
        Altitude floor (ENU z, m) at the samples.
    warm_start : PolyTrajectory or SmoothResult, optional
        Previous plan (a failed SmoothResult is ignored); its positions on the new segments are
        fitted and given to ProxQP as the primal starting point.
    soft_limits : bool
        Limits as soft constraints (default): a per-segment slack widens a bound only when the
        hard problem is infeasible (a vehicle starting over the speed limit or below the
        floor); the result then has status ``"solved_relaxed"`` and reports the excess. With
        False the limits are hard and such a start gives ``ok=False``.
    slack_weight : float
        Quadratic penalty weight of a slack (see :class:`SmoothingParams`).
    eps_abs, max_iter
        ProxQP settings.

    Returns
    -------
    SmoothResult
        ``ok`` False (with ``status``/``detail``) when any axis is infeasible or does not
        converge; never raises for solver failure. Raises ``InputError`` for bad input.
    """
    _check_structure(order, continuity, samples_per_segment)
    t, w, state = _check_problem(times, waypoints, p0, v0, a0, rho)
    n_seg = t.shape[0] - 1
    vm = _per_axis("v_max", v_max)
    am = _per_axis("a_max", a_max)
    if z_min is not None and not np.isfinite(z_min):
        raise InputError(f"z_min must be finite or None, got {z_min}")
    prev = warm_start.trajectory if isinstance(warm_start, SmoothResult) else warm_start
    guess = _resample(prev, t, order) if prev is not None else None

    if not (np.isfinite(slack_weight) and slack_weight > 0):
        raise InputError(f"slack_weight must be positive and finite, got {slack_weight}")
    K = order + 1
    n_c = n_seg * K
    coeffs = np.empty((n_seg, K, 3))
    sols: list[QpSolution] = []
    relaxed: list[str] = []
    max_excess = 0.0
    st = _spline_structure(t, order, rho, continuity, samples_per_segment)
    for k in range(3):
        bounds = (
            None if vm is None else float(vm[k]),
            None if am is None else float(am[k]),
            z_min if k == 2 else None,
        )
        qp = _assemble(st, w[:, k], state[:, k], *bounds, slack_weight=slack_weight if soft_limits else None)
        x0 = None
        if guess is not None:
            x0 = np.concatenate([guess[:, :, k].reshape(-1), np.zeros(qp.n - n_c)])
        sol = solve_qp(qp, x0=x0, eps_abs=eps_abs, max_iter=max_iter)
        sols.append(sol)
        c = sol.x[:n_c]
        coeffs[:, :, k] = c.reshape(n_seg, K)
        notes, excess = _relaxed_notes(k, bounds, sol.x[n_c:], n_seg)
        relaxed += notes
        max_excess = max(max_excess, excess)
    statuses = tuple(s.status for s in sols)
    iterations = sum(s.iterations for s in sols)
    residual = max(s.primal_residual for s in sols)
    failed = [(AXES[k], s) for k, s in enumerate(sols) if not s.ok]
    if failed:
        detail = "; ".join(f"{a}: {s.status} (violation {s.primal_residual:.3g})" for a, s in failed)
        return SmoothResult(
            status=failed[0][1].status,
            ok=False,
            trajectory=None,
            cost=float("nan"),
            iterations=iterations,
            axis_status=statuses,
            primal_residual=residual,
            limit_excess=max_excess,
            detail=detail,
        )
    traj = PolyTrajectory(times=t, coefficients=coeffs)
    residuals = traj.position(t[1:]) - w if n_seg else np.zeros((0, 3))
    cost = traj.jerk_integral() + rho * float(np.sum(residuals**2))
    return SmoothResult(
        status="solved_relaxed" if relaxed else "solved",
        ok=True,
        trajectory=traj,
        cost=float(cost),
        iterations=iterations,
        axis_status=statuses,
        primal_residual=residual,
        limit_excess=max_excess,
        detail="; ".join(relaxed) if relaxed else "solved",
    )


def smooth_with_params(
    times: np.ndarray,
    waypoints: np.ndarray,
    p0: np.ndarray,
    v0: np.ndarray,
    a0: np.ndarray,
    params: SmoothingParams,
    *,
    warm_start: PolyTrajectory | SmoothResult | None = None,
) -> SmoothResult:
    """:func:`smooth` with every setting taken from ``params``."""
    return smooth(
        times,
        waypoints,
        p0,
        v0,
        a0,
        order=params.order,
        rho=params.rho,
        continuity=params.continuity,
        v_max=params.v_max_m_s,
        a_max=params.a_max_m_s2,
        z_min=params.z_min_m,
        samples_per_segment=params.samples_per_segment,
        warm_start=warm_start,
        soft_limits=params.soft_limits,
        slack_weight=params.slack_weight,
        eps_abs=params.qp_eps_abs,
        max_iter=params.qp_max_iter,
    )


# Relative ProxQP tolerance of the joint solve. When half-spaces force a soft limit wide open
# by e, its multiplier is 2 slack_weight e (~1e8), and the absolute dual residual cannot get
# below ~1e-7 in double precision: with eps_rel = 0 such feasible QPs ran to max_iter (8 of 8
# captured from the planner), with 1e-12 they solved in 70-210 iterations. Problems whose
# limits do not bind have terms ~1e3, where 1e-12 adds nothing to eps_abs.
_JOINT_EPS_REL = 1e-12


@dataclass(frozen=True, slots=True)
class HalfSpace:
    """A hard position constraint ``normal . x(t_s) >= offset_m`` for :func:`smooth_joint`.

    Attributes
    ----------
    t_s : float
        Absolute time, s, within the knot times ``[t_0, t_N]`` (at ``t_0`` the position is
        the vehicle's, so a half-space there is either already met or makes the QP infeasible).
    normal : np.ndarray, shape (3,)
        Unit normal, ENU (norm within 1e-6 of 1; not normalised silently, since that would
        change what ``offset_m`` means).
    offset_m : float
        Signed distance of the plane from the ENU origin along ``normal``, m.
    """

    t_s: float
    normal: np.ndarray
    offset_m: float

    def __post_init__(self) -> None:
        n = np.array(self.normal, dtype=np.float64)
        if n.shape != (3,) or not np.all(np.isfinite(n)):
            raise InputError(f"half-space normal must be a finite (3,) vector, got shape {n.shape}")
        if abs(float(np.linalg.norm(n)) - 1.0) > 1e-6:
            raise InputError(f"half-space normal must be a unit vector, got norm {np.linalg.norm(n):.6g}")
        if not (np.isfinite(self.t_s) and np.isfinite(self.offset_m)):
            raise InputError(f"half-space t_s={self.t_s} / offset_m={self.offset_m} must be finite")
        n.setflags(write=False)
        object.__setattr__(self, "normal", n)
        object.__setattr__(self, "t_s", float(self.t_s))
        object.__setattr__(self, "offset_m", float(self.offset_m))

    def margin_m(self, p_enu_m: np.ndarray) -> np.ndarray | float:
        """``normal . p - offset_m`` (>= 0 inside): p (3,) -> float, (M, 3) -> (M,)."""
        v = np.asarray(p_enu_m, dtype=np.float64) @ self.normal - self.offset_m
        return float(v) if np.ndim(v) == 0 else v


def smooth_joint(
    times: np.ndarray,
    waypoints: np.ndarray,
    p0: np.ndarray,
    v0: np.ndarray,
    a0: np.ndarray,
    params: SmoothingParams,
    *,
    halfspaces: Sequence[HalfSpace] = (),
    warm_start: PolyTrajectory | SmoothResult | None = None,
) -> SmoothResult:
    """:func:`smooth_with_params`' problem as one 3-axis QP, plus hard half-space constraints.

    The variables are the three axes' coefficient (and slack) vectors of :func:`smooth`,
    stacked x, y, z; cost, equalities and the (soft, by default) v/a/z limits are those
    axes' blocks, unchanged, so without half-spaces the solution equals
    :func:`smooth_with_params`' within the QP tolerance. Each :class:`HalfSpace` adds one row
    ``sum_k normal_k x_k(t_s) >= offset_m`` that couples the axes.

    **Half-spaces are hard.** They are collision constraints: a soft plane would let the
    optimiser trade a few centimetres of clearance for less jerk, and then nothing could
    certify the result; the caller (:func:`planner.safety.repair_trajectory`) re-checks the
    curve and falls back when the planes cannot all be met. The v/a/z limits stay soft (as in
    :func:`smooth`), so a feasible set of planes always gives a plan; a dodge that needs more
    than the limits shows as ``"solved_relaxed"`` with ``limit_excess``. Conflicting planes
    (or a plane at ``t_0`` that the start violates) give ``ok=False`` with ProxQP's status
    (``"primal_infeasible"``, or ``"max_iter_reached"`` when its detection does not fire).

    Parameters
    ----------
    times : np.ndarray, shape (N+1,)
        Knot times, s, strictly increasing.
    waypoints : np.ndarray, shape (N, 3)
        Viewpoints for t_1..t_N, ENU m.
    p0, v0, a0 : np.ndarray, shape (3,)
        Vehicle state at t_0, ENU (m, m/s, m/s^2).
    params : SmoothingParams
        Every QP setting (as :func:`smooth_with_params`).
    halfspaces : sequence of HalfSpace
        Hard constraints; each ``t_s`` must lie in ``[t_0, t_N]`` (InputError otherwise).
    warm_start : PolyTrajectory or SmoothResult, optional
        Previous plan or the unconstrained solution (primal starting point).

    Returns
    -------
    SmoothResult
        ``axis_status`` repeats the joint status for x, y and z; ``detail`` names the
        half-spaces violated by more than 1e-6 m (none when ok). Never raises for solver
        failure; InputError for bad input.
    """
    order, S = params.order, params.samples_per_segment
    t, w, state = _check_problem(times, waypoints, p0, v0, a0, params.rho)
    hs = tuple(halfspaces)
    for h in hs:
        if not isinstance(h, HalfSpace):
            raise InputError(f"halfspaces must be HalfSpace instances, got {type(h).__name__}")
        if not t[0] <= h.t_s <= t[-1]:
            raise InputError(f"half-space at t_s={h.t_s} lies outside the knot times [{t[0]}, {t[-1]}]")
    n_seg = t.shape[0] - 1
    K = order + 1
    n_c = n_seg * K
    st = _spline_structure(t, order, params.rho, params.continuity, S)
    vm = _per_axis("v_max", params.v_max_m_s)
    am = _per_axis("a_max", params.a_max_m_s2)
    axis_bounds: list[tuple[float | None, ...]] = []
    qps: list[QpProblem] = []
    for k in range(3):
        bounds = (
            None if vm is None else float(vm[k]),
            None if am is None else float(am[k]),
            params.z_min_m if k == 2 else None,
        )
        axis_bounds.append(bounds)
        sw = params.slack_weight if params.soft_limits else None
        qps.append(_assemble(st, w[:, k], state[:, k], *bounds, slack_weight=sw))
    offsets = np.cumsum([0] + [q.n for q in qps])
    n = int(offsets[-1])

    def block_diag(mats: list[np.ndarray]) -> np.ndarray:
        out = np.zeros((sum(m.shape[0] for m in mats), n))
        r = 0
        for k, m in enumerate(mats):
            out[r : r + m.shape[0], offsets[k] : offsets[k + 1]] = m
            r += m.shape[0]
        return out

    H = block_diag([q.H for q in qps])
    A = block_diag([q.A for q in qps])
    C_hs = np.zeros((len(hs), n))
    for j, h in enumerate(hs):
        i = min(int(np.searchsorted(t, h.t_s, side="right")) - 1, n_seg - 1)
        row = _deriv_row(order, 0, h.t_s - t[i])
        for k in range(3):
            C_hs[j, offsets[k] + i * K : offsets[k] + (i + 1) * K] = h.normal[k] * row
    qp = QpProblem(
        H=0.5 * (H + H.T),
        g=np.concatenate([q.g for q in qps]),
        A=A,
        b=np.concatenate([q.b for q in qps]),
        C=np.vstack([block_diag([q.C for q in qps]), C_hs]),
        l=np.concatenate([q.l for q in qps] + [np.array([h.offset_m for h in hs])]),
        u=np.concatenate([q.u for q in qps] + [np.full(len(hs), np.inf)]),
    )
    prev = warm_start.trajectory if isinstance(warm_start, SmoothResult) else warm_start
    x0 = None
    if prev is not None:
        guess = _resample(prev, t, order)
        x0 = np.concatenate(
            [np.concatenate([guess[:, :, k].reshape(-1), np.zeros(qps[k].n - n_c)]) for k in range(3)]
        )
    sol = solve_qp(qp, x0=x0, eps_abs=params.qp_eps_abs, eps_rel=_JOINT_EPS_REL, max_iter=params.qp_max_iter)
    coeffs = np.stack([sol.x[offsets[k] : offsets[k] + n_c].reshape(n_seg, K) for k in range(3)], axis=-1)
    relaxed: list[str] = []
    max_excess = 0.0
    for k in range(3):
        notes, excess = _relaxed_notes(k, axis_bounds[k], sol.x[offsets[k] + n_c : offsets[k + 1]], n_seg)
        relaxed += notes
        max_excess = max(max_excess, excess)
    statuses = (sol.status,) * 3
    if not sol.ok:
        return SmoothResult(
            status=sol.status,
            ok=False,
            trajectory=None,
            cost=float("nan"),
            iterations=sol.iterations,
            axis_status=statuses,
            primal_residual=sol.primal_residual,
            limit_excess=max_excess,
            detail=f"joint QP with {len(hs)} half-space(s): {sol.status} (violation {sol.primal_residual:.3g})",
        )
    traj = PolyTrajectory(times=t, coefficients=coeffs)
    residuals = traj.position(t[1:]) - w
    cost = traj.jerk_integral() + params.rho * float(np.sum(residuals**2))
    notes = list(relaxed)
    if hs:
        pos = traj.position(np.array([h.t_s for h in hs]))
        margins = np.array([h.margin_m(p) for h, p in zip(hs, pos)])
        bad = np.flatnonzero(margins < -1e-6)
        if bad.size:
            notes.append(f"{bad.size} half-space(s) violated by up to {-margins.min():.3g} m")
    return SmoothResult(
        status="solved_relaxed" if relaxed else "solved",
        ok=True,
        trajectory=traj,
        cost=float(cost),
        iterations=sol.iterations,
        axis_status=statuses,
        primal_residual=sol.primal_residual,
        limit_excess=max_excess,
        detail="; ".join(notes) if notes else "solved",
    )
