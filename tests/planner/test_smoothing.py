"""planner.smoothing: min-jerk spline QP against analytic answers and an independent KKT solve."""

from __future__ import annotations

from math import factorial

import numpy as np
import pytest
from numpy.polynomial import legendre
from numpy.polynomial import polynomial as P

from darhp.planner.errors import InputError
from darhp.planner.qp import solve_qp
from darhp.planner.smoothing import SmoothingParams, SplineSmoother, build_spline_qp, smooth
from darhp.planner.trajectory import PolyTrajectory, jerk_cost_matrix
from darhp.util.config import from_mapping

TIMES = np.array([10.0, 11.0, 12.0, 13.0, 14.0])  # paper: H = 4 s, N = 4
WAYPOINTS = np.array([[2.0, 1.0, 3.0], [4.0, 3.0, 3.5], [6.0, 3.0, 3.0], [8.0, 2.0, 2.5]])
P0, V0, A0 = np.array([0.0, 0.0, 3.0]), np.array([1.0, -0.5, 0.2]), np.array([0.3, 0.1, -0.2])


def smooth_kw(
    times,
    waypoints,
    p0,
    v0,
    a0,
    *,
    rho,
    v_max=None,
    a_max=None,
    z_min=None,
    eps_abs=1e-7,
    max_iter=100,
    warm_start=None,
    **kw,
):
    """``smooth`` with the math's names for the settings; no limits unless given."""
    params = SmoothingParams(
        rho=rho,
        v_max_m_s=v_max,
        a_max_m_s2=a_max,
        z_min_m=z_min,
        qp_eps_abs=eps_abs,
        qp_max_iter=max_iter,
        **kw,
    )
    return smooth(times, waypoints, p0, v0, a0, params, warm_start=warm_start)


def seg_deriv(coeffs_seg, d, tau):
    """d-th derivative of sum_k c_k tau^k by numpy.polynomial (independent of planner code)."""
    return P.polyval(tau, P.polyder(coeffs_seg, d)) if d else P.polyval(tau, coeffs_seg)


# ---------------------------------------------------------------- analytic jerk integrals


def test_jerk_cost_matrix_on_known_polynomials():
    T = 1.7
    Q = jerk_cost_matrix(5, T)
    cube = np.array([0, 0, 0, 1.0, 0, 0])  # jerk 6 -> 36 T
    assert cube @ Q @ cube == pytest.approx(36 * T, rel=1e-12)
    quart = np.array([0, 0, 0, 0, 1.0, 0])  # jerk 24 tau -> 192 T^3
    assert quart @ Q @ quart == pytest.approx(192 * T**3, rel=1e-12)
    mix = cube + quart  # (6 + 24 tau)^2 -> 36 T + 144 T^2 + 192 T^3
    assert mix @ Q @ mix == pytest.approx(36 * T + 144 * T**2 + 192 * T**3, rel=1e-12)
    quad = np.array([1.0, 2.0, 3.0, 0, 0, 0])  # zero jerk
    assert quad @ Q @ quad == 0.0


def test_jerk_integral_matches_quadrature():
    rng = np.random.default_rng(0)
    times = np.array([0.0, 0.7, 2.0])
    traj = PolyTrajectory(times=times, coefficients=rng.normal(size=(2, 6, 3)))
    numeric = 0.0
    for i in range(2):  # per segment: the jerk jumps at the knot
        tau = np.linspace(0.0, times[i + 1] - times[i], 100_001)
        j2 = sum(seg_deriv(traj.coefficients[i, :, k], 3, tau) ** 2 for k in range(3))
        numeric += float(
            np.sum((j2[1:] + j2[:-1]) * np.diff(tau)) / 2
        )  # trapezoid, rel. error ~1e-9
    assert traj.jerk_integral() == pytest.approx(numeric, rel=1e-7)


def test_single_segment_from_rest_has_the_closed_form_answer():
    """From rest on [0, 1] with a free end, the natural conditions x'''(1) = x''''(1) = 0 give
    x = p (10 tau^3 - 5 tau^4 + tau^5) / 6, jerk 10 p (1 - tau)^2 and jerk integral 20 p^2; so
    p = rho w / (20 + rho) and the cost is 20 rho / (20 + rho) w^2 per axis."""
    rho = 100.0
    w = np.array([[1.0, -2.0, 0.5]])
    res = smooth_kw(
        np.array([0.0, 1.0]), w, np.zeros(3), np.zeros(3), np.zeros(3), rho=rho, eps_abs=1e-11
    )
    p = rho * w[0] / (20.0 + rho)
    tr = res.trajectory
    np.testing.assert_allclose(tr.position(1.0), p, atol=1e-8)
    tau = np.linspace(0.0, 0.999, 7)
    np.testing.assert_allclose(tr.jerk(tau), 10 * np.outer((1 - tau) ** 2, p), atol=1e-6)
    np.testing.assert_allclose(
        tr.coefficients[0, 3:, :], np.outer([10 / 6, -5 / 6, 1 / 6], p), atol=1e-7
    )
    assert tr.jerk_integral() == pytest.approx(20 * np.sum(p**2), rel=1e-8)
    assert res.cost == pytest.approx(20 * rho / (20 + rho) * np.sum(w**2), rel=1e-8)


# ---------------------------------------------------------------- independent KKT solve


def independent_kkt(times, targets, x0, rho, continuity, order=5):
    """Same problem built a different way: Gauss-Legendre jerk Gram matrix, numpy.polynomial
    derivatives for the constraints, and a dense KKT solve with numpy.linalg."""
    n_seg = len(times) - 1
    K = order + 1
    n = n_seg * K
    Hm = np.zeros((n, n))
    g = np.zeros(n)
    nodes, wts = legendre.leggauss(8)  # exact for degree <= 15 (jerk^2 has degree 4)
    for i in range(n_seg):
        T = times[i + 1] - times[i]
        tau = (nodes + 1) * T / 2
        B = np.stack([seg_deriv(np.eye(K)[k], 3, tau) for k in range(K)])  # (K, q)
        Hm[i * K : (i + 1) * K, i * K : (i + 1) * K] += (B * wts * T / 2) @ B.T
        e = np.array([T**k for k in range(K)])
        Hm[i * K : (i + 1) * K, i * K : (i + 1) * K] += rho * np.outer(e, e)
        g[i * K : (i + 1) * K] += -rho * targets[i] * e
    rows, rhs = [], []
    for d in range(3):
        r = np.zeros(n)
        r[:K] = [seg_deriv(np.eye(K)[k], d, 0.0) for k in range(K)]
        rows.append(r)
        rhs.append(x0[d])
    for i in range(1, n_seg):
        T = times[i] - times[i - 1]
        for d in range(continuity + 1):
            r = np.zeros(n)
            r[(i - 1) * K : i * K] = [seg_deriv(np.eye(K)[k], d, T) for k in range(K)]
            r[i * K : (i + 1) * K] = [-seg_deriv(np.eye(K)[k], d, 0.0) for k in range(K)]
            rows.append(r)
            rhs.append(0.0)
    A = np.array(rows)
    m = A.shape[0]
    kkt = np.block([[2 * Hm, A.T], [A, np.zeros((m, m))]])
    sol = np.linalg.solve(kkt, np.concatenate([-2 * g, rhs]))
    c = sol[:n]
    cost = c @ Hm @ c + 2 * g @ c + rho * np.sum(np.asarray(targets) ** 2)
    return c.reshape(n_seg, K), float(cost)


@pytest.mark.parametrize("continuity", [2, 3, 4])
def test_unconstrained_solution_equals_independent_kkt_solve(continuity):
    rho = 300.0
    res = smooth_kw(TIMES, WAYPOINTS, P0, V0, A0, rho=rho, continuity=continuity, eps_abs=1e-10)
    assert res.ok and res.status == "solved"
    total = 0.0
    for k in range(3):
        c_ref, cost_ref = independent_kkt(
            TIMES, WAYPOINTS[:, k], [P0[k], V0[k], A0[k]], rho, continuity
        )
        # 1e-6 relative: the KKT matrix has condition number ~1e8 (coefficients up to tau^5)
        np.testing.assert_allclose(
            res.trajectory.coefficients[:, :, k], c_ref, rtol=1e-6, atol=1e-6
        )
        total += cost_ref
    assert res.cost == pytest.approx(total, rel=1e-8)


def test_closed_form_equals_the_qp_when_no_limit_binds():
    """With the default (soft) limits and random chases that stay within them, the closed form
    is used and equals a tight ProxQP solve of the same QP (slacks included) and the
    independent KKT solve; it is not used as soon as a limit would be broken."""
    rng = np.random.default_rng(3)
    params = SmoothingParams(v_max_m_s=6.0, a_max_m_s2=4.0, z_min_m=1.0)
    used = 0
    for _ in range(20):
        w = np.cumsum(rng.uniform(-1.2, 1.2, (4, 3)), axis=0) + np.array([0.0, 0.0, 4.0])
        v0, a0 = rng.uniform(-1, 1, 3), rng.uniform(-0.5, 0.5, 3)
        p0 = P0 + np.array([0.0, 0.0, 1.0])
        res = smooth(TIMES, w, p0, v0, a0, params)
        assert res.ok
        if res.method != "closed_form":
            continue
        used += 1
        state = np.stack([p0, v0, a0])
        for k in range(3):
            qp = build_spline_qp(
                TIMES,
                w[:, k],
                state[:, k],
                rho=params.rho,
                v_max=6.0,
                a_max=4.0,
                p_min=1.0 if k == 2 else None,
                slack_weight=params.slack_weight,
            )
            sol = solve_qp(qp, eps_abs=1e-11, max_iter=1000)
            assert sol.ok
            # 1e-6: ProxQP to 1e-11 on a problem of condition ~1e8; the slacks are exactly 0 here
            np.testing.assert_allclose(
                res.trajectory.coefficients[:, :, k].reshape(-1), sol.x[:24], atol=1e-6
            )
            assert np.abs(sol.x[24:]).max() < 1e-9
            c_ref, _ = independent_kkt(TIMES, w[:, k], state[:, k], params.rho, 4)
            np.testing.assert_allclose(
                res.trajectory.coefficients[:, :, k], c_ref, rtol=1e-6, atol=1e-6
            )
    assert used >= 10  # most of these chases keep the limits
    fast = smooth(TIMES, WAYPOINTS * 4.0, P0, V0, A0, params)  # 8 m/s: the limits bind
    assert fast.method in ("active_set", "qp") and fast.iterations > 0


def test_reported_cost_is_jerk_integral_plus_waypoint_residuals():
    rho = 1000.0
    res = smooth_kw(TIMES, WAYPOINTS, P0, V0, A0, rho=rho, v_max=3.0, a_max=3.0, z_min=2.0)
    assert res.ok  # soft limits: the reported cost excludes the slack penalty
    tr = res.trajectory
    expect = tr.jerk_integral() + rho * np.sum((tr.position(TIMES[1:]) - WAYPOINTS) ** 2)
    assert res.cost == pytest.approx(expect, rel=1e-9)


def test_c4_quintic_meets_the_euler_lagrange_conditions():
    """With C4 the spline is the optimum over *all* functions (see smoothing docstring):
    x^(5) jumps at interior knots by -rho (x(t_i) - w_i); at t_N x''' = x'''' = 0 and
    x^(5)(t_N) = -rho (x(t_N) - w_N)."""
    rho = 50.0
    res = smooth_kw(TIMES, WAYPOINTS, P0, V0, A0, rho=rho, continuity=4, eps_abs=1e-11)
    c = res.trajectory.coefficients
    dur = np.diff(TIMES)
    for k in range(3):
        for i in range(1, 4):
            left5 = seg_deriv(c[i - 1, :, k], 5, dur[i - 1])
            right5 = seg_deriv(c[i, :, k], 5, 0.0)
            resid = seg_deriv(c[i - 1, :, k], 0, dur[i - 1]) - WAYPOINTS[i - 1, k]
            # tolerance: x^(5) is ~1e2 here and the solve is accurate to ~1e-8 relative
            assert left5 - right5 + rho * resid == pytest.approx(0.0, abs=1e-4)
        end = c[-1, :, k]
        assert seg_deriv(end, 3, dur[-1]) == pytest.approx(0.0, abs=1e-5)
        assert seg_deriv(end, 4, dur[-1]) == pytest.approx(0.0, abs=1e-5)
        resid_n = seg_deriv(end, 0, dur[-1]) - WAYPOINTS[-1, k]
        assert seg_deriv(end, 5, dur[-1]) + rho * resid_n == pytest.approx(0.0, abs=1e-4)


# ---------------------------------------------------------------- constraints and continuity


def constrained_case():
    # far waypoints: the speed and acceleration limits and the altitude floor all bind
    w = np.array([[5.0, 1.0, 1.0], [10.0, 3.0, 0.0], [15.0, 3.0, 0.5], [20.0, 2.0, 2.5]])
    kw = {
        "rho": 1000.0,
        "v_max": 3.0,
        "a_max": 2.0,
        "z_min": 1.5,
        "samples_per_segment": 6,
        "soft_limits": False,
    }
    return w, kw, smooth_kw(TIMES, w, P0, V0, A0, eps_abs=1e-9, **kw)


def test_limits_hold_at_the_samples():
    w, kw, res = constrained_case()
    assert res.ok, res.detail
    tr = res.trajectory
    S = kw["samples_per_segment"]
    ts = np.concatenate([TIMES[i] + np.diff(TIMES)[i] * np.arange(1, S + 1) / S for i in range(4)])
    ts[-1] = TIMES[-1]  # the last sample is t_end itself; evaluate on the polynomial, not the hold
    v = tr.velocity(ts[:-1])
    a = tr.acceleration(ts[:-1])
    # 1e-6: ProxQP's eps_abs = 1e-9 on the preconditioned problem
    assert np.all(np.abs(v) <= 3.0 + 1e-6)
    assert np.all(np.abs(a) <= kw["a_max"] + 1e-6)
    assert np.all(tr.position(ts)[:, 2] >= 1.5 - 1e-6)
    # the limits really bind (otherwise this test would prove nothing)
    assert np.max(np.abs(v[:, 0])) == pytest.approx(3.0, abs=1e-4)
    assert np.min(tr.position(ts)[:, 2]) == pytest.approx(1.5, abs=1e-4)
    # and the unconstrained solution would have violated them
    free = smooth_kw(TIMES, w, P0, V0, A0, rho=kw["rho"])
    assert np.max(np.abs(free.trajectory.velocity(ts[:-1]))) > 3.5


def test_constrained_solution_is_locally_optimal():
    """Random small feasible perturbations (within the equality null space) never lower the cost."""
    w, kw, res = constrained_case()
    rng = np.random.default_rng(5)
    for k in range(3):
        qp = build_spline_qp(
            TIMES,
            w[:, k],
            np.array([P0[k], V0[k], A0[k]]),
            rho=kw["rho"],
            samples_per_segment=6,
            v_max=3.0,
            a_max=kw["a_max"],
            p_min=1.5 if k == 2 else None,
        )
        x = res.trajectory.coefficients[:, :, k].reshape(-1)
        f0 = qp.objective(x)
        _, s, vt = np.linalg.svd(qp.A)
        null = vt[np.sum(s > 1e-10) :]  # basis of {d : A d = 0}
        tried = 0
        for _ in range(2000):
            d = null.T @ rng.normal(size=null.shape[0])
            d *= 1e-3 / np.linalg.norm(d)
            y = x + d
            cy = qp.C @ y
            if np.all(cy <= qp.u + 1e-9) and np.all(cy >= qp.l - 1e-9):
                tried += 1
                # slack: the solution is optimal to ~eps_abs, a 1e-3 step changes f by >> 1e-7
                assert qp.objective(y) >= f0 - 1e-7
        assert tried > 20


def test_continuity_at_knots_and_exact_initial_state():
    for continuity in (2, 3, 4):
        res = smooth_kw(
            TIMES,
            WAYPOINTS,
            P0,
            V0,
            A0,
            rho=500.0,
            continuity=continuity,
            v_max=4.0,
            a_max=4.0,
            soft_limits=False,
        )
        assert res.ok
        c = res.trajectory.coefficients
        dur = np.diff(TIMES)
        for i in range(1, 4):
            for k in range(3):
                for d in range(continuity + 1):
                    left = seg_deriv(c[i - 1, :, k], d, dur[i - 1])
                    right = seg_deriv(c[i, :, k], d, 0.0)
                    # scale: d-th derivatives here are up to ~1e2
                    assert left == pytest.approx(right, abs=1e-7 * max(1.0, abs(left)))
        tr = res.trajectory
        np.testing.assert_allclose(tr.position(TIMES[0]), P0, atol=1e-9)
        np.testing.assert_allclose(tr.velocity(TIMES[0]), V0, atol=1e-9)
        np.testing.assert_allclose(tr.acceleration(TIMES[0]), A0, atol=1e-9)


def test_lower_continuity_finds_the_same_c4_optimum_without_limits():
    """The unconstrained optimum over all functions is C4 (Euler-Lagrange), so a QP that only
    imposes C2 must still return it; with binding limits the extra freedom is used."""
    c2 = smooth_kw(TIMES, WAYPOINTS, P0, V0, A0, rho=500.0, continuity=2, eps_abs=1e-10)
    c4 = smooth_kw(TIMES, WAYPOINTS, P0, V0, A0, rho=500.0, continuity=4, eps_abs=1e-10)
    np.testing.assert_allclose(c2.trajectory.coefficients, c4.trajectory.coefficients, atol=1e-6)
    w, kw, lim4 = constrained_case()
    lim2 = smooth_kw(TIMES, w, P0, V0, A0, eps_abs=1e-9, continuity=2, **kw)
    assert lim2.ok and lim4.ok
    assert lim2.cost < lim4.cost - 1e-3  # a larger feasible set helps once limits bind
    c = lim2.trajectory.coefficients
    jumps = [
        abs(seg_deriv(c[i - 1, :, k], 3, 1.0) - seg_deriv(c[i, :, k], 3, 0.0))
        for i in range(1, 4)
        for k in range(3)
    ]
    assert max(jumps) > 1e-3  # and the jerk then jumps at some knot


def test_waypoints_are_approached_as_rho_grows():
    errs = []
    for rho in (1.0, 100.0, 10_000.0):
        tr = smooth_kw(TIMES, WAYPOINTS, P0, V0, A0, rho=rho).trajectory
        errs.append(float(np.max(np.linalg.norm(tr.position(TIMES[1:]) - WAYPOINTS, axis=1))))
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 0.05


# ---------------------------------------------------------------- failure reporting


INFEASIBLE = {
    # start at z = 0, floor at 10 m, but |vz| <= 0.01 and |az| <= 0.01 at 10 samples per segment
    "times": np.array([0.0, 0.2, 0.4]),
    "waypoints": np.array([[1.0, 0, 10], [2.0, 0, 10]]),
    "p0": np.zeros(3),
    "v0": np.zeros(3),
    "a0": np.zeros(3),
    "rho": 100.0,
    "v_max": 0.01,
    "a_max": 0.01,
    "z_min": 10.0,
    "samples_per_segment": 10,
}


def test_infeasible_hard_problem_reports_status_without_trajectory():
    res = smooth_kw(**INFEASIBLE, soft_limits=False, max_iter=50)
    assert not res.ok
    assert res.trajectory is None
    # ProxQP's infeasibility detection is weak: it may instead stop at the iteration cap
    assert res.status in ("primal_infeasible", "max_iter_reached", "solved_closest_primal_feasible")
    assert res.axis_status[2] == res.status  # the z axis is the one that failed
    assert res.axis_status[:2] == ("solved", "solved")
    assert "z:" in res.detail
    assert np.isnan(res.cost)


def test_soft_limits_give_a_plan_from_below_the_floor():
    """On the ground (z = 0) with the floor at 1 m: the first samples cannot be above it."""
    p0 = np.array([0.0, 0.0, 0.0])
    kw = {"rho": 1000.0, "v_max": 6.0, "a_max": 4.0, "z_min": 1.0}
    hard = smooth_kw(
        TIMES, WAYPOINTS, p0, np.zeros(3), np.zeros(3), soft_limits=False, max_iter=50, **kw
    )
    assert not hard.ok
    res = smooth_kw(TIMES, WAYPOINTS, p0, np.zeros(3), np.zeros(3), **kw)
    assert res.ok and res.status == "solved_relaxed"
    assert "z altitude floor limit relaxed by 0.9" in res.detail
    # z(0.2 s) <= 1/2 * 4 m/s^2 * (0.2 s)^2 = 0.08 m plus what jerk adds between samples
    assert 0.8 < res.limit_excess <= 1.0
    tr = res.trajectory
    np.testing.assert_allclose(tr.position(TIMES[0]), p0, atol=1e-9)
    assert np.all(tr.position(np.linspace(11.0, 14.0, 31))[:, 2] >= 1.0 - 1e-2)  # above it later


def test_start_over_the_speed_limit():
    """8 m/s east with v_max 6 and a_max 4: no plan can meet the limit at the first samples."""
    v0 = np.array([8.0, 0.0, 0.0])
    kw = {"rho": 1000.0, "v_max": 6.0, "a_max": 4.0, "z_min": 1.0}
    hard = smooth_kw(TIMES, WAYPOINTS, P0, v0, np.zeros(3), soft_limits=False, max_iter=50, **kw)
    assert not hard.ok
    soft = smooth_kw(TIMES, WAYPOINTS, P0, v0, np.zeros(3), **kw)
    assert soft.ok and soft.status == "solved_relaxed"
    assert soft.detail.startswith("x velocity limit relaxed by")
    assert (
        "x velocity limit relaxed by 1.5" in soft.detail.split(";")[0]
        and "segment 0" in soft.detail
    )
    tr = soft.trajectory
    np.testing.assert_allclose(
        tr.velocity(TIMES[0]), v0, atol=1e-9
    )  # still starts from the vehicle
    # the quadratic penalty spreads a little of the excess into later segments, but little
    later = np.linspace(12.0, 14.0, 11)
    assert np.all(np.abs(tr.velocity(later)) <= 6.0 + 1e-2)
    assert 1.0 < soft.limit_excess < 2.0  # 8 -> ~6.4 m/s by the first sample at 4 m/s^2, roughly


def test_soft_limits_match_hard_limits_when_feasible():
    w, kw, hard = constrained_case()
    soft = smooth_kw(TIMES, w, P0, V0, A0, eps_abs=1e-9, **{**kw, "soft_limits": True})
    assert soft.status == "solved" and soft.limit_excess < 1e-3
    # the quadratic penalty gives a binding bound ~3e-4 m/s; the curves differ by about that much
    ts = np.linspace(TIMES[0], TIMES[-1], 81)
    np.testing.assert_allclose(
        soft.trajectory.position(ts), hard.trajectory.position(ts), atol=5e-3
    )
    assert soft.cost == pytest.approx(hard.cost, rel=1e-3)
    free_res = smooth_kw(
        TIMES, WAYPOINTS, P0, V0, A0, rho=500.0, v_max=10.0, a_max=10.0
    )  # nothing binds
    free_hard = smooth_kw(
        TIMES, WAYPOINTS, P0, V0, A0, rho=500.0, v_max=10.0, a_max=10.0, soft_limits=False
    )
    np.testing.assert_allclose(
        free_res.trajectory.coefficients, free_hard.trajectory.coefficients, atol=1e-9
    )


def test_warm_start_gives_the_same_solution():
    w, kw, first = constrained_case()
    later = TIMES + 0.3
    tr = first.trajectory
    p, v, a = tr.position(later[0]), tr.velocity(later[0]), tr.acceleration(later[0])
    cold = smooth_kw(later, w + 0.2, p, v, a, eps_abs=1e-9, **kw)
    warm = smooth_kw(later, w + 0.2, p, v, a, eps_abs=1e-9, warm_start=tr, **kw)
    assert cold.ok and warm.ok
    # both solve to eps_abs = 1e-9; the optimum is unique (strictly convex on the feasible set)
    np.testing.assert_allclose(
        warm.trajectory.coefficients, cold.trajectory.coefficients, atol=1e-5, rtol=1e-5
    )
    assert warm.cost == pytest.approx(cold.cost, rel=1e-7)
    # a previous SmoothResult is accepted too (its trajectory is used)
    warm2 = smooth_kw(later, w + 0.2, p, v, a, eps_abs=1e-9, warm_start=first, **kw)
    np.testing.assert_allclose(
        warm2.trajectory.coefficients, cold.trajectory.coefficients, atol=1e-5, rtol=1e-5
    )


# ---------------------------------------------------------------- PolyTrajectory evaluation


def test_shapes_and_safe_hold_outside_the_time_range():
    tr = smooth_kw(TIMES, WAYPOINTS, P0, V0, A0, rho=1000.0).trajectory
    assert tr.position(11.5).shape == (3,)
    assert tr.velocity(np.array([10.0, 12.0, 13.9])).shape == (3, 3)
    assert tr.t_start == 10.0 and tr.t_end == 14.0
    # before the start: the start state (velocity continues as the vehicle was moving)
    np.testing.assert_allclose(tr.position(9.0), P0, atol=1e-9)
    np.testing.assert_allclose(tr.velocity(9.0), V0, atol=1e-9)
    # after the end: hover at the end point
    end = tr.coefficients[-1].T @ (1.0 ** np.arange(6))
    np.testing.assert_allclose(tr.position(20.0), end, atol=1e-12)
    for f in (tr.velocity, tr.acceleration, tr.jerk):
        np.testing.assert_array_equal(f(np.array([14.5, 100.0])), 0.0)
    # array evaluation equals scalar evaluation
    ts = np.linspace(9.0, 15.0, 37)
    np.testing.assert_allclose(tr.position(ts), np.stack([tr.position(float(t)) for t in ts]))


def test_state_equals_position_velocity_acceleration():
    tr = smooth_kw(TIMES, WAYPOINTS, P0, V0, A0, rho=1000.0).trajectory
    for t in (
        9.0,
        10.0,
        10.37,
        11.0,
        12.999,
        13.5,
        14.0,
        14.2,
        100.0,
    ):  # before, at knots, inside, after
        p, v, a = tr.state(t)
        # the same polynomial rows, summed in another order: equal to rounding
        np.testing.assert_allclose(p, tr.position(t), rtol=1e-14, atol=1e-12)
        np.testing.assert_allclose(v, tr.velocity(t), rtol=1e-14, atol=1e-12)
        np.testing.assert_allclose(a, tr.acceleration(t), rtol=1e-14, atol=1e-12)
    with pytest.raises(InputError, match="not finite"):
        tr.state(float("nan"))


def test_evaluation_matches_hand_polynomial():
    c = np.zeros((2, 6, 3))
    c[0, :, 0] = [1, 2, 3, 4, 5, 6]
    c[1, :, 1] = [0, 0, 0, 1, 0, 0]
    tr = PolyTrajectory(times=np.array([0.0, 1.0, 3.0]), coefficients=c)
    t = 0.4
    assert tr.position(t)[0] == pytest.approx(sum((k + 1) * t**k for k in range(6)))
    assert tr.jerk(t)[0] == pytest.approx(
        sum((k + 1) * factorial(k) / factorial(k - 3) * t ** (k - 3) for k in range(3, 6))
    )
    assert tr.velocity(2.0)[1] == pytest.approx(3.0)  # d/dt (t-1)^3 at t = 2
    assert tr.jerk(2.5)[1] == pytest.approx(6.0)
    np.testing.assert_array_equal(tr.derivative(np.array([0.5, 2.0]), 6), 0.0)  # above the order
    assert tr.derivative(0.4, 5)[0] == pytest.approx(6 * 120.0)
    with pytest.raises(InputError, match="derivative order"):
        tr.derivative(0.4, -1)
    with pytest.raises(InputError, match="NaN"):
        tr.position(np.array([0.0, np.nan]))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"times": np.array([0.0, 1.0, 1.0, 2.0, 3.0])}, "strictly increasing"),
        ({"times": np.array([0.0])}, "expected"),
        ({"waypoints": np.zeros((3, 3))}, r"expected \(4, 3\)"),
        ({"waypoints": np.full((4, 3), np.nan)}, "NaN"),
        ({"p0": np.zeros(2)}, "p0 must be a finite"),
        ({"rho": 0.0}, "rho must be positive"),
        ({"v_max": -1.0}, "v_max_m_s must be positive"),
        ({"a_max": np.array([1.0, 2.0])}, "a_max_m_s2 must be a number"),
        ({"continuity": 5}, "continuity must be in"),
        ({"order": 2}, "order must be >= 3"),
        ({"z_min": float("inf")}, "z_min_m must be finite"),
    ],
)
def test_input_validation(kwargs, match):
    args = {"times": TIMES, "waypoints": WAYPOINTS, "p0": P0, "v0": V0, "a0": A0, "rho": 10.0}
    args.update(kwargs)
    with pytest.raises(InputError, match=match):
        smooth_kw(**args)


def test_params_from_toml_mapping_and_the_cached_smoother():
    params = from_mapping(SmoothingParams, {"rho": 500, "v_max_m_s": 4.0, "samples_per_segment": 3})
    assert params.rho == 500.0 and params.continuity == 4 and params.a_max_m_s2 == 4.0
    a = smooth(TIMES, WAYPOINTS, P0, V0, A0, params)
    b = smooth_kw(
        TIMES,
        WAYPOINTS,
        P0,
        V0,
        A0,
        rho=500.0,
        v_max=4.0,
        a_max=4.0,
        z_min=1.0,
        samples_per_segment=3,
        eps_abs=1e-7,
        max_iter=100,
        soft_limits=True,
        slack_weight=1e8,
    )
    np.testing.assert_allclose(a.trajectory.coefficients, b.trajectory.coefficients)
    cached = SplineSmoother(params)  # the planner's way: later calls reuse the first one's matrices
    for _ in range(2):
        c = cached.smooth(TIMES, WAYPOINTS, P0, V0, A0)
        np.testing.assert_allclose(c.trajectory.coefficients, a.trajectory.coefficients)
    with pytest.raises(InputError, match="continuity"):
        SmoothingParams(continuity=1)
    with pytest.raises(InputError, match="v_max_m_s"):
        SmoothingParams(v_max_m_s=0.0)


def test_build_spline_qp_structure():
    qp = build_spline_qp(
        TIMES,
        WAYPOINTS[:, 0],
        np.array([0.0, 1.0, 0.0]),
        rho=10.0,
        continuity=3,
        samples_per_segment=4,
        v_max=2.0,
        p_min=1.0,
    )
    assert qp.n == 4 * 6
    assert qp.A.shape == (3 + 3 * 4, 24)  # 3 initial conditions + 4 rows (C3) per interior knot
    assert qp.C.shape == (4 * 4 * 2, 24)  # 4 samples x 4 segments x (velocity, position)
    np.testing.assert_array_equal(qp.l[:16], -2.0)  # velocity block first
    np.testing.assert_array_equal(qp.u[:16], 2.0)
    np.testing.assert_array_equal(qp.l[16:], 1.0)  # then the position floor
    assert np.all(np.isinf(qp.u[16:]))
    # rows evaluate what they claim: velocity row 5 is segment 1, sample 2 (tau = 0.5 s)
    c = np.random.default_rng(0).normal(size=24)
    assert qp.C[5] @ c == pytest.approx(seg_deriv(c[6:12], 1, 0.5))
    assert qp.C[16 + 15] @ c == pytest.approx(seg_deriv(c[18:24], 0, 1.0))
    assert qp.A[2] @ c == pytest.approx(2 * c[2])  # x''(t0)
    np.testing.assert_array_equal(qp.b, [0.0, 1.0, 0.0] + [0.0] * 12)
    assert np.all(np.linalg.eigvalsh(qp.H) >= -1e-9)  # convex


def test_compiled_closed_form_matches_the_numpy_products_it_replaced():
    """``_stage_kernels.closed_form`` against the numpy code it replaced on random grids,
    waypoints and start states: coefficients X [w; state], the axes whose samples break a
    limit, the cost and the equality residual; products summed in another order than BLAS,
    so equal to rounding (1e-12 relative), and the same axes flagged."""
    from darhp.planner import _stage_kernels as sk

    rng = np.random.default_rng(61)
    n_bad = n_free = 0
    for trial in range(100):
        params = SmoothingParams(
            v_max_m_s=None if trial % 5 == 0 else float(rng.uniform(1.0, 6.0)),
            a_max_m_s2=None if trial % 7 == 0 else float(rng.uniform(1.0, 5.0)),
        )
        sm = SplineSmoother(params)
        n_seg = int(rng.integers(1, 9))
        t = 100.0 + np.cumsum(np.r_[0.0, rng.uniform(0.3, 1.5, n_seg)])
        gentle = trial % 2 == 0  # a slow walk that breaks no limit
        spread = 0.05 if gentle else 4.0
        w = rng.normal(0, spread, (n_seg, 3)) + np.array([0.0, 0.0, 3.0])
        w[:, 0] += 0.3 * np.arange(1, n_seg + 1) if gentle else 0.0
        state = np.array([rng.normal(0, spread, 3), rng.normal(0, spread, 3), np.zeros(3)])
        state[0, 2] = 3.0
        grid = sm._grid(t)
        st = grid.st
        free, bad, cost, residual = sk.closed_form(
            grid.X,
            w,
            state,
            grid.check_rows,
            grid.n_samples,
            st.H,
            st.E,
            st.A,
            float(st.rho),
            np.inf if params.v_max_m_s is None else params.v_max_m_s,
            np.inf if params.a_max_m_s2 is None else params.a_max_m_s2,
            -np.inf if params.z_min_m is None else params.z_min_m,
        )
        ref = grid.X @ np.concatenate([w, state])
        scale = max(1.0, float(np.abs(ref).max()))
        np.testing.assert_allclose(free, ref, rtol=0, atol=1e-12 * scale)
        vals = grid.check_rows @ ref
        m = grid.n_samples
        ref_bad = [False, False, False]
        for k in range(3):
            if params.v_max_m_s is not None and np.abs(vals[:m, k]).max() > params.v_max_m_s:
                ref_bad[k] = True
            if (
                params.a_max_m_s2 is not None
                and np.abs(vals[m : 2 * m, k]).max() > params.a_max_m_s2
            ):
                ref_bad[k] = True
        if params.z_min_m is not None and vals[2 * m :, 2].min() < params.z_min_m:
            ref_bad[2] = True
        assert bad.tolist() == ref_bad
        ref_cost = sm._cost(grid, ref, w)
        assert cost == pytest.approx(ref_cost, rel=1e-12, abs=1e-9)
        r = st.A @ ref
        r[:3] -= state
        assert residual == pytest.approx(float(np.abs(r).max()), abs=1e-9 * scale)
        n_bad += int(any(ref_bad))
        n_free += int(not any(ref_bad))
    assert n_bad > 20 and n_free > 10


def test_the_trusted_entry_equals_the_checked_one():
    """``smooth_trusted`` (the planner's own inputs, not re-validated) gives what ``smooth``
    gives, closed form and binding limits alike, and leaves the caller's waypoints alone."""
    rng = np.random.default_rng(5)
    sm = SplineSmoother(SmoothingParams(v_max_m_s=3.0, a_max_m_s2=2.5))
    methods = set()
    for k in range(20):
        spread = 0.5 if k % 2 else 3.0  # slow chases: the closed form; fast: limits bind
        w = np.cumsum(rng.uniform(-spread, spread, (4, 3)), axis=0) + np.array([0.0, 0.0, 4.0])
        v0 = rng.normal(0, 1.5 if spread > 1 else 0.2, 3)
        want = sm.smooth(TIMES, w, P0, v0, A0)
        w_ro = w.copy()
        w_ro.setflags(write=False)  # as the DAG's points are
        got = sm.smooth_trusted(TIMES, w_ro, np.array([P0, v0, A0]))
        methods.add(got.method)
        assert (got.status, got.method, got.cost) == (want.status, want.method, want.cost)
        np.testing.assert_array_equal(got.trajectory.coefficients, want.trajectory.coefficients)
    assert {"closed_form", "active_set"} <= methods
