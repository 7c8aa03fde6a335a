"""planner.safety and planner.smoothing's half-spaces: against brute-force distances and an
independent KKT solve.

Obstacles in these tests are a point set plus solid axis-aligned boxes; the brute-force
distance is exact for both (all points; a box's nearest point is the query clamped to it).
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from numpy.polynomial import legendre
from numpy.polynomial import polynomial as P

from darhp.planner.errors import InputError
from darhp.planner.safety import (
    SafetyParams,
    TrajectoryCheck,
    check_trajectory,
    nearest_radius_m,
    repair_trajectory,
    speed_bound,
)
from darhp.planner.smoothing import HalfSpace, SmoothingParams, SmoothResult, SplineSmoother, smooth
from darhp.planner.trajectory import PolyTrajectory
from darhp.util.config import from_mapping

TIMES = np.array([10.0, 11.0, 12.0, 13.0, 14.0])
WAYPOINTS = np.array([[2.0, 1.0, 3.0], [4.0, 3.0, 3.5], [6.0, 3.0, 3.0], [8.0, 2.0, 2.5]])
P0, V0, A0 = np.array([0.0, 0.0, 3.0]), np.array([1.0, -0.5, 0.2]), np.array([0.3, 0.1, -0.2])
CLEAR = 1.0
SP = SafetyParams()
SM = SmoothingParams()
SMOOTHER = SplineSmoother(SM)
# x >= -1 km at t = 12 s: never binds, but makes the solve the joint (3-axis) QP
FAR = (HalfSpace(12.0, np.array([1.0, 0.0, 0.0]), -1e3),)


class Obstacles:
    """Exact nearest point of (points ∪ solid boxes), brute force over everything."""

    def __init__(self, points=None, boxes=()):
        self.points = (
            np.zeros((0, 3))
            if points is None
            else np.asarray(points, dtype=np.float64).reshape(-1, 3)
        )
        self.boxes = [(np.asarray(lo, float), np.asarray(hi, float)) for lo, hi in boxes]

    def exact(self, q):
        q = np.atleast_2d(np.asarray(q, dtype=np.float64))
        best_d = np.full(q.shape[0], np.inf)
        best_p = np.full(q.shape, np.nan)
        for s in range(0, q.shape[0], 1000):  # chunks keep the (M, P) matrix small
            qs = q[s : s + 1000]
            cands_d, cands_p = [], []
            if self.points.shape[0]:
                d2 = ((qs[:, None, :] - self.points[None, :, :]) ** 2).sum(-1)
                j = d2.argmin(1)
                cands_d.append(np.sqrt(d2[np.arange(qs.shape[0]), j]))
                cands_p.append(self.points[j])
            for lo, hi in self.boxes:
                c = np.clip(qs, lo, hi)
                cands_d.append(np.linalg.norm(qs - c, axis=1))
                cands_p.append(c)
            if not cands_d:
                continue
            D = np.stack(cands_d)
            k = D.argmin(0)
            best_d[s : s + 1000] = D[k, np.arange(qs.shape[0])]
            best_p[s : s + 1000] = np.stack(cands_p)[k, np.arange(qs.shape[0])]
        return best_d, best_p

    def nearest_fn(self, radius):
        """The NearestFn contract: exact below ``radius``, inf / NaN beyond."""

        def f(q):
            d, p = self.exact(q)
            far = d >= radius
            d = d.copy()
            p = p.copy()
            d[far] = np.inf
            p[far] = np.nan
            return d, p

        return f


def dense_min(traj, t0, t1, obstacles, step=1e-3):
    t = np.arange(t0, t1 + step / 2, step)
    d, _ = obstacles.exact(traj.position(t))
    return t, d


# ============================================================ half-spaces (the joint QP)


def test_joint_without_halfspaces_equals_per_axis_solve():
    for v0, sm in (
        (V0, SM),
        (np.array([8.0, 0.0, 0.0]), SM),
        (V0, SmoothingParams(soft_limits=False)),
    ):
        a = smooth(TIMES, WAYPOINTS, P0, v0, A0, sm)
        b = smooth(TIMES, WAYPOINTS, P0, v0, A0, sm, halfspaces=FAR)
        assert a.ok and b.ok and a.status == b.status
        assert a.method in ("active_set", "qp") and b.method in (
            "joint_active_set",
            "joint_qp",
        )  # a limit binds on some axis: both QPs ran
        # both solved to eps_abs 1e-7 on a problem with condition ~1e8: agree to ~1e-6
        np.testing.assert_allclose(b.trajectory.coefficients, a.trajectory.coefficients, atol=1e-5)
        assert b.cost == pytest.approx(a.cost, rel=1e-6)
        assert b.limit_excess == pytest.approx(a.limit_excess, abs=1e-4)
    assert (
        smooth(TIMES, WAYPOINTS, P0, np.array([8.0, 0, 0]), A0, SM, halfspaces=FAR).status
        == "solved_relaxed"
    )


def _seg(c, d, tau):
    return P.polyval(tau, P.polyder(c, d)) if d else P.polyval(tau, c)


def independent_joint_kkt(times, w, state, rho, halfspaces, continuity=4, order=5):
    """Built without planner code: Gauss-Legendre jerk Gram, numpy.polynomial rows; the
    inequality QP by enumerating active sets of the half-spaces (numpy KKT per set), keeping
    the one that is primal feasible with non-negative multipliers (the unique optimum)."""
    n_seg, K = len(times) - 1, order + 1
    n1 = n_seg * K
    n = 3 * n1
    H = np.zeros((n, n))
    g = np.zeros(n)
    nodes, wts = legendre.leggauss(8)
    rows, rhs = [], []
    for k in range(3):
        o = k * n1
        for i in range(n_seg):
            T = times[i + 1] - times[i]
            tau = (nodes + 1) * T / 2
            B = np.stack([_seg(np.eye(K)[j], 3, tau) for j in range(K)])
            e = np.array([T**j for j in range(K)])
            sl = slice(o + i * K, o + (i + 1) * K)
            H[sl, sl] += (B * wts * T / 2) @ B.T + rho * np.outer(e, e)
            g[sl] += -rho * w[i, k] * e
        for d in range(3):
            r = np.zeros(n)
            r[o : o + K] = [_seg(np.eye(K)[j], d, 0.0) for j in range(K)]
            rows.append(r)
            rhs.append(state[d, k])
        for i in range(1, n_seg):
            T = times[i] - times[i - 1]
            for d in range(continuity + 1):
                r = np.zeros(n)
                r[o + (i - 1) * K : o + i * K] = [_seg(np.eye(K)[j], d, T) for j in range(K)]
                r[o + i * K : o + (i + 1) * K] = [-_seg(np.eye(K)[j], d, 0.0) for j in range(K)]
                rows.append(r)
                rhs.append(0.0)
    C = np.zeros((len(halfspaces), n))
    for j, h in enumerate(halfspaces):
        i = min(int(np.searchsorted(times, h.t_s, side="right")) - 1, n_seg - 1)
        e = np.array([(h.t_s - times[i]) ** q for q in range(K)])
        for k in range(3):
            C[j, k * n1 + i * K : k * n1 + (i + 1) * K] = h.normal[k] * e
    lo = np.array([h.offset_m for h in halfspaces])
    A, b = np.array(rows), np.array(rhs)
    found = []
    for r in range(len(halfspaces) + 1):
        for act in itertools.combinations(range(len(halfspaces)), r):
            M = np.vstack([A, C[list(act)]]) if act else A
            m = M.shape[0]
            kkt = np.block([[2 * H, M.T], [M, np.zeros((m, m))]])
            sol = np.linalg.solve(kkt, np.concatenate([-2 * g, b, lo[list(act)]]))
            x, lam = sol[:n], sol[n:]
            mult = -lam[A.shape[0] :]  # multipliers of the active ">=" rows
            if np.all(C @ x >= lo - 1e-7) and np.all(mult >= -1e-6):
                found.append((x, act))
    assert len(found) == 1, f"expected one KKT point, found {len(found)}"
    x, act = found[0]
    cost = x @ H @ x + 2 * g @ x + rho * np.sum(w**2)
    return (
        np.stack([x[k * n1 : (k + 1) * n1].reshape(n_seg, K) for k in range(3)], axis=-1),
        float(cost),
        act,
    )


def test_joint_with_halfspaces_matches_independent_kkt_and_holds():
    sm = SmoothingParams(
        v_max_m_s=None, a_max_m_s2=None, z_min_m=None, qp_eps_abs=1e-10, qp_max_iter=1000
    )
    free = smooth(TIMES, WAYPOINTS, P0, V0, A0, sm)
    # three planes that cut the free curve, one that does not bind, axes mixed by the normals
    hs = []
    for t_s, n, push in (
        (11.5, [0.0, 1.0, 0.0], 0.4),
        (12.6, [1.0, -1.0, 0.5], 0.3),
        (13.3, [0, 0, 1.0], 0.2),
        (10.5, [1.0, 0, 0], -5.0),
    ):
        n = np.asarray(n) / np.linalg.norm(n)
        hs.append(HalfSpace(t_s, n, float(n @ free.trajectory.position(t_s)) + push))
    res = smooth(TIMES, WAYPOINTS, P0, V0, A0, sm, halfspaces=hs, warm_start=free)
    assert res.ok and res.status == "solved", res.detail
    state = np.stack([P0, V0, A0])
    coeffs, cost, active = independent_joint_kkt(TIMES, WAYPOINTS, state, sm.rho, hs)
    assert 3 not in active and len(active) >= 2  # the far plane is inactive; the others bind
    # 1e-5 absolute: coefficients up to tau^5 and a KKT matrix of condition ~1e9
    np.testing.assert_allclose(res.trajectory.coefficients, coeffs, atol=1e-5, rtol=1e-6)
    assert res.cost == pytest.approx(cost, rel=1e-7)
    assert res.cost > free.cost
    for h in hs:
        assert h.margin_m(res.trajectory.position(h.t_s)) >= -1e-7


def test_joint_with_default_soft_limits_meets_every_halfspace():
    free = smooth(TIMES, WAYPOINTS, P0, V0, A0, SM)
    hs = [
        HalfSpace(t, np.array([0.0, -1.0, 0.0]), -float(free.trajectory.position(t)[1]) + 0.3)
        for t in (11.2, 11.6, 12.0, 12.4)
    ]
    res = smooth(TIMES, WAYPOINTS, P0, V0, A0, SM, halfspaces=hs)
    assert res.ok
    for h in hs:
        assert h.margin_m(res.trajectory.position(h.t_s)) >= -1e-6
    # same answer as a warm-started solve
    res2 = smooth(TIMES, WAYPOINTS, P0, V0, A0, SM, halfspaces=hs, warm_start=free)
    np.testing.assert_allclose(res2.trajectory.coefficients, res.trajectory.coefficients, atol=1e-4)


def test_conflicting_halfspaces_report_failure_without_raising():
    n = np.array([1.0, 0.0, 0.0])
    hs = [HalfSpace(12.0, n, 5.0), HalfSpace(12.0, -n, -4.0)]  # x >= 5 and x <= 4 at once
    res = smooth(TIMES, WAYPOINTS, P0, V0, A0, SM, halfspaces=hs)
    assert not res.ok and res.trajectory is None and np.isnan(res.cost)
    assert res.status in ("primal_infeasible", "max_iter_reached", "solved_closest_primal_feasible")
    at_start = smooth(TIMES, WAYPOINTS, P0, V0, A0, SM, halfspaces=[HalfSpace(10.0, n, 1.0)])
    assert not at_start.ok  # the start position is fixed at x = 0 < 1


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(t_s=12.0, normal=np.array([1.0, 1.0, 0.0]), offset_m=0.0), "unit"),
        (dict(t_s=12.0, normal=np.array([1.0, 0.0]), offset_m=0.0), r"\(3,\)"),
        (dict(t_s=float("nan"), normal=np.array([1.0, 0.0, 0.0]), offset_m=0.0), "finite"),
    ],
)
def test_halfspace_validation(kwargs, match):
    with pytest.raises(InputError, match=match):
        HalfSpace(**kwargs)


def test_halfspace_outside_the_knot_times_is_rejected():
    with pytest.raises(InputError, match="outside the knot times"):
        smooth(
            TIMES,
            WAYPOINTS,
            P0,
            V0,
            A0,
            SM,
            halfspaces=[HalfSpace(15.0, np.array([1.0, 0, 0]), 0.0)],
        )


# ============================================================ certified check


def random_traj(rng, n_seg=3, scale=2.0):
    """Random quintic pieces joined with continuous position and velocity."""
    times = np.cumsum(np.r_[0.0, rng.uniform(0.5, 1.5, n_seg)])
    c = rng.normal(scale=scale, size=(n_seg, 6, 3)) / np.arange(1, 7)[None, :, None]
    for i in range(1, n_seg):
        T = times[i] - times[i - 1]
        c[i, 0] = [P.polyval(T, c[i - 1, :, k]) for k in range(3)]
        c[i, 1] = [P.polyval(T, P.polyder(c[i - 1, :, k])) for k in range(3)]
    return PolyTrajectory(times=times, coefficients=c)


def test_speed_bound_is_an_upper_bound_and_exact_on_a_line():
    rng = np.random.default_rng(0)
    for _ in range(50):
        tr = random_traj(rng)
        i = int(rng.integers(3))
        T = tr.times[i + 1] - tr.times[i]
        a, b = np.sort(rng.uniform(0, T, 2))
        vb = speed_bound(tr, i, a, b)
        v = np.linalg.norm(tr.velocity(tr.times[i] + np.linspace(a, b, 2001)), axis=1)
        assert vb >= v.max() * (1 - 1e-12)
    line = np.zeros((1, 6, 3))
    line[0, 0] = [1.0, 2.0, 3.0]
    line[0, 1] = [3.0, 4.0, 0.0]  # 5 m/s
    tr = PolyTrajectory(times=np.array([0.0, 2.0]), coefficients=line)
    assert speed_bound(tr, 0, 0.3, 1.7) == pytest.approx(5.0, rel=1e-12)


def test_a_dip_between_samples_is_caught():
    """A straight 5 m/s line passing 0.6 m from a point; with check_spacing_m = 2 the samples
    sit 1 m either side of the closest approach (d = 1.17 m > clearance), yet the check fails:
    the certified bound (1.17 + 1.17 - 2) / 2 = 0.17 m < 1 m."""
    line = np.zeros((1, 6, 3))
    line[0, 0] = [-5.0, 0.0, 3.0]
    line[0, 1] = [5.0, 0.0, 0.0]
    tr = PolyTrajectory(times=np.array([0.0, 2.0]), coefficients=line)
    obs = Obstacles(points=[[0.0, 0.6, 3.0]])
    coarse = SafetyParams(check_spacing_m=2.0, nearest_radius_margin_m=5.0, refine_levels=0)
    chk = check_trajectory(
        tr, 0.0, 2.0, obs.nearest_fn(nearest_radius_m(CLEAR, coarse)), CLEAR, coarse
    )
    assert chk.n_samples == 6 and chk.min_distance_m > CLEAR  # every sample is clear ...
    assert not chk.ok and chk.n_violations >= 1  # ... but the curve between them is not
    assert chk.lower_bound_m <= 0.6
    refined = SafetyParams(check_spacing_m=2.0, nearest_radius_margin_m=5.0, refine_levels=1)
    chk = check_trajectory(tr, 0.0, 2.0, obs.nearest_fn(5.0), CLEAR, refined)
    assert chk.n_samples == 7 and chk.min_distance_m == pytest.approx(0.6)  # the midpoint found it
    fine = check_trajectory(tr, 0.0, 2.0, obs.nearest_fn(nearest_radius_m(CLEAR, SP)), CLEAR, SP)
    assert not fine.ok and fine.min_distance_m == pytest.approx(0.6, abs=0.01)
    assert fine.first_violation_t_s == pytest.approx(0.88, abs=0.1)  # d < 1 from x = -0.8 m
    far = Obstacles(points=[[0.0, 1.5, 3.0]])  # 1.5 m away: clear, and certified
    ok = check_trajectory(tr, 0.0, 2.0, far.nearest_fn(nearest_radius_m(CLEAR, SP)), CLEAR, SP)
    assert (
        ok.ok
        and 1.4 <= ok.lower_bound_m <= 1.5
        and ok.min_distance_m == pytest.approx(1.5, abs=1e-3)
    )


@pytest.mark.parametrize(("spacing", "refine"), [(0.1, 0), (0.1, 3), (0.5, 0), (2.0, 0), (2.0, 3)])
def test_certified_bound_holds_on_random_curves(spacing, refine):
    rng = np.random.default_rng(int(spacing * 10))
    params = SafetyParams(
        check_spacing_m=spacing, nearest_radius_margin_m=max(1.0, spacing), refine_levels=refine
    )
    n_ok = n_bad = 0
    for _ in range(40):
        tr = random_traj(rng)
        dirs = rng.normal(size=(3, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        pts = tr.position(rng.uniform(tr.t_start, tr.t_end, 3)) + dirs * rng.uniform(
            0.7, 3.5, (3, 1)
        )
        obs = Obstacles(points=pts)
        chk = check_trajectory(
            tr, tr.t_start, tr.t_end, obs.nearest_fn(nearest_radius_m(CLEAR, params)), CLEAR, params
        )
        _, d = dense_min(tr, tr.t_start, tr.t_end, obs, step=2e-4)
        true_min = min(float(d.min()), float(obs.exact(tr.position(tr.t_end))[0][0]))
        assert chk.lower_bound_m <= true_min + 1e-9
        if chk.start_distance_m >= CLEAR:
            if chk.ok:
                assert true_min >= CLEAR
                n_ok += 1
            else:
                n_bad += 1
    assert n_ok > 3 and n_bad > 3  # both outcomes exercised


def test_a_discontinuous_curve_is_not_certified_across_its_jump():
    c = np.zeros((2, 6, 3))
    c[0, 1] = [1.0, 0, 0]  # x from 0 to 1 on [0, 1], then a jump to x = 3 held
    c[1, 0] = [3.0, 0, 0]
    tr = PolyTrajectory(times=np.array([0.0, 1.0, 2.0]), coefficients=c)
    obs = Obstacles(
        points=[[2.0, 0.8, 0.0]]
    )  # 1.28 m from both pieces, 0.8 m from the jump's chord
    chk = check_trajectory(tr, 0.0, 2.0, obs.nearest_fn(nearest_radius_m(CLEAR, SP)), CLEAR, SP)
    assert chk.min_distance_m > CLEAR and not chk.ok


def test_everything_beyond_the_radius_is_clear_and_outside_the_time_range_holds():
    tr = random_traj(np.random.default_rng(3))
    empty = Obstacles()
    chk = check_trajectory(tr, tr.t_start - 1.0, tr.t_end + 1.0, empty.nearest_fn(2.0), CLEAR, SP)
    assert chk.ok and np.isinf(chk.min_distance_m)
    # inf is read as the radius; between samples the bound gives up at most spacing / 2
    r = nearest_radius_m(CLEAR, SP)
    assert r - SP.check_spacing_m / 2 - 1e-9 <= chk.lower_bound_m <= r
    assert chk.t_samples_s[0] == tr.t_start - 1.0 and chk.t_samples_s[-1] == tr.t_end + 1.0


def test_start_inside_the_margin_may_leave_but_not_come_closer():
    wall = Obstacles(boxes=[((-5.0, 0.0, 0.0), (5.0, 1.0, 6.0))])  # face at y = 0
    r = nearest_radius_m(CLEAR, SP)
    times = np.array([0.0, 1.0, 2.0])
    for vy, want in ((-1.5, True), (0.0, True), (0.4, False)):
        c = np.zeros((2, 6, 3))
        c[0, 0] = [0.0, -0.5, 3.0]
        c[0, 1] = [1.0, vy, 0.0]
        c[1, 0] = c[0, 0] + c[0, 1]
        c[1, 1] = c[0, 1]
        tr = PolyTrajectory(times=times, coefficients=c)
        chk = check_trajectory(tr, 0.0, 2.0, wall.nearest_fn(r), CLEAR, SP)
        assert chk.start_distance_m == pytest.approx(0.5)
        assert chk.ok is want, (vy, chk.detail)
        if vy < 0:  # leaves: clear from y = -1 on (t = 1/3 s), within one sample step
            assert chk.clear_from_t_s == pytest.approx(1 / 3, abs=0.1 / 1.5 + 1e-9)
        if vy == 0.0:
            assert np.isnan(chk.clear_from_t_s)  # never clear, never closer: accepted


# ============================================================ repair


def corner_case(L=4.5, off=1.1):
    """A 4 x 4 x 5 m solid block; the reference turns around its corner 1.1 m from both faces
    at 4.5 m/s, so the unconstrained spline cuts the corner to ~0.7 m."""
    block = Obstacles(boxes=[((0.0, 0.0, 0.0), (4.0, 4.0, 5.0))])
    ref = np.array(
        [
            [-off, 1 + 2 * L, 3],
            [-off, 1 + L, 3],
            [-off, -off, 3],
            [-off + L, -off, 3],
            [-off + 2 * L, -off, 3],
        ]
    )
    times = np.arange(5.0)
    return block, times, ref, ref[0], np.array([0.0, -L, 0.0]), np.zeros(3)


def test_a_spline_that_clips_a_corner_is_repaired():
    block, times, ref, p0, v0, a0 = corner_case()
    _, d_ref = dense_min(
        PolyTrajectory(times=times, coefficients=_polyline_coeffs(times, ref)), 0, 4, block
    )
    assert d_ref.min() >= CLEAR  # the reference itself is clear
    near = block.nearest_fn(nearest_radius_m(CLEAR, SP))
    first = smooth(times, ref[1:], p0, v0, a0, SM)
    _, d_first = dense_min(first.trajectory, 0, 4, block)
    assert d_first.min() < 0.8  # the spline clips the corner
    rep = repair_trajectory(times, ref[1:], ref, p0, v0, a0, SMOOTHER, SP, near, CLEAR, first)
    assert rep.ok and rep.result is not None and rep.iterations >= 1 and rep.n_halfspaces >= 1, (
        rep.detail
    )
    assert rep.check.ok and rep.check.n_violations == 0
    t, d = dense_min(rep.result.trajectory, 0, 4, block)  # 1 ms brute force
    assert d.min() >= CLEAR
    assert rep.check.lower_bound_m <= d.min()
    np.testing.assert_allclose(rep.result.trajectory.position(0.0), p0, atol=1e-9)
    np.testing.assert_allclose(rep.result.trajectory.velocity(0.0), v0, atol=1e-6)
    assert rep.result.limit_excess <= SP.max_limit_excess


def _polyline_coeffs(times, ref):
    c = np.zeros((len(times) - 1, 6, 3))
    c[:, 0] = ref[:-1]
    c[:, 1] = np.diff(ref, axis=0) / np.diff(times)[:, None]
    return c


def test_clear_first_is_returned_unchanged_and_failures_never_raise():
    block, times, ref, p0, v0, a0 = corner_case(L=3.0)  # slower: the spline stays clear
    near = block.nearest_fn(nearest_radius_m(CLEAR, SP))
    first = smooth(times, ref[1:], p0, v0, a0, SM)
    rep = repair_trajectory(times, ref[1:], ref, p0, v0, a0, SMOOTHER, SP, near, CLEAR, first)
    assert rep.ok and rep.result is first and rep.iterations == 0 and rep.n_halfspaces == 0
    block, times, ref, p0, v0, a0 = corner_case()
    near = block.nearest_fn(nearest_radius_m(CLEAR, SP))
    first = smooth(times, ref[1:], p0, v0, a0, SM)
    none = repair_trajectory(
        times, ref[1:], ref, p0, v0, a0, SMOOTHER, SafetyParams(max_repairs=0), near, CLEAR, first
    )
    assert not none.ok and none.result is None and "still unsafe" in none.detail
    failed = SmoothResult(
        "max_iter_reached", False, None, float("nan"), 100, ("max_iter_reached",) * 3, 1.0, 0.0, "x"
    )
    bad = repair_trajectory(times, ref[1:], ref, p0, v0, a0, SMOOTHER, SP, near, CLEAR, failed)
    assert (
        not bad.ok and bad.result is None and not bad.check.ok and "nothing to repair" in bad.detail
    )
    tight = SafetyParams(
        max_limit_excess=0.0
    )  # the corner dodge within the limits: ok or refused, never unsafe
    r2 = repair_trajectory(times, ref[1:], ref, p0, v0, a0, SMOOTHER, tight, near, CLEAR, first)
    assert r2.ok is (r2.result is not None)
    # a wall across the whole path: the repair cannot succeed, and says so
    wall = Obstacles(boxes=[((-20.0, 5.0, -5.0), (20.0, 6.0, 20.0))])
    r3 = repair_trajectory(
        times, ref[1:], ref, p0, v0, a0, SMOOTHER, SP, wall.nearest_fn(2.0), CLEAR, first
    )
    assert not r3.ok and r3.result is None and r3.detail


N_SCENES = 160


def random_scene(rng):
    """1-3 solid boxes and a scatter of points ("trees") in a 16 m square; a reference
    polyline (root + 4 viewpoints, 1 s apart) that is clear by brute force; a start state."""
    boxes = []
    for _ in range(rng.integers(1, 4)):
        lo = np.r_[rng.uniform(-6, 4, 2), 0.0]
        boxes.append((lo, lo + np.r_[rng.uniform(0.5, 4, 2), rng.uniform(2, 6)]))
    pts = np.r_[rng.uniform(-8, 8, 2), 0.0] + rng.normal(
        scale=[1.0, 1.0, 1.5], size=(int(rng.integers(0, 40)), 3)
    )
    pts[:, 2] = np.abs(pts[:, 2]) + 1.0
    obs = Obstacles(points=pts, boxes=boxes)
    for _ in range(200):
        ref = np.empty((5, 3))
        ref[0] = np.r_[rng.uniform(-8, 8, 2), rng.uniform(1.5, 5)]
        for i in range(1, 5):
            step = rng.normal(size=3) * [1, 1, 0.3]
            ref[i] = ref[i - 1] + step / np.linalg.norm(step) * rng.uniform(2.0, 5.0)
            ref[i, 2] = np.clip(ref[i, 2], 1.5, 6.0)
        seg = np.linspace(0, 1, 60)[:, None]
        poly = np.concatenate([ref[i] + seg * (ref[i + 1] - ref[i]) for i in range(4)])
        d_poly = obs.exact(poly)[0]
        # start: usually clear, sometimes inside the margin (the escape rule)
        if d_poly[1:].min() >= CLEAR and d_poly[0] >= 0.3:
            return obs, ref
    return None


def corner_scene(rng):
    """A solid block and a reference that turns around one of its vertical edges at 1.0-1.6 m
    from both faces at 3-6.5 m/s (the spline tends to cut such corners), rotated and moved
    at random, with a few scattered points."""
    size = rng.uniform(2.0, 5.0, 3)
    off, L = rng.uniform(1.0, 1.6), rng.uniform(3.0, 6.5)
    z = rng.uniform(1.5, size[2] - 0.2) if size[2] > 1.8 else size[2] + 1.2
    local = np.array(
        [
            [-off, 1 + 2 * L, z],
            [-off, 1 + L, z],
            [-off, -off, z],
            [L - off, -off, z],
            [2 * L - off, -off, z],
        ]
    )
    local[:, 1] += rng.normal(scale=0.1, size=5) * [0, 0, 1, 0, 0]
    th = rng.integers(4) * np.pi / 2 + rng.normal(scale=0.05)
    R = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
    shift = np.r_[rng.uniform(-5, 5, 2), 0.0]
    ref = local @ R.T + shift
    corners = (
        np.array([[x, y, zz] for x in (0, size[0]) for y in (0, size[1]) for zz in (0, size[2])])
        @ R.T
        + shift
    )
    box = (corners.min(0), corners.max(0))  # axis-aligned again up to the small jitter
    pts = ref[2] + rng.normal(scale=3.0, size=(int(rng.integers(0, 15)), 3))
    obs = Obstacles(points=pts[np.linalg.norm(pts - ref[2], axis=1) > 2.0], boxes=[box])
    seg = np.linspace(0, 1, 60)[:, None]
    poly = np.concatenate([ref[i] + seg * (ref[i + 1] - ref[i]) for i in range(4)])
    if obs.exact(poly)[0].min() < CLEAR:
        return None
    return obs, ref


def test_property_random_scenes_never_ok_and_unsafe():
    """Over random scenes and starts the result is ok and brute-force clear, or ok=False;
    never ok and unsafe. Repairs must actually happen in some scenes (not vacuous)."""
    rng = np.random.default_rng(2024)
    times = np.arange(5.0)
    stats = {"clear": 0, "repaired": 0, "refused": 0, "scenes": 0, "escape": 0}
    while stats["scenes"] < N_SCENES:
        scene = corner_scene(rng) if stats["scenes"] % 2 else random_scene(rng)
        if scene is None:
            continue
        obs, ref = scene
        stats["scenes"] += 1
        if stats["scenes"] % 4 == 0:  # start inside the margin: moved towards the nearest obstacle
            d_r, o = obs.exact(ref[0])
            ref[0] = o[0] + (ref[0] - o[0]) / d_r[0] * rng.uniform(0.3, 0.95)
        p0 = ref[0]
        v0 = (ref[1] - ref[0]) * rng.uniform(0.0, 1.3) + rng.normal(scale=1.0, size=3)
        a0 = rng.normal(scale=1.0, size=3)
        near = obs.nearest_fn(nearest_radius_m(CLEAR, SP))
        first = smooth(times, ref[1:], p0, v0, a0, SM)
        rep = repair_trajectory(times, ref[1:], ref, p0, v0, a0, SMOOTHER, SP, near, CLEAR, first)
        assert isinstance(rep.check, TrajectoryCheck)
        if not rep.ok:
            assert rep.result is None
            stats["refused"] += 1
            continue
        stats["clear" if rep.iterations == 0 else "repaired"] += 1
        t, d = dense_min(rep.result.trajectory, 0.0, 4.0, obs)
        d0 = float(obs.exact(p0)[0][0])
        if d0 >= CLEAR:
            assert d.min() >= CLEAR, (stats, rep.detail)
        else:  # escape rule: never closer than d0 - tolerance, clear after clear_from_t_s
            stats["escape"] += 1
            assert d.min() >= d0 - SP.escape_tolerance_m
            if np.isfinite(rep.check.clear_from_t_s):
                assert d[t >= rep.check.clear_from_t_s].min() >= CLEAR
        assert rep.check.lower_bound_m <= d.min() + 1e-9
    assert stats["repaired"] >= 10 and stats["clear"] >= 10 and stats["escape"] >= 1, stats


# ============================================================ params


def test_params_from_toml_mapping_and_validation():
    p = from_mapping(
        SafetyParams,
        {"check_spacing_m": 0.05, "max_repairs": 2, "repair_margin_m": 0.2},
        where="planner.safety",
    )
    assert (p.check_spacing_m, p.max_repairs, p.repair_margin_m) == (0.05, 2, 0.2)
    assert nearest_radius_m(1.0, p) == pytest.approx(2.0)
    with pytest.raises(InputError, match="check_spacing_m"):
        SafetyParams(check_spacing_m=0.0)
    with pytest.raises(InputError, match="nearest_radius_margin_m"):
        SafetyParams(check_spacing_m=3.0)
    with pytest.raises(InputError, match="clearance_m"):
        tr = random_traj(np.random.default_rng(0))
        check_trajectory(tr, tr.t_start, tr.t_end, Obstacles().nearest_fn(2.0), 0.0, SP)


def test_rushing_at_a_wall_is_refused_fast_and_a_gentle_approach_is_repaired_or_clear():
    """A wall face at y = 0 (solid below it); the reference turns away from it. At 6 m/s
    towards the wall from 1.6 m no curve within |a| <= 4.5 m/s^2 per axis can stay 1 m
    away (stopping takes 4.5 m): refused, without an unsafe result. At 2.5 m/s from 2 m
    (a constant-deceleration stop takes 0.78 of the 1 m of room) the unconstrained spline
    comes to 0.88 m, and the repair (tight margin, refined check) fixes it."""
    wall = Obstacles(boxes=[((-20.0, -10.0, 0.0), (20.0, 0.0, 8.0))])
    near = wall.nearest_fn(nearest_radius_m(CLEAR, SP))
    times = np.arange(5.0)
    for y0, vy, must_fail in ((1.6, -6.0, True), (2.0, -2.5, False)):
        p0 = np.array([0.0, y0, 3.0])
        ref = np.array(
            [p0, [1.0, y0 + 1.0, 3], [2.0, y0 + 2.0, 3], [3.0, y0 + 3.0, 3], [4.0, y0 + 4.0, 3]]
        )
        first = smooth(times, ref[1:], p0, np.array([0.0, vy, 0.0]), np.zeros(3), SM)
        rep = repair_trajectory(
            times,
            ref[1:],
            ref,
            p0,
            np.array([0.0, vy, 0.0]),
            np.zeros(3),
            SMOOTHER,
            SP,
            near,
            CLEAR,
            first,
        )
        if must_fail:
            assert not rep.ok and rep.result is None
            assert "unreachable" in rep.detail or "limit excess" in rep.detail, rep.detail
        else:
            assert dense_min(first.trajectory, 0.0, 4.0, wall)[1].min() < CLEAR
            assert rep.ok and rep.iterations >= 1, rep.detail
            _, d = dense_min(rep.result.trajectory, 0.0, 4.0, wall)
            assert d.min() >= CLEAR


def _sample_times_ref(traj, t0, t1, params):
    """The numpy sampling the compiled ``sample_curve`` replaced (per-segment speed_bound)."""
    a_w = max(t0, traj.t_start)
    b_w = min(t1, traj.t_end)
    if not b_w > a_w:
        return np.array([t0, t1]), np.zeros(1)
    knots = traj.times
    pieces = []
    for i in range(knots.shape[0] - 1):
        lo, hi = max(a_w, float(knots[i])), min(b_w, float(knots[i + 1]))
        if hi > lo:
            pieces.append(
                (lo, hi, speed_bound(traj, i, lo - float(knots[i]), hi - float(knots[i])))
            )
    lengths = np.array([v * (hi - lo) for lo, hi, v in pieces])
    counts = np.maximum(1, np.ceil(lengths / params.check_spacing_m * (1 - 1e-9))).astype(np.int64)
    budget = params.max_samples - 1 - (a_w > t0) - (t1 > b_w)
    if counts.sum() > budget:
        counts = np.maximum(1, np.floor(counts * (budget - len(pieces)) / counts.sum())).astype(
            np.int64
        )
    ts, vs = [], []
    if a_w > t0:
        ts.append(np.array([t0]))
        vs.append(np.zeros(1))
    for (lo, hi, v), m in zip(pieces, counts):
        ts.append(np.linspace(lo, hi, int(m) + 1)[:-1])
        vs.append(np.full(int(m), v))
    ts.append(np.array([b_w]))
    if t1 > b_w:
        ts.append(np.array([t1]))
        vs.append(np.zeros(1))
    return np.concatenate(ts), np.concatenate(vs)


def _knot_jumps_ref(traj, t):
    out = np.zeros(t.shape[0] - 1)
    knots, c = traj.times, traj.coefficients
    for i in range(1, knots.shape[0] - 1):
        j = int(np.searchsorted(t, knots[i])) - 1
        if 0 <= j < out.shape[0] and t[j + 1] == knots[i]:
            end = np.power(knots[i] - knots[i - 1], np.arange(c.shape[1])) @ c[i - 1]
            out[j] = float(np.linalg.norm(end - c[i, 0]))
    return out


def test_compiled_sampling_matches_the_numpy_sampling_it_replaced():
    """``_stage_kernels.sample_curve`` / ``knot_jumps`` / ``poly_positions`` against the numpy
    code they replaced: the same number of samples, times and speed bounds to 1e-12 relative
    (the Bernstein products are summed in another order), positions equal to
    ``PolyTrajectory.position`` to 1e-12 m; windows inside, across and outside the curve,
    sample caps that bind, discontinuous pieces."""
    from darhp.planner import _stage_kernels as sk
    from darhp.planner.safety import _bernstein_matrix

    rng = np.random.default_rng(17)
    n_capped = n_jumps = 0
    for trial in range(200):
        tr = random_traj(rng, n_seg=int(rng.integers(1, 5)), scale=float(rng.uniform(0.5, 8)))
        if trial % 5 == 0:  # discontinuous at the knots: non-zero jumps
            c = tr.coefficients.copy()
            c[1:, 0] += rng.normal(0, 0.3, (c.shape[0] - 1, 3))
            tr = PolyTrajectory(times=tr.times, coefficients=c)
        span = tr.t_end - tr.t_start
        t0 = tr.t_start + float(rng.uniform(-0.5, 0.8)) * span
        t1 = t0 + float(rng.uniform(0.05, 1.5)) * span
        params = SafetyParams(
            check_spacing_m=float(rng.choice([0.02, 0.1, 0.5])),
            max_samples=int(rng.choice([20, 200, 2000])),
        )
        t_ref, v_ref = _sample_times_ref(tr, t0, t1, params)
        t, v, x = sk.sample_curve(
            tr.times,
            tr.coefficients,
            _bernstein_matrix(tr.order),
            t0,
            t1,
            params.check_spacing_m,
            params.max_samples,
        )
        assert t.shape == t_ref.shape and v.shape == v_ref.shape
        np.testing.assert_allclose(t, t_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(v, v_ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(
            x, tr.position(t), rtol=0, atol=1e-12 * max(1.0, np.abs(x).max())
        )
        jumps = sk.knot_jumps(tr.times, tr.coefficients, t)
        np.testing.assert_allclose(jumps, _knot_jumps_ref(tr, t), rtol=1e-12, atol=1e-12)
        n_capped += int(t.shape[0] >= params.max_samples - 2)
        n_jumps += int((jumps > 0).any())
    assert n_capped > 5 and n_jumps > 5


def test_compiled_interval_bounds_equal_the_numpy_bounds_they_replaced():
    """``_stage_kernels.interval_bounds`` against the numpy code it replaced, on random
    samples with distances beyond the radius (inf), starts inside the margin that get clear
    or never do, and discontinuous knots: every output equal to the bit (given the same
    knot jumps, compared with numpy's in the test above)."""
    from darhp.planner import _stage_kernels as sk

    rng = np.random.default_rng(23)
    eps, esc = 1e-9, 0.05
    n_inside = n_split = 0
    for trial in range(300):
        tr = random_traj(rng, n_seg=int(rng.integers(1, 4)))
        if trial % 3 == 0:
            c = tr.coefficients.copy()
            c[1:, 0] += rng.normal(0, 0.2, (c.shape[0] - 1, 3))
            tr = PolyTrajectory(times=tr.times, coefficients=c)
        s = int(rng.integers(2, 60))
        t = np.sort(rng.uniform(tr.t_start, tr.t_end, s))
        t[rng.random(s) < 0.2] = tr.times[rng.integers(0, len(tr.times), 1)]  # on knots
        t = np.unique(t)
        s = len(t)
        if s < 2:
            continue
        v = rng.uniform(0, 5, s - 1)
        clearance = 1.0
        d_raw = rng.uniform(0.3, 2.5, s)
        d_raw[rng.random(s) < 0.3] = np.inf
        cap = clearance + 1.0
        # the numpy reference
        d = np.minimum(d_raw, cap)
        h = np.diff(t)
        # the jumps as the kernel computes them (against the numpy ones: the test above)
        d_end = d[1:] - sk.knot_jumps(tr.times, tr.coefficients, t)
        lb = np.minimum(np.minimum(d[:-1], d_end), 0.5 * (d[:-1] + d_end - v * h))
        thr_s = np.full(t.shape, clearance)
        thr_i = np.full(h.shape, clearance)
        clear = np.flatnonzero(d >= clearance)
        if d[0] < clearance:
            j = int(clear[0]) if clear.size else t.shape[0]
            thr_s[:j] = d[0] - esc
            thr_i[:j] = d[0] - esc
            n_inside += 1
        bad = (lb < thr_i - eps) | (d[1:] < thr_s[1:] - eps)
        split = bad & (d[:-1] >= thr_s[:-1]) & (d[1:] >= thr_s[1:])
        got = sk.interval_bounds(tr.times, tr.coefficients, t, v, d_raw, cap, clearance, esc, eps)
        for g, r in zip(got[:6], (d, lb, thr_s, thr_i, bad, split)):
            np.testing.assert_array_equal(g, r)
        assert got[6] == (float(lb.min()) if lb.size else float(d[0]))
        got_clear, got_bad, got_first_bad, got_split, got_k = got[7]
        assert got_clear == (int(clear[0]) if clear.size else -1)
        assert got_bad == int(bad.sum()) and got_split == int(split.sum())
        assert got_first_bad == (int(np.flatnonzero(bad)[0]) if bad.any() else -1)
        assert got_k == int(np.argmin(d_raw))
        n_split += int(split.any())
    assert n_inside > 30 and n_split > 30


def test_the_field_nearest_gives_the_checked_query_and_the_same_check():
    """``clearance.FieldNearest`` (the planner's NearestFn): ``query_trusted`` equals
    ``nearest_obstacle`` bit for bit (an empty field too), and a check through it equals the
    check through a plain function (which ``_query`` validates and copies)."""
    from darhp.planner.clearance import FieldNearest, build_clearance_field, nearest_obstacle

    rng = np.random.default_rng(12)
    wall = np.column_stack(
        [np.full(4000, 3.0), rng.uniform(-4, 4, 4000), rng.uniform(0, 4, 4000)]
    ) + rng.normal(0, 0.01, (4000, 3))
    for pts_map in (wall, np.zeros((0, 3))):
        field = build_clearance_field(pts_map, voxel_m=0.25)
        fn = FieldNearest(field, 2.5)
        q = rng.uniform(-2, 6, (300, 3))
        for got, want in zip(fn.query_trusted(q), nearest_obstacle(field, q, 2.5)):
            np.testing.assert_array_equal(got, want)
        for got, want in zip(fn(q), nearest_obstacle(field, q, 2.5)):
            np.testing.assert_array_equal(got, want)
        params = SafetyParams()
        verdicts = set()
        for _ in range(10):
            c = np.zeros((2, 6, 3))  # a straight line over two segments (continuous)
            c[0, 0] = rng.uniform(-1, 1.5, 3) + np.array([0.0, 0.0, 2.0])
            c[0, 1] = c[1, 1] = rng.uniform(-1.5, 1.5, 3)
            c[1, 0] = c[0, 0] + c[0, 1]
            traj = PolyTrajectory(times=np.array([0.0, 1.0, 2.0]), coefficients=c)
            a = check_trajectory(traj, 0.0, 2.0, fn, 0.8, params)
            b = check_trajectory(
                traj, 0.0, 2.0, lambda p, f=field: nearest_obstacle(f, p, 2.5), 0.8, params
            )
            assert (a.ok, a.min_distance_m, a.n_samples, a.detail) == (
                b.ok,
                b.min_distance_m,
                b.n_samples,
                b.detail,
            )
            np.testing.assert_array_equal(a.d_samples_m, b.d_samples_m)
            verdicts.add(a.ok)
        assert verdicts == ({True, False} if len(pts_map) else {True})
