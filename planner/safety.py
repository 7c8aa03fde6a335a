"""Trajectory safety against the map: a certified clearance check and a half-space repair.

In: a smoothed :class:`~planner.trajectory.PolyTrajectory` (ENU m, absolute s), a
:data:`NearestFn` (distance to the obstacle set O and its nearest point; the planner passes
``lambda p: nearest_obstacle(field, p, r)`` of :mod:`planner.clearance` with
``r = nearest_radius_m(clearance_m, params)``), the clearance in metres. Out: a
:class:`TrajectoryCheck` (is the *whole curve*, not only its samples, at least
``clearance_m`` from O) and, when it is not, a :class:`RepairResult` from
:func:`repair_trajectory`: the spline re-solved by :class:`planner.smoothing.SplineSmoother`
with hard half-spaces that separate it from the offending obstacle points, re-checked, or
``ok=False`` so the caller falls back.

Certified check
---------------
On each knot segment (clipped to the checked window) the speed is bounded from the
polynomial coefficients: on ``[a, b]`` the curve's Bernstein control points ``P_j`` bound
the hodograph, ``|x'(t)| <= V = n / (b - a) * max_j |P_{j+1} - P_j|`` (convex hull
property; exact for a straight line at constant speed). Samples are spaced so that
``V h <= check_spacing_m`` (``max_samples`` caps the count; the bound then uses the larger
``h``, it stays certified, only coarser). Because ``d`` is 1-Lipschitz, between samples
``t_j`` and ``t_j + h``::

    d(x(t)) >= max(d_j - V (t - t_j), d_{j+1} - V (t_j + h - t)) >= (d_j + d_{j+1} - V h) / 2

so ``ok`` (every interval's bound >= its threshold) implies ``d >= clearance_m`` along the
entire curve. An interval whose two samples meet the threshold but whose bound does not (a
curve running along the margin) is halved, up to ``refine_levels`` times, which halves its
slack each time (``V h / 2`` <= spacing/2 = 5 cm at first, 6 mm after 3 levels). A NearestFn reports ``inf`` beyond its radius; that is read as
``d = clearance_m + nearest_radius_margin_m`` (the radius the caller promises), a lower bound,
so the certificate still holds. Outside the trajectory's time range it holds its end
points (see PolyTrajectory), which are samples.

Start inside the margin
-----------------------
When ``d0 = d(x(t0)) < clearance_m`` (the vehicle was pushed in, or the map changed), the
curve is accepted iff, until the first sample with ``d >= clearance_m`` (``clear_from_t_s``),
the certified bound never drops below ``d0 - escape_tolerance_m`` (it does not get closer
to the map: the tolerance absorbs the bound's ``V h / 2`` slack for motion parallel to a
wall; it is half the default spacing), and from that sample on it is ``>= clearance_m``.
A curve that never gets clear but never gets closer is accepted (``clear_from_t_s`` NaN):
the receding horizon keeps moving it out.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from math import comb

import numpy as np

from . import _stage_kernels as _sk
from .errors import InputError
from .smoothing import HalfSpace, SmoothResult, SplineSmoother
from .trajectory import PolyTrajectory

__all__ = [
    "NearestFn",
    "RepairResult",
    "SafetyParams",
    "TrajectoryCheck",
    "check_trajectory",
    "nearest_radius_m",
    "repair_trajectory",
    "speed_bound",
]

#: pts (M, 3) ENU m -> (d (M,) m, nearest (M, 3) ENU m): exact distance to the obstacle set
#: and its nearest point where d < radius (radius >= clearance + nearest_radius_margin_m),
#: d = inf and the row NaN beyond.
NearestFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]

# comparisons against a threshold allow 1 nm of floating-point rounding
_EPS_M = 1e-9


@dataclass(frozen=True, slots=True)
class SafetyParams:
    """Trajectory check and repair settings (TOML table ``[planner.safety]``).

    Attributes
    ----------
    check_spacing_m : float
        Largest path length between two check samples (a bound: speed bound x time step).
        The certified bound between samples is at most half of it below the samples.
    max_samples : int
        Cap on the number of initial check samples over the window (a wild spline with a
        huge speed bound would need more; the check then uses longer steps and stays
        certified).
    refine_levels : int
        Where both samples of an interval meet the threshold but the bound between them
        does not (a curve running close to a wall), the interval is halved, up to this many
        times; each level halves the slack, 3 levels leave spacing/16 (6 mm).
    max_repairs : int
        Re-solves with added half-spaces before giving up (ok=False, the caller falls back).
    repair_margin_m : float
        Extra distance beyond the threshold that each half-space asks for, so that the
        re-solved curve clears by more than the check's between-sample slack.
    tight_margin_m : float
        The margin of a second try in the same round when the planes at ``repair_margin_m``
        are out of reach or need more than the limit budget (a vehicle braking hard towards
        a wall: the last centimetres of margin decide). Not used if >= repair_margin_m.
    halfspaces_per_run : int
        Half-spaces spread over each contiguous run of violating samples per repair, plus
        one at the run's closest sample.
    nearest_radius_margin_m : float
        The NearestFn must be exact for d < clearance_m + this (see :func:`nearest_radius_m`);
        ``inf`` is read as that distance. Must exceed ``check_spacing_m / 2``.
    escape_tolerance_m : float
        With a start inside the margin, how far below d(p0) the certified bound may dip
        before the curve is clear (see module docstring).
    max_limit_excess : float
        A repair may widen the soft v/a/z limits (m/s, m/s^2 or m, as
        ``SmoothResult.limit_excess``) by at most this beyond the first solve's excess;
        a dodge that needs more is not flyable and counts as failed.
    """

    check_spacing_m: float = 0.1
    max_samples: int = 2000
    refine_levels: int = 3
    max_repairs: int = 4
    repair_margin_m: float = 0.15
    tight_margin_m: float = 0.03
    halfspaces_per_run: int = 3
    nearest_radius_margin_m: float = 1.0
    escape_tolerance_m: float = 0.05
    max_limit_excess: float = 0.5

    def __post_init__(self) -> None:
        for name in ("check_spacing_m", "nearest_radius_margin_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise InputError(f"{name} must be positive and finite, got {v}")
        for name in ("repair_margin_m", "tight_margin_m", "escape_tolerance_m", "max_limit_excess"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise InputError(f"{name} must be >= 0 and finite, got {v}")
        if self.nearest_radius_margin_m <= self.check_spacing_m / 2:
            raise InputError("nearest_radius_margin_m must exceed check_spacing_m / 2")
        if (
            self.max_samples < 2
            or self.max_repairs < 0
            or self.halfspaces_per_run < 1
            or self.refine_levels < 0
        ):
            raise InputError(
                "need max_samples >= 2, max_repairs >= 0, halfspaces_per_run >= 1, refine_levels >= 0"
            )


def nearest_radius_m(clearance_m: float, params: SafetyParams) -> float:
    """Query radius a :data:`NearestFn` must be exact within for these settings, m."""
    return float(clearance_m + params.nearest_radius_margin_m)


@dataclass(frozen=True, slots=True)
class TrajectoryCheck:
    """Result of :func:`check_trajectory`.

    Attributes
    ----------
    ok : bool
        The certified bound meets the threshold everywhere on ``[t0_s, t1_s]``.
    min_distance_m : float
        Smallest sampled distance (inf if every sample is beyond the NearestFn radius; NaN
        when nothing was checked).
    t_min_s : float
        Time of that sample, s.
    n_samples : int
        Samples evaluated.
    n_violations : int
        Sample intervals whose certified bound is below their threshold.
    first_violation_t_s : float
        Time of the closer end of the first violating interval (NaN if none).
    start_distance_m : float
        d at t0_s (inf beyond the NearestFn radius).
    lower_bound_m : float
        Certified lower bound of d over the whole window (radius-capped, see module docs).
    clear_from_t_s : float
        First sample time with d >= clearance_m (t0_s for a clear start, NaN if never).
    detail : str
        Human-readable summary.
    t_samples_s, d_samples_m : np.ndarray, shape (n_samples,)
        The samples and their distances (inf beyond the radius), read-only.
    """

    ok: bool
    min_distance_m: float
    t_min_s: float
    n_samples: int
    n_violations: int
    first_violation_t_s: float
    start_distance_m: float
    lower_bound_m: float = float("nan")
    clear_from_t_s: float = float("nan")
    detail: str = ""
    t_samples_s: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False, compare=False)
    d_samples_m: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False, compare=False)


@dataclass(frozen=True, slots=True)
class RepairResult:
    """Result of :func:`repair_trajectory`.

    Attributes
    ----------
    ok : bool
        ``result`` is certified clear (its ``check.ok``) and within the limit-excess budget.
    result : SmoothResult or None
        The trajectory to fly (``first`` itself when it was clear); None unless ok, so an
        unsafe curve is never handed on.
    check : TrajectoryCheck
        Check of the last trajectory examined (of ``result`` when ok).
    iterations : int
        QP re-solves performed (0 when ``first`` was clear; a tight-margin retry counts).
    n_halfspaces : int
        Half-spaces in the last re-solve.
    detail : str
        What happened, e.g. ``"repaired with 4 half-space(s) in 2 re-solve(s)"``.
    """

    ok: bool
    result: SmoothResult | None
    check: TrajectoryCheck
    iterations: int
    n_halfspaces: int
    detail: str


@functools.lru_cache(maxsize=16)
def _bernstein_matrix(n: int) -> np.ndarray:
    """M (n+1, n+1) with Bernstein control points P = M @ power coefficients on [0, 1]
    (read-only; built once per degree)."""
    M = np.zeros((n + 1, n + 1))
    for j in range(n + 1):
        for k in range(j + 1):
            M[j, k] = comb(j, k) / comb(n, k)
    M.setflags(write=False)
    return M


def _reparametrise(c: np.ndarray, a: float, L: float) -> np.ndarray:
    """Coefficients (K, 3) in u in [0, 1] of sum_k c_k tau^k with tau = a + L u."""
    K = c.shape[0]
    out = np.zeros_like(c)
    col = np.empty(K)
    for k in range(K):  # (a + L u)^k = sum_j C(k, j) a^(k-j) L^j u^j, added for j <= k at once
        for j in range(k + 1):
            col[j] = comb(k, j) * a ** (k - j) * L**j
        out[: k + 1] += col[: k + 1, None] * c[k][None, :]
    return out


def speed_bound(traj: PolyTrajectory, segment: int, tau0: float, tau1: float) -> float:
    """Certified upper bound of |x'(t)| (m/s) on local times [tau0, tau1] of one segment.

    Bernstein control points of the curve on the sub-interval; the hodograph's control
    points are their scaled differences, and |x'| is at most the largest of their norms.
    """
    L = float(tau1 - tau0)
    if not L > 0:
        return 0.0
    c = traj.coefficients[segment]
    n = c.shape[0] - 1
    if n == 0:
        return 0.0
    P = _bernstein_matrix(n) @ _reparametrise(c, float(tau0), L)  # (n+1, 3)
    return float(n / L * np.max(np.linalg.norm(np.diff(P, axis=0), axis=1)))


@dataclass(frozen=True, slots=True)
class _Samples:
    t: np.ndarray  # (S,)
    x: np.ndarray  # (S, 3) curve points
    d: np.ndarray  # (S,) radius-capped distances (lower bounds)
    nearest: np.ndarray  # (S, 3) nearest obstacle points (NaN beyond the radius)
    lb: np.ndarray  # (S-1,) certified interval bounds
    thr_sample: np.ndarray  # (S,) thresholds
    thr_interval: np.ndarray  # (S-1,)
    d0: float


def _query(nearest: NearestFn, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``nearest`` at the check's own samples ``x`` (finite (M, 3) float64, made here from a
    checked trajectory): through its ``query_trusted`` when it has one (it then vouches for
    fresh float64 arrays of these shapes with distances >= 0, as
    ``planner.clearance.FieldNearest`` does), else called and its answer checked."""
    trusted = getattr(nearest, "query_trusted", None)
    if trusted is not None:
        d_trusted, near_trusted = trusted(x)
        return d_trusted, near_trusted
    d_raw, near = nearest(x)
    d_raw = np.array(d_raw, dtype=np.float64)
    near = np.array(near, dtype=np.float64)
    if d_raw.shape != x.shape[:1] or near.shape != x.shape:
        raise InputError(
            f"NearestFn returned shapes {d_raw.shape}, {near.shape}; expected {x.shape[:1]}, {x.shape}"
        )
    if not (d_raw >= 0).all():  # NaN compares False too
        raise InputError("NearestFn returned NaN or negative distances")
    return d_raw, near


def _evaluate(
    traj: PolyTrajectory,
    t0: float,
    t1: float,
    nearest: NearestFn,
    clearance_m: float,
    params: SafetyParams,
) -> tuple[TrajectoryCheck, _Samples]:
    if not (math.isfinite(t0) and math.isfinite(t1) and t1 > t0):
        raise InputError(f"check window [{t0}, {t1}] must be finite with t1 > t0")
    if not (math.isfinite(clearance_m) and clearance_m > 0):
        raise InputError(f"clearance_m must be positive and finite, got {clearance_m}")
    knots, coeffs = traj.times, traj.coefficients
    t, v, x = _sk.sample_curve(
        knots,
        coeffs,
        _bernstein_matrix(coeffs.shape[1] - 1),
        float(t0),
        float(t1),
        float(params.check_spacing_m),
        int(params.max_samples),
    )
    d_raw, near = _query(nearest, x)
    cap = nearest_radius_m(clearance_m, params)
    for level in range(params.refine_levels + 1):
        d, lb, thr_s, thr_i, bad_mask, split_mask, lower, stats = _sk.interval_bounds(
            knots,
            coeffs,
            t,
            v,
            d_raw,
            cap,
            float(clearance_m),
            float(params.escape_tolerance_m),
            _EPS_M,
        )
        first_clear, n_bad, j_bad, n_split, k = stats
        # refine: halve the intervals whose samples are fine but whose bound is not
        if level == params.refine_levels or n_split == 0:
            break
        split = np.flatnonzero(split_mask)
        t_mid = 0.5 * (t[split] + t[split + 1])
        x_mid = _sk.poly_positions(knots, coeffs, t_mid)
        d_mid, near_mid = _query(nearest, x_mid)
        order = np.argsort(np.concatenate([t, t_mid]), kind="stable")
        t = np.concatenate([t, t_mid])[order]
        x = np.concatenate([x, x_mid])[order]
        d_raw = np.concatenate([d_raw, d_mid])[order]
        near = np.concatenate([near, near_mid])[order]
        v = np.insert(v, split + 1, v[split])  # both halves keep their parent's speed bound
    d0 = float(d[0])
    clear_from = float(t[first_clear]) if first_clear >= 0 else float("nan")
    first_bad = float("nan")
    if n_bad:
        first_bad = float(t[j_bad] if d[j_bad] <= d[j_bad + 1] else t[j_bad + 1])
    ok = n_bad == 0
    if ok:
        detail = f"clear: certified d >= {lower:.3g} m over {t.shape[0]} samples"
    else:
        detail = (
            f"{n_bad} interval(s) below the threshold, first near t={first_bad:.3f} s, "
            f"sampled min d {float(d_raw[k]):.3g} m at t={float(t[k]):.3f} s"
        )
    t.setflags(write=False)
    d_raw.setflags(write=False)
    chk = TrajectoryCheck(
        ok=ok,
        min_distance_m=float(d_raw[k]),
        t_min_s=float(t[k]),
        n_samples=int(t.shape[0]),
        n_violations=int(n_bad),
        first_violation_t_s=first_bad,
        start_distance_m=float(d_raw[0]),
        lower_bound_m=float(lower),
        clear_from_t_s=clear_from,
        detail=detail,
        t_samples_s=t,
        d_samples_m=d_raw,
    )
    return chk, _Samples(
        t=t, x=x, d=d, nearest=near, lb=lb, thr_sample=thr_s, thr_interval=thr_i, d0=d0
    )


def check_trajectory(
    traj: PolyTrajectory,
    t0_s: float,
    t1_s: float,
    nearest: NearestFn,
    clearance_m: float,
    params: SafetyParams,
) -> TrajectoryCheck:
    """Certified clearance check of ``traj`` on ``[t0_s, t1_s]`` (see module docstring).

    Parameters
    ----------
    traj : PolyTrajectory
        Curve to check, ENU m.
    t0_s, t1_s : float
        Window, s (t1_s > t0_s); outside the curve's range its held end points are used.
    nearest : NearestFn
        Distance and nearest obstacle point, exact within :func:`nearest_radius_m`.
    clearance_m : float
        Required distance to the obstacle set, m (> 0).
    params : SafetyParams

    Returns
    -------
    TrajectoryCheck
        ``ok`` implies ``d(x(t)) >= clearance_m`` for every t in the window (or, for a start
        inside the margin, the escape rule of the module docstring). InputError for bad
        input (including a NearestFn returning NaN distances or wrong shapes).
    """
    return _evaluate(traj, float(t0_s), float(t1_s), nearest, clearance_m, params)[0]


def _interp_polyline(times: np.ndarray, ref: np.ndarray, t: float) -> np.ndarray:
    return np.array([np.interp(t, times, ref[:, k]) for k in range(3)])


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Contiguous True runs of a 1-D mask as (first, last) index pairs."""
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(idx) > 1)
    starts = np.concatenate([[idx[0]], idx[breaks + 1]])
    ends = np.concatenate([idx[breaks], [idx[-1]]])
    return list(zip(starts.tolist(), ends.tolist()))


def _new_halfspaces(
    s: _Samples,
    times: np.ndarray,
    reference: np.ndarray,
    params: SafetyParams,
    margin_m: float,
) -> list[HalfSpace]:
    """Separating half-spaces at the offending samples of one check.

    For each run of violating sample intervals, its closest sample and ``halfspaces_per_run``
    samples spread over the run (fewer when they coincide) get a plane with normal from the sample's nearest obstacle point o
    towards the reference polyline at that time (the clearance-checked path: the safe side,
    even when the curve has crossed a thin wall), at distance ``threshold + margin_m`` from o, reduced to the reference's own distance from o when that is smaller (so the
    reference point itself always satisfies the plane) but never below the threshold.
    """
    bad_int = (s.lb < s.thr_interval - _EPS_M) | (s.d[1:] < s.thr_sample[1:] - _EPS_M)
    out: list[HalfSpace] = []
    for a, b in _runs(bad_int):
        cand = np.arange(max(a, 1), b + 2)  # samples touching the run, never t0 (fixed there)
        cand = cand[cand < s.t.shape[0]]
        cand = cand[np.all(np.isfinite(s.nearest[cand]), axis=1)]
        if cand.size == 0:
            continue
        closest = int(cand[np.argmin(s.d[cand])])
        picks = {closest}
        if params.halfspaces_per_run > 1:
            spread = np.linspace(0, cand.size - 1, params.halfspaces_per_run).round().astype(int)
            picks.update(int(cand[i]) for i in spread)
        for j in sorted(picks):
            o = s.nearest[j]
            r = _interp_polyline(times, reference, float(s.t[j]))
            ro = r - o
            xo = s.x[j] - o
            u = ro if np.linalg.norm(ro) >= 1e-9 else xo
            norm = float(np.linalg.norm(u))
            if norm < 1e-9:
                continue
            n = u / norm
            thr = float(s.thr_sample[j])
            want = thr + margin_m
            ref_margin = float(n @ ro)
            if ref_margin >= thr:
                want = min(want, ref_margin)
            out.append(HalfSpace(t_s=float(s.t[j]), normal=n, offset_m=float(n @ o) + want))
    return out


def _unreachable(
    planes: list[HalfSpace],
    t0: float,
    p0: np.ndarray,
    v0: np.ndarray,
    a_max_m_s2: float | None,
    excess_budget: float,
) -> str:
    """Why a plane cannot be met within the acceleration limit plus the excess budget ("" if
    all can). With |a_k| <= A_k = a_max + budget on each axis, n . x(t) is at most
    n . (p0 + v0 tau) + tau^2 / 2 * sum_k |n_k| A_k (tau = t - t0), whatever the profile
    (a0 and the speed limit only shrink the reachable set). A plane beyond that asks for a
    dodge the vehicle cannot fly: it is refused without a QP solve, which for such planes
    runs to max_iter (many times a normal solve) or relaxes the limits far beyond the budget."""
    if a_max_m_s2 is None:
        return ""
    A = float(a_max_m_s2) + excess_budget
    p = np.asarray(p0, dtype=np.float64)
    v = np.asarray(v0, dtype=np.float64)
    for h in planes:
        tau = h.t_s - t0
        reach = float(h.normal @ (p + v * tau)) + 0.5 * tau**2 * A * float(np.abs(h.normal).sum())
        if reach < h.offset_m:
            return (
                f"unreachable: a half-space at t0 + {tau:.3f} s needs {h.offset_m - reach:.3g} m more than "
                f"|a| <= {A:.3g} m/s^2 per axis can reach (moving towards the map too fast to turn away)"
            )
    return ""


def repair_trajectory(
    times: np.ndarray,
    waypoints: np.ndarray,
    reference_enu_m: np.ndarray,
    p0: np.ndarray,
    v0: np.ndarray,
    a0: np.ndarray,
    smoother: SplineSmoother,
    params: SafetyParams,
    nearest: NearestFn,
    clearance_m: float,
    first: SmoothResult,
) -> RepairResult:
    """Return ``first`` if it is certified clear, else repair it with half-spaces or give up.

    Each round takes the violating runs of the last check, adds separating half-spaces at
    some of their samples (see :func:`_new_halfspaces`; all earlier ones are kept), re-solves
    with ``smoother.smooth(..., halfspaces=...)`` (warm-started from the last curve) and
    re-checks on ``[times[0], times[-1]]``; at most ``params.max_repairs`` QP solves in all.
    A round's planes are first placed at ``repair_margin_m``; if they are out of reach (see
    :func:`_unreachable`: refused without a solve) or the solve fails or needs more than the
    limit budget, the round is tried once more at ``tight_margin_m`` before giving up.

    Where it is weak: the C4 quintic's acceleration starts at a0 and ramps (min-jerk), so a
    vehicle braking towards a wall needs a peak 1.5-2x above a constant-deceleration stop,
    and such dodges are refused by the limit budget; a start inside the margin with velocity
    towards the obstacle cannot meet the escape rule and is refused.

    Parameters
    ----------
    times : np.ndarray, shape (N+1,)
        Knot times, s.
    waypoints : np.ndarray, shape (N, 3)
        Viewpoints for t_1..t_N, ENU m.
    reference_enu_m : np.ndarray, shape (N+1, 3)
        Root (the start) then the viewpoints: the polyline the DAG checked clear, whose
        point at a sample's time sets the safe side of that sample's half-space.
    p0, v0, a0 : np.ndarray, shape (3,)
        Start state, ENU.
    smoother : SplineSmoother
        The smoother ``first`` was solved with (its settings and cached matrices).
    params : SafetyParams
    nearest : NearestFn
    clearance_m : float
    first : SmoothResult
        The solve without half-spaces (``smoother.smooth(...)``).

    Returns
    -------
    RepairResult
        ``ok=False`` (``result`` None) when ``first`` failed, a re-solve fails (conflicting
        planes), the dodge needs more than ``max_limit_excess`` of limit relaxation, or the
        curve is still not clear after ``max_repairs`` rounds. Never raises for any of these;
        InputError only for malformed input.
    """
    t = np.asarray(times, dtype=np.float64)
    ref = np.asarray(reference_enu_m, dtype=np.float64)
    if t.ndim != 1 or t.shape[0] < 2:
        raise InputError(f"times has shape {t.shape}; expected (N+1,) with N >= 1")
    if ref.shape != (t.shape[0], 3) or not np.all(np.isfinite(ref)):
        raise InputError(
            f"reference_enu_m has shape {ref.shape}; expected ({t.shape[0]}, 3) finite"
        )
    t0, t1 = float(t[0]), float(t[-1])
    if not first.ok or first.trajectory is None:
        chk = TrajectoryCheck(
            ok=False,
            min_distance_m=float("nan"),
            t_min_s=float("nan"),
            n_samples=0,
            n_violations=0,
            first_violation_t_s=float("nan"),
            start_distance_m=float("nan"),
            detail="not checked: no trajectory",
        )
        return RepairResult(
            False, None, chk, 0, 0, f"first solve failed ({first.status}): nothing to repair"
        )
    chk, samples = _evaluate(first.trajectory, t0, t1, nearest, clearance_m, params)
    if chk.ok:
        return RepairResult(True, first, chk, 0, 0, "clear without repair")
    excess_budget = first.limit_excess + params.max_limit_excess
    margins = [params.repair_margin_m]
    if params.tight_margin_m < params.repair_margin_m:
        margins.append(params.tight_margin_m)
    planes: list[HalfSpace] = []
    current = first
    it = 0
    while it < params.max_repairs:
        failure = ""
        for margin in margins:  # the tight margin only when the first one fails
            new = _new_halfspaces(samples, t, ref, params, margin)
            if not new:
                return RepairResult(
                    False, None, chk, it, len(planes), f"no half-space to add ({chk.detail})"
                )
            failure = _unreachable(new, t0, p0, v0, smoother.params.a_max_m_s2, excess_budget)
            if failure:
                continue
            it += 1
            n_planes = len(planes) + len(new)
            res = smoother.smooth(
                t, waypoints, p0, v0, a0, halfspaces=planes + new, warm_start=current
            )
            if not res.ok or res.trajectory is None:
                failure = f"re-solve {it} with {n_planes} half-space(s) failed: {res.detail}"
            elif res.limit_excess > excess_budget:
                failure = f"re-solve {it} needs limit excess {res.limit_excess:.3g} > {excess_budget:.3g}: {res.detail}"
            else:
                break
            if it >= params.max_repairs:
                break
        if failure:
            return RepairResult(False, None, chk, it, len(planes) + len(new), failure)
        planes += new
        assert res.trajectory is not None  # ok, within budget (the loop broke without failure)
        chk, samples = _evaluate(res.trajectory, t0, t1, nearest, clearance_m, params)
        current = res
        if chk.ok:
            return RepairResult(
                True,
                res,
                chk,
                it,
                len(planes),
                f"repaired with {len(planes)} half-space(s) in {it} re-solve(s)",
            )
    return RepairResult(
        False,
        None,
        chk,
        it,
        len(planes),
        f"still unsafe after {it} re-solve(s) with {len(planes)} half-space(s): {chk.detail}",
    )
