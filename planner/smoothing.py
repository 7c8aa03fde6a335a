"""The smoothing QP: a min-jerk spline through the DAG's viewpoints (paper IV-B).

Given knot times ``t_0 < ... < t_N``, viewpoints ``w_1..w_N`` (one per knot after t_0) and
the vehicle's state at t_0, find a piecewise polynomial x(t) (degree ``order``, one piece per
``[t_i, t_{i+1}]``, in *local* time ``tau = t - t_i`` for conditioning; the result is a
:class:`planner.trajectory.PolyTrajectory`) minimising::

    integral_{t_0}^{t_N} ||x'''(t)||^2 dt  +  rho * sum_i ||x(t_i) - w_i||^2

subject to x(t_0) = p0, x'(t_0) = v0, x''(t_0) = a0, continuity of derivatives 0..C at the
interior knots, |x'_k| <= v_max, |x''_k| <= a_max (each axis k) and z >= z_min at
``samples_per_segment`` sample points in each segment, and optional hard half-spaces
``n . x(t_s) >= offset`` (the collision repair of :mod:`planner.safety`).

One API: ``SplineSmoother(params).smooth(times, waypoints, p0, v0, a0, halfspaces=...,
warm_start=...)`` keeps what depends only on the knot durations between calls (the planner
holds one); :func:`smooth` is the same call with the params as an argument and no cache.

How it is solved
----------------
Per axis, with c the ``n = N (order + 1)`` coefficients, the problem is
``min 1/2 c^T H c + g^T c  s.t.  A c = b,  l <= C c <= u`` with ``H = 2 (Q + rho E^T E)``
(Q the jerk Gram matrix, E the rows evaluating x(t_i)), ``g = -2 rho E^T w`` and
``b = (p0, v0, a0, 0, ...)``. H, A and C depend only on the knot durations and the
settings; g and b are linear in the waypoints and the start state.

1. **Closed form.** Without the inequalities the optimum is the KKT point
   ``[H A^T; A 0] [c; y] = [-g; b]``. The KKT matrix is nonsingular (A has full row rank and
   H is positive definite on its null space: a curve with zero jerk and a zero start state is
   zero) and depends only on the durations, so it is solved once for the ``N + 3`` unit
   right-hand sides (one per waypoint, one per start derivative), giving X (n, N + 3) with
   ``c = X [w; p0; v0; a0]``: the three axes cost one (n, N+3) x (N+3, 3) product. The
   inequalities are then evaluated at the samples (one product with the stacked sample
   rows). If none is violated (and every half-space holds), this point meets the KKT
   conditions of the inequality-constrained problem with zero multipliers, so it *is* the
   QP's optimum (the problem is strictly convex on the feasible set): the same answer, not
   an approximation; with soft limits every slack is zero.
2. **Per-axis active set, else per-axis QP** for the axes whose closed form violates a
   limit. First an exact equality-only solve (:class:`planner.qp.ActiveSetSolver`): the
   violated rows (the most violated sample of each run) become equalities at the bound they
   break, the KKT system of the axis' QP (slacks included, as the soft formulation defines
   them) is solved densely, and the answer is kept only if it verifies as the optimum of the
   full inequality problem (every row within 1e-9, the multipliers of the held rows of the
   right sign); rows with wrong-signed multipliers are dropped and newly violated ones added
   for up to 8 rounds. If it does not verify, a dense ProxQP per axis whose matrices were
   set up once for these durations (:class:`planner.qp.DenseQpSolver`; only g and b change
   per solve), started from the closed form. Cost and limits do not couple the axes, so
   this is exactly the joint problem, split.
3. **Joint QP** when half-spaces are given and the closed form violates something: one
   ProxQP over all three axes (a half-space couples them), built from the cached per-axis
   blocks plus one row per half-space.

Choices
-------
- **C4 continuity with order 5 (default).** For the paper's problem (no limits) the
  Euler-Lagrange equation gives x^(6) = 0 between knots and continuity of x..x'''' at each
  knot (only x^(5) jumps, by the waypoint "force" rho (x(t_i) - w_i)). So the exact
  minimiser over *all* smooth functions is a C4 piecewise quintic: with order 5 and C4 the
  QP loses nothing, and the setpoint's jerk is continuous. ``continuity`` can be lowered
  (down to 2) to give the inequality constraints more freedom.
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
- **Half-spaces are hard.** They are collision constraints: a soft plane would let the
  optimiser trade clearance for less jerk, and then nothing could certify the result.
- **Durations snapped to 1 us** (:data:`DURATION_QUANTUM_S`) to key the cache: knot times
  on a large clock (epoch seconds) have differences that wobble by ~1e-7 s. The spline is
  solved on the snapped durations, which moves a knot by < 1 us (< 6 um at 6 m/s).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from . import _stage_kernels as _sk
from .errors import InputError
from .qp import ActiveSetSolver, DenseQpSolver, QpProblem, QpSolution, solve_qp
from .trajectory import PolyTrajectory, derivative_rows, falling_factorials, jerk_cost_matrix

__all__ = [
    "DURATION_QUANTUM_S",
    "HalfSpace",
    "SmoothResult",
    "SmoothingParams",
    "SplineSmoother",
    "build_spline_qp",
    "smooth",
]

AXES = ("x", "y", "z")
# a slack above this (m/s, m/s^2 or m) counts as a relaxed limit; below it is the quadratic
# penalty's give on a binding limit (multiplier / (2 slack_weight)), not an infeasible start
_RELAXED_TOL = 1e-3
#: knot durations are snapped to multiples of this (s) before they key the cache
DURATION_QUANTUM_S = 1e-6
# knot-duration grids a SplineSmoother keeps (the planner uses one)
_CACHE_SIZE = 8
# Relative ProxQP tolerance of the joint solve. When half-spaces force a soft limit wide open
# by e, its multiplier is 2 slack_weight e (~1e8), and the absolute dual residual cannot get
# below ~1e-7 in double precision: with eps_rel = 0 such feasible QPs ran to max_iter (8 of 8
# captured from the planner), with 1e-12 they solved in 70-210 iterations. Problems whose
# limits do not bind have terms ~1e3, where 1e-12 adds nothing to eps_abs.
_JOINT_EPS_REL = 1e-12
# KKT solves the active-set rounds of an axis may take before the dual method takes over,
# and that method's steps before ProxQP does
_ACTIVE_SET_ROUNDS = 8
_ACTIVE_SET_DUAL_STEPS = 200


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
        Minimum altitude (ENU z) at the samples. Not a TOML key: a planner sets it from
        ``planner.min_altitude_m`` (``PlannerConfig``), the planner's one floor.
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
    v_max_m_s: float | None = 5.0
    a_max_m_s2: float | None = 4.0
    z_min_m: float | None = field(default=1.0, metadata={"derived_from": "planner.min_altitude_m"})
    samples_per_segment: int = 5
    soft_limits: bool = True
    slack_weight: float = 1e8
    qp_eps_abs: float = 1e-7
    qp_max_iter: int = 100

    def __post_init__(self) -> None:
        _check_structure(self.order, self.continuity, self.samples_per_segment)
        if not (np.isfinite(self.rho) and self.rho > 0):
            raise InputError(f"rho must be positive and finite, got {self.rho}")
        for name in ("v_max_m_s", "a_max_m_s2", "z_min_m"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int | float)):
                raise InputError(
                    f"{name} must be a number (the same for every axis) or None, got {v!r}"
                )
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
        raise InputError(
            f"continuity must be in [2, order - 1] = [2, {order - 1}], got {continuity}"
        )
    if samples_per_segment < 1:
        raise InputError(f"samples_per_segment must be >= 1, got {samples_per_segment}")


@dataclass(frozen=True, slots=True)
class HalfSpace:
    """A hard position constraint ``normal . x(t_s) >= offset_m``.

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
            raise InputError(
                f"half-space normal must be a unit vector, got norm {np.linalg.norm(n):.6g}"
            )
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


@dataclass(frozen=True, slots=True)
class SmoothResult:
    """Outcome of :meth:`SplineSmoother.smooth`.

    Attributes
    ----------
    status : str
        ``"solved"``; ``"solved_relaxed"`` when soft limits had to be widened (see
        ``detail``/``limit_excess``); or the first failing QP's status
        (``"max_iter_reached"``, ``"primal_infeasible"``, ...; see :mod:`planner.qp`).
    ok : bool
        Every axis solved (``"solved"`` or ``"solved_relaxed"``).
    trajectory : PolyTrajectory or None
        None unless ``ok``.
    cost : float
        Objective value (jerk integral + rho * waypoint residuals), summed over axes; NaN if not ok.
    iterations : int
        Solver iterations summed over the axes solved: ProxQP's, or the active-set method's
        KKT solves (0 for the closed form).
    axis_status : tuple[str, str, str]
        Status of the x, y and z solves (the joint QP's status three times).
    primal_residual : float
        Largest constraint violation of the problems as posed (with slacks, if soft).
    limit_excess : float
        Largest amount by which a soft limit was widened (m/s, m/s^2 or m; 0 if none).
    detail : str
        Human-readable summary, e.g. ``"z: max_iter_reached (violation 3.2)"``.
    method : str
        ``"closed_form"`` (no inequality active), ``"active_set"`` (every axis whose closed
        form violated a limit was solved by the verified active-set method), ``"qp"`` (at
        least one such axis needed ProxQP); with half-spaces ``"joint_active_set"`` (the
        3-axis problem by the verified active-set method) or ``"joint_qp"`` (ProxQP).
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
    method: str = "qp"


@dataclass(frozen=True, slots=True)
class _SplineStructure:
    """The parts of the smoothing QP that depend only on the knot durations (shared by all axes)."""

    H: np.ndarray  # (n, n) 2 (jerk Gram + rho E^T E)
    E: np.ndarray  # (N, n) rows evaluating x(t_i), i = 1..N
    A: np.ndarray  # (n_eq, n) initial conditions then continuity rows
    rows: dict[int, np.ndarray]  # derivative order -> (N * S, n) sample rows
    rho: float


def _spline_structure(
    durations: np.ndarray, order: int, rho: float, continuity: int, samples_per_segment: int
) -> _SplineStructure:
    dur = np.asarray(durations, dtype=np.float64)
    n_seg = dur.shape[0]
    K = order + 1
    n = n_seg * K
    H = np.zeros((n, n))
    E = np.zeros((n_seg, n))
    for i in range(n_seg):
        sl = slice(i * K, (i + 1) * K)
        e = derivative_rows(order, 0, dur[i])
        E[i, sl] = e
        H[sl, sl] = 2.0 * (jerk_cost_matrix(order, dur[i]) + rho * np.outer(e, e))
    n_eq = 3 + (n_seg - 1) * (continuity + 1)
    A = np.zeros((n_eq, n))
    F = falling_factorials(order)
    A[:3, :K] = F[:3] * (
        np.arange(K)[None, :] == np.arange(3)[:, None]
    )  # d-th derivative at tau = 0
    ds = np.arange(continuity + 1)
    start_rows = F[: continuity + 1] * (np.arange(K)[None, :] == ds[:, None])
    for i in range(1, n_seg):
        r = 3 + (i - 1) * (continuity + 1)
        end_rows = F[: continuity + 1] * np.power(
            dur[i - 1], np.maximum(np.arange(K)[None, :] - ds[:, None], 0)
        )
        A[r : r + continuity + 1, (i - 1) * K : i * K] = end_rows
        A[r : r + continuity + 1, i * K : (i + 1) * K] = -start_rows
    S = samples_per_segment
    taus = dur[:, None] * (np.arange(1, S + 1) / S)[None, :]  # (n_seg, S)
    rows: dict[int, np.ndarray] = {}
    for d in (0, 1, 2):
        R = np.zeros((n_seg * S, n))
        vals = derivative_rows(order, d, taus)  # (n_seg, S, K)
        for i in range(n_seg):
            R[i * S : (i + 1) * S, i * K : (i + 1) * K] = vals[i]
        rows[d] = R
    return _SplineStructure(H=0.5 * (H + H.T), E=E, A=A, rows=rows, rho=float(rho))


@dataclass(frozen=True, slots=True)
class _AxisTemplate:
    """One axis' QP matrices (as in :class:`QpProblem`); g and b come per solve. Slack
    variables (soft limits) follow the ``n_c`` coefficients, kind-major: one per bound kind
    and segment."""

    H: np.ndarray
    A: np.ndarray
    C: np.ndarray
    l: np.ndarray  # noqa: E741 - ProxQP's name
    u: np.ndarray
    n_c: int
    bounds: tuple[float | None, float | None, float | None]  # v_max, a_max, p_min

    @property
    def n(self) -> int:
        return int(self.H.shape[0])


def _axis_template(
    st: _SplineStructure,
    v_max: float | None,
    a_max: float | None,
    p_min: float | None,
    slack_weight: float | None = None,
) -> _AxisTemplate:
    """One axis' QP matrices. With ``slack_weight`` the limits are soft: one slack variable per
    bound kind and segment (appended after the coefficients, kind-major) widens that segment's
    bound, at a cost ``slack_weight * s^2``. (A linear exact penalty with ``s >= 0`` rows made
    ProxQP take 25-60 iterations even when no limit binds; the quadratic one keeps the 2 of the
    hard QP there, at the price of widening a *binding* bound by multiplier / (2 slack_weight).)"""
    n_c = st.H.shape[0]
    n_seg = st.E.shape[0]
    m = st.rows[0].shape[0]
    S = m // n_seg
    kinds = [(d, lim) for d, lim in ((1, v_max), (2, a_max), (0, p_min)) if lim is not None]
    soft = slack_weight is not None and bool(kinds)
    n_s = len(kinds) * n_seg if soft else 0
    n = n_c + n_s
    H = st.H
    A = st.A
    if soft:
        assert slack_weight is not None
        H = np.zeros((n, n))
        H[:n_c, :n_c] = st.H
        H[n_c:, n_c:] = np.eye(n_s) * (2.0 * slack_weight)
        A = np.hstack([st.A, np.zeros((st.A.shape[0], n_s))])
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
    return _AxisTemplate(H=H, A=A, C=C, l=lo_a, u=up_a, n_c=n_c, bounds=(v_max, a_max, p_min))


def _linear_terms(
    st: _SplineStructure, n: int, targets: np.ndarray, initial_state: np.ndarray, n_eq: int
) -> tuple[np.ndarray, np.ndarray]:
    """(g (n,), b (n_eq,)) of one axis: g = -2 rho E^T w on the coefficients (0 on slacks)."""
    g = np.zeros(n)
    g[: st.E.shape[1]] = -2.0 * st.rho * (targets @ st.E)
    b = np.zeros(n_eq)
    b[:3] = initial_state
    return g, b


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
    slack_weight: float | None = None,
) -> QpProblem:
    """Matrices of the smoothing QP for **one axis** (the problem :class:`SplineSmoother` solves).

    Variables are ``c[i * (order+1) + k]``, the coefficient of ``tau**k`` of segment ``i`` in
    local time ``tau = t - times[i]``, then (with ``slack_weight``, soft limits) one slack per
    bound kind and segment. The QP's objective ``1/2 c^T H c + g^T c`` equals the problem's
    cost minus the constant ``rho * sum(targets**2)`` (plus the slack penalty).

    Parameters
    ----------
    times : np.ndarray, shape (N+1,)
        Strictly increasing knot times, s.
    targets : np.ndarray, shape (N,)
        Waypoint coordinate for knots 1..N, m.
    initial_state : np.ndarray, shape (3,)
        Position, velocity and acceleration at times[0] (m, m/s, m/s^2).
    order, rho, continuity, samples_per_segment, slack_weight
        See :class:`SmoothingParams` (``slack_weight`` None: hard limits).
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
        given (with slacks: two one-sided rows per velocity / acceleration sample).
    """
    _check_structure(order, continuity, samples_per_segment)
    t = np.asarray(times, dtype=np.float64)
    w = np.asarray(targets, dtype=np.float64)
    x0 = np.asarray(initial_state, dtype=np.float64)
    if t.ndim != 1 or t.shape[0] < 2 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise InputError(
            f"times must be (N+1,) finite and strictly increasing, got shape {t.shape}"
        )
    n_seg = t.shape[0] - 1
    if w.shape != (n_seg,) or x0.shape != (3,):
        raise InputError(
            f"targets {w.shape} / initial_state {x0.shape}; expected ({n_seg},) / (3,)"
        )
    if not (np.isfinite(rho) and rho > 0):
        raise InputError(f"rho must be positive and finite, got {rho}")
    st = _spline_structure(np.diff(t), order, rho, continuity, samples_per_segment)
    tpl = _axis_template(st, v_max, a_max, p_min, slack_weight)
    g, b = _linear_terms(st, tpl.n, w, x0, tpl.A.shape[0])
    return QpProblem(H=tpl.H, g=g, A=tpl.A, b=b, C=tpl.C, l=tpl.l, u=tpl.u)


def _snap(durations: np.ndarray) -> tuple[int, ...]:
    return tuple(np.rint(durations / DURATION_QUANTUM_S).astype(np.int64).tolist())


class _Grid:
    """Everything that depends only on the knot durations (for one SmoothingParams)."""

    __slots__ = (
        "durations",
        "st",
        "X",
        "check_rows",
        "n_samples",
        "axes",
        "solvers",
        "active",
        "joint",
    )

    def __init__(self, durations: np.ndarray, p: SmoothingParams) -> None:
        self.durations = durations
        st = _spline_structure(durations, p.order, p.rho, p.continuity, p.samples_per_segment)
        self.st = st
        n = st.H.shape[0]
        n_seg = st.E.shape[0]
        m = st.A.shape[0]
        kkt = np.zeros((n + m, n + m))
        kkt[:n, :n] = st.H
        kkt[:n, n:] = st.A.T
        kkt[n:, :n] = st.A
        rhs = np.zeros((n + m, n_seg + 3))
        rhs[:n, :n_seg] = 2.0 * st.rho * st.E.T  # -g for a unit waypoint
        rhs[n : n + 3, n_seg:] = np.eye(3)  # b for a unit start derivative
        self.X = np.ascontiguousarray(np.linalg.solve(kkt, rhs)[:n])  # (n, N + 3)
        self.check_rows = np.vstack(
            [st.rows[1], st.rows[2], st.rows[0]]
        )  # velocity, acceleration, position
        self.n_samples = st.rows[0].shape[0]
        sw = p.slack_weight if p.soft_limits else None
        self.axes = tuple(
            _axis_template(st, p.v_max_m_s, p.a_max_m_s2, p.z_min_m if k == 2 else None, sw)
            for k in range(3)
        )
        self.solvers: list[DenseQpSolver | None] = [None, None, None]
        self.active: list[ActiveSetSolver | None] = [None, None, None]
        self.joint: tuple[np.ndarray, ...] | None = None

    def solver(self, k: int, p: SmoothingParams) -> DenseQpSolver:
        s = self.solvers[k]
        if s is None:
            a = self.axes[k]
            s = DenseQpSolver(a.H, a.A, a.C, a.l, a.u, eps_abs=p.qp_eps_abs, max_iter=p.qp_max_iter)
            self.solvers[k] = s
        return s

    def active_set(self, k: int) -> ActiveSetSolver:
        s = self.active[k]
        if s is None:
            a = self.axes[k]
            s = ActiveSetSolver(
                a.H,
                a.A,
                a.C,
                a.l,
                a.u,
                max_rounds=_ACTIVE_SET_ROUNDS,
                max_dual_steps=_ACTIVE_SET_DUAL_STEPS,
            )
            self.active[k] = s
        return s

    def joint_blocks(self) -> tuple[np.ndarray, ...]:
        """Block-diagonal (H, A, C, l, u) of the three axes and the column offsets (4,)."""
        if self.joint is None:
            offsets = np.cumsum([0] + [a.n for a in self.axes])
            n = int(offsets[-1])

            def block_diag(mats: list[np.ndarray]) -> np.ndarray:
                out = np.zeros((sum(m.shape[0] for m in mats), n))
                r = 0
                for k, mat in enumerate(mats):
                    out[r : r + mat.shape[0], offsets[k] : offsets[k + 1]] = mat
                    r += mat.shape[0]
                return out

            self.joint = (
                block_diag([a.H for a in self.axes]),
                block_diag([a.A for a in self.axes]),
                block_diag([a.C for a in self.axes]),
                np.concatenate([a.l for a in self.axes]),
                np.concatenate([a.u for a in self.axes]),
                offsets,
            )
        return self.joint


class SplineSmoother:
    """The smoothing QP for one :class:`SmoothingParams` (see the module docstring).

    Keeps, per knot-duration grid (up to 8), the closed-form map, the sample rows and the
    per-axis ProxQP solvers, so a replan on the same grid assembles nothing in Python. Not
    thread-safe: one owner (the planner holds one).

    Parameters
    ----------
    params : SmoothingParams
    """

    __slots__ = ("params", "_grids")

    def __init__(self, params: SmoothingParams | None = None) -> None:
        p = SmoothingParams() if params is None else params
        if not isinstance(p, SmoothingParams):
            raise TypeError(f"params must be SmoothingParams, got {type(p).__name__}")
        self.params = p
        self._grids: dict[tuple[int, ...], _Grid] = {}

    def _grid(self, t: np.ndarray) -> _Grid:
        key = _snap(t[1:] - t[:-1])
        grid = self._grids.get(key)
        if grid is None:
            if len(self._grids) >= _CACHE_SIZE:
                self._grids.pop(next(iter(self._grids)))
            grid = _Grid(np.asarray(key, dtype=np.float64) * DURATION_QUANTUM_S, self.params)
            self._grids[key] = grid
        return grid

    def smooth(
        self,
        times: np.ndarray,
        waypoints: np.ndarray,
        p0: np.ndarray,
        v0: np.ndarray,
        a0: np.ndarray,
        *,
        halfspaces: Sequence[HalfSpace] = (),
        warm_start: PolyTrajectory | SmoothResult | None = None,
    ) -> SmoothResult:
        """Solve the smoothing problem (closed form, else QP; see the module docstring).

        Parameters
        ----------
        times : np.ndarray, shape (N+1,)
            Knot times t_0..t_N, s, strictly increasing; t_0 is "now".
        waypoints : np.ndarray, shape (N, 3)
            Viewpoints w_1..w_N for t_1..t_N, ENU m.
        p0, v0, a0 : np.ndarray, shape (3,)
            Vehicle position (m), velocity (m/s), acceleration (m/s^2) at t_0, ENU.
        halfspaces : sequence of HalfSpace
            Hard constraints ``normal . x(t_s) >= offset_m``; each ``t_s`` in ``[t_0, t_N]``.
        warm_start : PolyTrajectory or SmoothResult, optional
            A curve on the same knots (the repair's previous round): its coefficients start
            the joint QP. Other starts are not used: the per-axis QPs start from the closed
            form, which was measured to be as good as the previous plan (see ``darhp bench qp``).

        Returns
        -------
        SmoothResult
            ``ok`` False (with ``status``/``detail``) when a QP is infeasible or does not
            converge; never raises for solver failure. ``InputError`` for bad input.
        """
        t, w, state = _check_problem(times, waypoints, p0, v0, a0)
        return self._solve(t, w, state, tuple(halfspaces), warm_start)

    def smooth_trusted(
        self, times: np.ndarray, waypoints: np.ndarray, state: np.ndarray
    ) -> SmoothResult:
        """``smooth`` without half-spaces for inputs already known to be good (the planner's
        own: kernel-made increasing knot times (N+1,) and finite waypoints (N, 3) float64,
        the initial state (3 derivatives, 3 axes) from a checked vehicle state or plan):
        no re-validation. The waypoints are copied (one kernel signature, the caller keeps
        its array)."""
        w = np.array(waypoints, dtype=np.float64, order="C")
        return self._solve(times, w, state, (), None)

    def _solve(
        self,
        t: np.ndarray,
        w: np.ndarray,
        state: np.ndarray,
        hs: tuple[HalfSpace, ...],
        warm_start: PolyTrajectory | SmoothResult | None,
    ) -> SmoothResult:
        """``smooth`` on validated inputs."""
        p = self.params
        for h in hs:
            if not isinstance(h, HalfSpace):
                raise InputError(f"halfspaces must be HalfSpace instances, got {type(h).__name__}")
            if not t[0] <= h.t_s <= t[-1]:
                raise InputError(
                    f"half-space at t_s={h.t_s} lies outside the knot times [{t[0]}, {t[-1]}]"
                )
        grid = self._grid(t)
        # the closed form of every axis (n, 3), the axes whose samples break a limit, its
        # cost and equality residual: one compiled pass over the grid's cached matrices
        st = grid.st
        free, bad_axes, cost, residual = _sk.closed_form(
            grid.X,
            w,
            state,
            grid.check_rows,
            grid.n_samples,
            st.H,
            st.E,
            st.A,
            float(st.rho),
            math.inf if p.v_max_m_s is None else float(p.v_max_m_s),
            math.inf if p.a_max_m_s2 is None else float(p.a_max_m_s2),
            -math.inf if p.z_min_m is None else float(p.z_min_m),
        )
        bad = bad_axes.tolist()
        traj_free = None
        if hs and not any(bad):
            traj_free = self._trajectory(grid, t, free)
            pos = traj_free.position(np.array([h.t_s for h in hs]))
            if any(float(h.margin_m(q)) < 0.0 for h, q in zip(hs, pos)):
                return self._solve_joint(grid, t, w, state, hs, free, warm_start)
        elif hs:
            return self._solve_joint(grid, t, w, state, hs, free, warm_start)
        if not any(bad):
            traj = traj_free if traj_free is not None else self._trajectory(grid, t, free)
            return SmoothResult(
                status="solved",
                ok=True,
                trajectory=traj,
                cost=float(cost),
                iterations=0,
                axis_status=("solved",) * 3,
                primal_residual=float(residual),
                limit_excess=0.0,
                detail="solved",
                method="closed_form",
            )
        return self._solve_axes(grid, t, w, state, free, bad, float(residual))

    # ------------------------------------------------------------------ internals
    def _trajectory(self, grid: _Grid, t: np.ndarray, coeffs: np.ndarray) -> PolyTrajectory:
        n_seg = t.shape[0] - 1
        c = coeffs.reshape(n_seg, self.params.order + 1, 3)
        if not np.isfinite(c).all():  # never from a solve that reported ok; checked anyway
            return PolyTrajectory(times=t, coefficients=c)  # raises InputError
        return PolyTrajectory._trusted(t, c)  # t was validated by _check_problem

    def _cost(self, grid: _Grid, coeffs: np.ndarray, w: np.ndarray) -> float:
        """Jerk integral + rho * waypoint residuals, from the QP matrices (exact)."""
        st = grid.st  # c^T (Q + rho E^T E) c / 2 - 2 rho w . (E c) + rho w . w, compiled
        return float(_sk.spline_cost(st.H, st.E, np.ascontiguousarray(coeffs), w, float(st.rho)))

    def _solve_axes(
        self,
        grid: _Grid,
        t: np.ndarray,
        w: np.ndarray,
        state: np.ndarray,
        free: np.ndarray,
        bad: list[bool],
        residual: float,
    ) -> SmoothResult:
        """The axes in ``bad`` re-solved as QPs from the closed form ``free`` (n, 3), whose
        equality residual is ``residual``."""
        p = self.params
        coeffs = free.copy()
        statuses = ["solved", "solved", "solved"]
        relaxed: list[str] = []
        failed: list[tuple[str, QpSolution]] = []
        max_excess = 0.0
        iterations = 0
        method = "active_set"
        for k in range(3):
            if not bad[k]:
                continue
            tpl = grid.axes[k]
            g, b = _linear_terms(grid.st, tpl.n, w[:, k], state[:, k], tpl.A.shape[0])
            x0 = np.zeros(tpl.n)
            x0[: tpl.n_c] = free[:, k]
            sol = grid.active_set(k).solve(g, b, x0)
            if sol is None:  # no verified active set: ProxQP as before, from the closed form
                sol = grid.solver(k, p).solve(g, b, x0, checked=False)  # from checked inputs
                method = "qp"
            statuses[k] = sol.status
            iterations += sol.iterations
            residual = max(residual, sol.primal_residual)
            if not sol.ok:
                failed.append((AXES[k], sol))
                continue
            coeffs[:, k] = sol.x[: tpl.n_c]
            notes, excess = _relaxed_notes(k, tpl.bounds, sol.x[tpl.n_c :], t.shape[0] - 1)
            relaxed += notes
            max_excess = max(max_excess, excess)
        if failed:
            detail = "; ".join(
                f"{a}: {s.status} (violation {s.primal_residual:.3g})" for a, s in failed
            )
            return SmoothResult(
                status=failed[0][1].status,
                ok=False,
                trajectory=None,
                cost=float("nan"),
                iterations=iterations,
                axis_status=tuple(statuses),
                primal_residual=residual,
                limit_excess=max_excess,
                detail=detail,
                method=method,
            )
        return SmoothResult(
            status="solved_relaxed" if relaxed else "solved",
            ok=True,
            trajectory=self._trajectory(grid, t, coeffs),
            cost=self._cost(grid, coeffs, w),
            iterations=iterations,
            axis_status=tuple(statuses),
            primal_residual=residual,
            limit_excess=max_excess,
            detail="; ".join(relaxed) if relaxed else "solved",
            method=method,
        )

    def _solve_joint(
        self,
        grid: _Grid,
        t: np.ndarray,
        w: np.ndarray,
        state: np.ndarray,
        hs: tuple[HalfSpace, ...],
        free: np.ndarray,
        warm_start: PolyTrajectory | SmoothResult | None,
    ) -> SmoothResult:
        p = self.params
        H, A, C_lim, l_lim, u_lim, offsets = grid.joint_blocks()
        n = H.shape[0]
        n_seg = t.shape[0] - 1
        K = p.order + 1
        n_c = n_seg * K
        g = np.zeros(n)
        b = np.zeros(A.shape[0])
        r = 0
        for k, tpl in enumerate(grid.axes):
            gk, bk = _linear_terms(grid.st, tpl.n, w[:, k], state[:, k], tpl.A.shape[0])
            g[offsets[k] : offsets[k + 1]] = gk
            b[r : r + bk.shape[0]] = bk
            r += bk.shape[0]
        C_hs = np.zeros((len(hs), n))
        for j, h in enumerate(hs):
            i = min(int(np.searchsorted(t, h.t_s, side="right")) - 1, n_seg - 1)
            row = derivative_rows(p.order, 0, h.t_s - t[i])
            for k in range(3):
                C_hs[j, offsets[k] + i * K : offsets[k] + (i + 1) * K] = h.normal[k] * row
        l_hs = np.array([h.offset_m for h in hs])
        u_hs = np.full(len(hs), np.inf)
        # the exact active set first, from the equality optimum (the closed form, slacks 0),
        # the range-space matrices assembled from the axes' own (no new factorisation)
        x_eq = np.zeros(n)
        for k in range(3):
            x_eq[offsets[k] : offsets[k] + n_c] = free[:, k]
        joint = ActiveSetSolver.joint([grid.active_set(k) for k in range(3)], C_hs, l_hs, u_hs)
        sol = joint.solve(g, b, x_eq)
        if sol is not None:
            return self._joint_result(grid, t, w, hs, sol, offsets, "joint_active_set")
        qp = QpProblem(
            H=H,
            g=g,
            A=A,
            b=b,
            C=np.vstack([C_lim, C_hs]),
            l=np.concatenate([l_lim, l_hs]),
            u=np.concatenate([u_lim, u_hs]),
        )
        start = free
        prev = warm_start.trajectory if isinstance(warm_start, SmoothResult) else warm_start
        if (
            prev is not None
            and prev.coefficients.shape == (n_seg, K, 3)
            and np.array_equal(prev.times, t)
        ):
            start = prev.coefficients.reshape(n_c, 3)
        x0 = np.zeros(n)
        for k in range(3):
            x0[offsets[k] : offsets[k] + n_c] = start[:, k]
        sol = solve_qp(
            qp, x0=x0, eps_abs=p.qp_eps_abs, eps_rel=_JOINT_EPS_REL, max_iter=p.qp_max_iter
        )
        return self._joint_result(grid, t, w, hs, sol, offsets, "joint_qp")

    def _joint_result(
        self,
        grid: _Grid,
        t: np.ndarray,
        w: np.ndarray,
        hs: tuple[HalfSpace, ...],
        sol: QpSolution,
        offsets: np.ndarray,
        method: str,
    ) -> SmoothResult:
        """The ``SmoothResult`` of a joint solve (its slacks read as relaxed limits, the
        half-spaces checked on the curve)."""
        n_seg = t.shape[0] - 1
        n_c = n_seg * (self.params.order + 1)
        coeffs = np.stack([sol.x[offsets[k] : offsets[k] + n_c] for k in range(3)], axis=-1)
        relaxed: list[str] = []
        max_excess = 0.0
        for k, tpl in enumerate(grid.axes):
            notes, excess = _relaxed_notes(
                k, tpl.bounds, sol.x[offsets[k] + n_c : offsets[k + 1]], n_seg
            )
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
                method=method,
            )
        traj = self._trajectory(grid, t, coeffs)
        notes = list(relaxed)
        pos = traj.position(np.array([h.t_s for h in hs]))
        margins = np.array([h.margin_m(q) for h, q in zip(hs, pos)])
        violated = np.flatnonzero(margins < -1e-6)
        if violated.size:
            notes.append(f"{violated.size} half-space(s) violated by up to {-margins.min():.3g} m")
        return SmoothResult(
            status="solved_relaxed" if relaxed else "solved",
            ok=True,
            trajectory=traj,
            cost=self._cost(grid, coeffs, w),
            iterations=sol.iterations,
            axis_status=statuses,
            primal_residual=sol.primal_residual,
            limit_excess=max_excess,
            detail="; ".join(notes) if notes else "solved",
            method=method,
        )


def smooth(
    times: np.ndarray,
    waypoints: np.ndarray,
    p0: np.ndarray,
    v0: np.ndarray,
    a0: np.ndarray,
    params: SmoothingParams | None = None,
    *,
    halfspaces: Sequence[HalfSpace] = (),
    warm_start: PolyTrajectory | SmoothResult | None = None,
) -> SmoothResult:
    """``SplineSmoother(params).smooth(...)`` (no cache kept between calls)."""
    return SplineSmoother(params).smooth(
        times, waypoints, p0, v0, a0, halfspaces=halfspaces, warm_start=warm_start
    )


def _vec3(name: str, v: np.ndarray) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (3,) or not np.isfinite(a).all():
        raise InputError(f"{name} must be a finite (3,) ENU vector, got shape {a.shape}")
    return a


def _check_problem(
    times: np.ndarray, waypoints: np.ndarray, p0: np.ndarray, v0: np.ndarray, a0: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validated times (N+1,), waypoints (N, 3) and initial state (3 derivatives, 3 axes)."""
    t = np.asarray(times, dtype=np.float64)
    if t.ndim != 1 or t.shape[0] < 2:
        raise InputError(f"times has shape {t.shape}; expected (N+1,) with N >= 1")
    if not np.isfinite(t).all() or bool((t[1:] <= t[:-1]).any()):
        raise InputError("times must be finite and strictly increasing")
    n_seg = t.shape[0] - 1
    w = np.array(waypoints, dtype=np.float64, order="C")  # a fresh C copy: one kernel signature
    if w.shape != (n_seg, 3) or not np.isfinite(w).all():
        raise InputError(
            f"waypoints have shape {w.shape} (or NaN); expected ({n_seg}, 3) finite ENU metres"
        )
    try:  # (3 derivs, 3 axes), one conversion and one check for the usual good input
        state = np.array([p0, v0, a0], dtype=np.float64)
    except (TypeError, ValueError):
        state = None
    if state is None or state.shape != (3, 3) or not np.isfinite(state).all():
        state = np.stack([_vec3("p0", p0), _vec3("v0", v0), _vec3("a0", a0)])  # names the bad one
    return t, w, state


def _relaxed_notes(
    axis: int, bounds: tuple[float | None, ...], slack: np.ndarray, n_seg: int
) -> tuple[list[str], float]:
    """Which soft limits of one axis were widened (slacks laid out as in :func:`_axis_template`)."""
    if slack.size == 0 or not float(slack.max()) > _RELAXED_TOL:  # the usual case: none
        return [], 0.0
    rows = slack.reshape(-1, n_seg)
    names = [
        name
        for name, b in zip(("velocity", "acceleration", "altitude floor"), bounds)
        if b is not None
    ]
    notes: list[str] = []
    excess = 0.0
    for name, row in zip(names, rows):
        for i in np.flatnonzero(row > _RELAXED_TOL):
            notes.append(f"{AXES[axis]} {name} limit relaxed by {row[i]:.3g} in segment {i}")
            excess = max(excess, float(row[i]))
    return notes, excess
