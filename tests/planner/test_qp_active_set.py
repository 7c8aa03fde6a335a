"""planner.qp.ActiveSetSolver: the exact equality-only solve of the smoother's binding QPs,
against an independent KKT solve, ProxSuite and the optimality conditions themselves."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.polynomial import polynomial as P

from darhp.planner import smoothing
from darhp.planner.qp import ActiveSetSolver, _peaks, solve_qp
from darhp.planner.smoothing import SmoothingParams, SplineSmoother, build_spline_qp, smooth

from .test_smoothing import A0, P0, TIMES, independent_kkt

RHO = 1000.0
S = 5  # samples per segment


def closed_form(qp):
    """The equality-only optimum (slacks 0), solved on its own."""
    n, m = qp.n, qp.A.shape[0]
    kkt = np.block([[qp.H, qp.A.T], [qp.A, np.zeros((m, m))]])
    return np.linalg.solve(kkt, np.concatenate([-qp.g, qp.b]))[:n]


def binding_problems(rng, count, *, soft):
    """Random chases whose closed form breaks the speed / acceleration limit or the floor:
    (waypoints, start state, v_max, a_max, p_min, QpProblem) for one axis each."""
    out = []
    while len(out) < count:
        w = np.cumsum(rng.uniform(-2.0, 2.0, 4)) + 3.0
        state = np.array([3.0, rng.uniform(-2, 2), rng.uniform(-1, 1)])
        p_min = 1.5 if rng.random() < 0.5 else None
        qp = build_spline_qp(
            TIMES,
            w,
            state,
            rho=RHO,
            samples_per_segment=S,
            v_max=3.0,
            a_max=2.5,
            p_min=p_min,
            slack_weight=1e8 if soft else None,
        )
        if qp.violation(closed_form(qp)) > 1e-6:
            out.append((w, state, p_min, qp))
    return out


def independent_bound_rows(p_min, soft):
    """The limit rows rebuilt with numpy.polynomial (as ``independent_kkt`` builds its rows),
    in the QP's row order: list of (row over coefficients and slacks, lower, upper)."""
    n_seg, K = len(TIMES) - 1, 6
    n_c = n_seg * K
    kinds = [(d, lim) for d, lim in ((1, 3.0), (2, 2.5), (0, p_min)) if lim is not None]
    n = n_c + (len(kinds) * n_seg if soft else 0)
    inf = np.inf
    rows = []
    for j, (d, lim) in enumerate(kinds):
        if d == 0:
            blocks = [(+1.0, lim, inf)]  # x + s >= p_min
        elif soft:
            blocks = [(-1.0, -inf, lim), (+1.0, -lim, inf)]  # x' - s <= v, x' + s >= -v
        else:
            blocks = [(0.0, -lim, lim)]
        for slack_sign, lo, up in blocks:
            for i in range(n_seg):
                T = TIMES[i + 1] - TIMES[i]
                for s in range(1, S + 1):
                    r = np.zeros(n)
                    r[i * K : (i + 1) * K] = [
                        P.polyval(T * s / S, P.polyder(np.eye(K)[k], d)) for k in range(K)
                    ]
                    if soft:
                        r[n_c + j * n_seg + i] = slack_sign
                    rows.append((r, lo, up))
    return rows


def independent_reference(w, state, p_min, qp, z):
    """The constrained optimum from an independent KKT solve: the min-jerk KKT system built
    as ``independent_kkt`` builds it (Gauss-Legendre Gram matrix, numpy.polynomial rows), the
    slack penalty, and the rows that ``z`` marks active as equalities at their bound."""
    soft = qp.n > 24
    rows = independent_bound_rows(p_min, soft)
    assert len(rows) == qp.C.shape[0]
    act = np.flatnonzero(np.abs(z) > 1e-9 * max(1.0, np.abs(z).max()))
    Hc, gc, Aeq, beq = _independent_blocks(w, state)
    n, n_c = qp.n, 24
    H = np.zeros((n, n))
    H[:n_c, :n_c] = Hc
    H[n_c:, n_c:] = 2e8 * np.eye(n - n_c)
    g = np.zeros(n)
    g[:n_c] = gc
    A = np.hstack([Aeq, np.zeros((Aeq.shape[0], n - n_c))])
    # the blocks are independent_kkt's: without active rows they give its answer
    m0 = Aeq.shape[0]
    c0 = np.linalg.solve(np.block([[Hc, Aeq.T], [Aeq, np.zeros((m0, m0))]]), np.r_[-gc, beq])
    np.testing.assert_allclose(
        c0[:n_c], independent_kkt(TIMES, w, state, RHO, 4)[0].reshape(-1), rtol=1e-12, atol=1e-9
    )
    M = np.vstack([A] + [rows[j][0][None, :] for j in act])
    rhs = np.concatenate([beq, [rows[j][2] if z[j] > 0 else rows[j][1] for j in act]])
    m = M.shape[0]
    sol = np.linalg.solve(np.block([[H, M.T], [M, np.zeros((m, m))]]), np.concatenate([-g, rhs]))
    return sol[:n]


def _independent_blocks(w, state):
    """(H, g, A, b) of one axis over the 24 coefficients, built as independent_kkt builds them
    (its KKT matrix is [2 Hm, A^T; A, 0] with g = 2 g_m)."""
    from numpy.polynomial import legendre

    K, n_seg = 6, 4
    n = n_seg * K
    Hm = np.zeros((n, n))
    g = np.zeros(n)
    nodes, wts = legendre.leggauss(8)
    for i in range(n_seg):
        T = TIMES[i + 1] - TIMES[i]
        tau = (nodes + 1) * T / 2
        B = np.stack([P.polyval(tau, P.polyder(np.eye(K)[k], 3)) for k in range(K)])
        Hm[i * K : (i + 1) * K, i * K : (i + 1) * K] += (B * wts * T / 2) @ B.T
        e = np.array([T**k for k in range(K)])
        Hm[i * K : (i + 1) * K, i * K : (i + 1) * K] += RHO * np.outer(e, e)
        g[i * K : (i + 1) * K] += -RHO * w[i] * e
    rows, rhs = [], []
    for d in range(3):
        r = np.zeros(n)
        r[:K] = [P.polyval(0.0, P.polyder(np.eye(K)[k], d)) for k in range(K)]
        rows.append(r)
        rhs.append(state[d])
    for i in range(1, n_seg):
        T = TIMES[i] - TIMES[i - 1]
        for d in range(5):
            r = np.zeros(n)
            r[(i - 1) * K : i * K] = [P.polyval(T, P.polyder(np.eye(K)[k], d)) for k in range(K)]
            r[i * K : (i + 1) * K] = [-P.polyval(0.0, P.polyder(np.eye(K)[k], d)) for k in range(K)]
            rows.append(r)
            rhs.append(0.0)
    return 2 * Hm, 2 * g, np.array(rows), np.array(rhs)


def assert_kkt_optimal(qp, sol, tol=1e-9):
    """The optimality conditions of the full inequality QP, checked from scratch."""
    x, y, z = np.asarray(sol.x), np.asarray(sol.y), np.asarray(sol.z)
    assert qp.violation(x) <= tol
    grad = qp.H @ x + qp.g
    stat = grad + qp.A.T @ y + qp.C.T @ z
    assert np.abs(stat).max() <= 1e-6 * max(1.0, np.abs(grad).max())
    cx = qp.C @ x
    scale = max(1.0, np.abs(z).max())
    # complementarity with ProxQP's signs: z > 0 only at an upper bound, z < 0 at a lower one
    assert np.all(np.abs(cx - qp.u)[z > 1e-9 * scale] <= tol)
    assert np.all(np.abs(cx - qp.l)[z < -1e-9 * scale] <= tol)


@pytest.mark.parametrize("soft", [True, False])
def test_random_binding_problems_equal_the_independent_kkt_solve(soft):
    rng = np.random.default_rng(11 if soft else 12)
    solved = 0
    for w, state, p_min, qp in binding_problems(rng, 25, soft=soft):
        sol = ActiveSetSolver(qp.H, qp.A, qp.C, qp.l, qp.u).solve(
            np.array(qp.g), np.array(qp.b), closed_form(qp)
        )
        prox = solve_qp(qp, eps_abs=1e-7, eps_rel=0.0, max_iter=200)
        if sol is None:  # not verified: the smoother runs ProxQP (counted below)
            continue
        solved += 1
        assert sol.ok and sol.status == "solved"
        assert_kkt_optimal(qp, sol)
        x_ref = independent_reference(w, state, p_min, qp, np.asarray(sol.z))
        # 1e-9 relative to the coefficients' size (up to ~1e2 for tau^0): both are exact KKT
        # solves of the same active set, built independently
        np.testing.assert_allclose(sol.x, x_ref, rtol=0, atol=1e-9 * max(1.0, np.abs(x_ref).max()))
        # at least as good as ProxSuite: no larger violation, and no worse objective beyond
        # what ProxSuite's own violation buys (weak duality: f(x) >= f* - sum |z_j| viol(x))
        if prox.ok:
            assert sol.primal_residual <= max(prox.primal_residual, 1e-9)
            gain = np.abs(sol.z).sum() * prox.primal_residual
            assert sol.objective <= prox.objective + gain + 1e-9 * max(1.0, abs(prox.objective))
    # it answers about half of these random binding problems itself (and 3 in 4 of the
    # planner's recorded ones, see darhp bench qp); the rest go to ProxQP
    assert solved >= 10


def test_peaks_keep_the_most_violated_row_of_each_run():
    above = np.array([0, 1, 1, 1, 0, 0, 0, 1, 0, 0], bool)
    below = np.array([0, 0, 0, 0, 1, 1, 0, 0, 0, 1], bool)
    over = np.array([0, 0.1, 0.3, 0.2, 0, 0, 0, 0.5, 0, 0])
    under = np.array([0, 0, 0, 0, 0.2, 0.4, 0, 0, 0, 0.1])
    np.testing.assert_array_equal(_peaks(above, below, over, under), [2, 5, 7, 9])
    none = np.zeros(10, bool)
    assert _peaks(none, none, over, under).size == 0


def _first_guess(qp, x_start):
    cx = qp.C @ x_start
    above, below = cx > qp.u + 1e-9, cx < qp.l - 1e-9
    return set(_peaks(above, below, cx - qp.u, qp.l - cx).tolist())


def test_a_wrong_first_guess_is_corrected_and_still_verifies():
    """A row of the first guess is not active at the optimum (its multiplier came out with
    the wrong sign and it was dropped): the answer still verifies and equals ProxSuite's."""
    rng = np.random.default_rng(21)
    found = 0
    for *_, qp in binding_problems(rng, 40, soft=True):
        x_cf = closed_form(qp)
        sol = ActiveSetSolver(qp.H, qp.A, qp.C, qp.l, qp.u).solve(
            np.array(qp.g), np.array(qp.b), x_cf
        )
        if sol is None:
            continue
        final = set(np.flatnonzero(np.asarray(sol.z) != 0).tolist())
        if _first_guess(qp, x_cf) <= final:
            continue
        found += 1
        assert sol.iterations >= 2
        assert_kkt_optimal(qp, sol)
        ref = solve_qp(qp, eps_abs=1e-10, eps_rel=1e-12, max_iter=2000, max_iter_in=200)
        assert ref.ok
        np.testing.assert_allclose(sol.x[:24], ref.x[:24], atol=1e-5)
        assert sol.objective <= ref.objective + 1e-9 * max(1.0, abs(ref.objective))
    assert found >= 1


def chases(params, count, seed):
    """Smoother calls on random fast chases: (waypoints, v0, result)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        steps = rng.uniform(0.5, 3.5, (4, 3)) * np.array([1.0, 0.3, 0.0])
        w = np.cumsum(steps, axis=0) + np.array([0.0, 0.0, 3.0])
        v0 = np.array([rng.uniform(0.0, 4.0), rng.uniform(-1.0, 1.0), 0.0])
        out.append((w, v0, SplineSmoother(params).smooth(TIMES, w, P0, v0, A0)))
    return out


PARAMS = SmoothingParams(v_max_m_s=3.0, a_max_m_s2=2.5, z_min_m=1.0)


def test_one_round_cap_falls_back_to_proxsuite(monkeypatch):
    """When the active-set rounds run out (and the dual method is off) the smoother runs
    ProxQP, unchanged: the same plan as ProxQP gives, method "qp"; with the rounds it needs,
    "active_set" and the same plan."""
    multi = [c for c in chases(PARAMS, 30, 31) if c[2].method == "active_set"]
    multi = [c for c in multi if c[2].iterations >= 2]  # rounds summed over the axes
    assert multi
    monkeypatch.setattr(smoothing, "_ACTIVE_SET_ROUNDS", 1)
    monkeypatch.setattr(smoothing, "_ACTIVE_SET_DUAL_STEPS", 0)
    fell_back = 0
    for w, v0, full in multi:
        capped = SplineSmoother(PARAMS).smooth(TIMES, w, P0, v0, A0)
        assert capped.ok and capped.status == full.status
        if capped.method == "active_set":  # every binding axis verified in one round
            continue
        fell_back += 1
        assert capped.method == "qp"
        np.testing.assert_allclose(
            capped.trajectory.coefficients, full.trajectory.coefficients, atol=1e-5
        )
        # ProxQP's answer (to eps_abs 1e-7) differs from the exact one by its tolerance
        assert capped.cost == pytest.approx(full.cost, rel=1e-6)
        assert full.primal_residual <= max(capped.primal_residual, 1e-9)
    assert fell_back >= 1


def test_smoother_reports_the_path_and_keeps_soft_limit_semantics():
    """Binding but feasible chases: the path is reported; "active_set" ones are "solved"
    with no limit widened, or "solved_relaxed" with the excess reported (the dual method
    answers starts that need a slack), and equal a tight ProxQP solve of the axis QPs; a
    start over the speed limit still gets a plan, "solved_relaxed" with the excess
    reported."""
    runs = chases(PARAMS, 30, 41)
    methods = {r.method for _, _, r in runs}
    assert methods <= {"closed_form", "active_set", "qp"} and "active_set" in methods
    state_rest = np.stack([P0, np.zeros(3), A0])
    for w, v0, res in runs:
        assert res.ok
        if res.method != "active_set":
            continue
        if res.status == "solved":
            assert res.limit_excess == 0.0 and res.detail == "solved"
        else:
            assert res.status == "solved_relaxed" and res.limit_excess > 0.0
            assert "relaxed" in res.detail
        state = state_rest.copy()
        state[1] = v0
        for k in range(3):
            qp = build_spline_qp(
                TIMES,
                w[:, k],
                state[:, k],
                rho=PARAMS.rho,
                v_max=3.0,
                a_max=2.5,
                p_min=1.0 if k == 2 else None,
                slack_weight=PARAMS.slack_weight,
            )
            ref = solve_qp(qp, eps_abs=1e-10, eps_rel=1e-12, max_iter=2000, max_iter_in=200)
            assert ref.ok
            np.testing.assert_allclose(
                res.trajectory.coefficients[:, :, k].reshape(-1), ref.x[:24], atol=1e-5
            )
    w = np.array([[3.0, 0.0, 3.0], [6.5, 0.5, 3.0], [9.0, 1.0, 3.0], [11.0, 1.0, 3.0]])
    fast = smooth(TIMES, w, P0, np.array([6.0, 0.0, 0.0]), A0, PARAMS)
    assert fast.ok and fast.status == "solved_relaxed" and fast.limit_excess > 0.5
    assert "velocity limit relaxed" in fast.detail


def test_compiled_peak_rows_equal_the_numpy_rule():
    from darhp.planner import _stage_kernels as sk

    rng = np.random.default_rng(5)
    for _ in range(200):
        m = int(rng.integers(1, 40))
        cx = rng.normal(0, 2, m)
        lo = np.where(rng.random(m) < 0.5, -1.0, -np.inf)
        up = np.where(np.isinf(lo), 1.0, np.where(rng.random(m) < 0.5, 1.0, np.inf))
        skip = rng.random(m) < 0.2
        rows, side = np.empty(m, np.int64), np.empty(m, np.int64)
        k = sk._peak_rows(cx, lo, up, 1e-9, skip, rows, side)
        above, below = (cx > up + 1e-9) & ~skip, (cx < lo - 1e-9) & ~skip
        ref = _peaks(above, below, cx - up, lo - cx)
        np.testing.assert_array_equal(rows[:k], ref)
        np.testing.assert_array_equal(side[:k], np.where(above[ref], 1, -1))


def test_the_fused_solve_equals_the_rounds_and_the_numpy_check():
    """``_sk.active_set_solve`` (rounds, answer and check in one compiled call) against
    ``_sk.active_set_rounds`` followed by the answer and the KKT check in numpy, on random
    binding problems, soft and hard: the same verdict, and x, y, z to rounding."""
    from darhp.planner import _stage_kernels as sk
    from darhp.planner.qp import STATIONARITY_TOL

    rng = np.random.default_rng(31)
    verdicts = {True: 0, False: 0}
    for soft in (True, False):
        for *_, qp in binding_problems(rng, 15, soft=soft):
            s = ActiveSetSolver(qp.H, qp.A, qp.C, qp.l, qp.u)
            g, b, x0 = np.array(qp.g), np.array(qp.b), closed_form(qp)
            args = (s._C, s._l, s._u, s._S, x0, s.max_rounds, s.primal_tol, s.dual_tol)
            code, _, rows, _, zw, k = sk.active_set_rounds(*args)
            got = sk.active_set_solve(
                s._H, s._A, *args[:4], s._G, s._Y, x0, g, b, *args[5:], STATIONARITY_TOL, 0
            )
            if code != 0:
                assert got[0] == code
                verdicts[False] += 1
                continue
            n, work = qp.n, rows[:k]
            x = x0 - s._G[:n, work] @ zw[:k]
            y = s._Y @ np.concatenate([-g, b]) - s._G[n:, work] @ zw[:k]
            z = np.zeros(len(qp.l))
            z[work] = zw[:k]
            grad = qp.H @ x + g
            stat = grad + qp.A.T @ y + qp.C.T @ z
            ok = qp.violation(x) <= s.primal_tol and np.abs(stat).max() <= STATIONARITY_TOL * max(
                1.0, np.abs(grad).max()
            )
            assert (got[0] == 0) == ok
            verdicts[ok] += 1
            scale = max(1.0, np.abs(x).max())
            np.testing.assert_allclose(got[2], x, rtol=0, atol=1e-12 * scale)
            np.testing.assert_allclose(got[3], y, rtol=0, atol=1e-9 * max(1.0, np.abs(y).max()))
            np.testing.assert_array_equal(got[4], z)
            assert abs(got[5] - qp.violation(x)) <= 1e-12 * scale
    assert verdicts[True] >= 5 and verdicts[False] >= 1


@pytest.mark.parametrize("soft", [True, False])
def test_the_dual_method_answers_where_the_rounds_cycle(soft):
    """Where the rounds cycle or run out (``max_dual_steps=0`` gives None), Goldfarb and
    Idnani's dual method answers: the full problem's optimality conditions hold from scratch,
    the answer equals the independent KKT solve of its active set, and ProxSuite at tight
    tolerances finds no better objective."""
    rng = np.random.default_rng(41 if soft else 42)
    covered = 0
    for w, state, p_min, qp in binding_problems(rng, 60, soft=soft):
        x_cf = closed_form(qp)
        g, b = np.array(qp.g), np.array(qp.b)
        if ActiveSetSolver(qp.H, qp.A, qp.C, qp.l, qp.u, max_dual_steps=0).solve(g, b, x_cf):
            continue  # the rounds answer it: covered by the tests above
        sol = ActiveSetSolver(qp.H, qp.A, qp.C, qp.l, qp.u).solve(g, b, x_cf)
        if sol is None:
            continue
        covered += 1
        assert_kkt_optimal(qp, sol)
        x_ref = independent_reference(w, state, p_min, qp, np.asarray(sol.z))
        np.testing.assert_allclose(sol.x, x_ref, rtol=0, atol=1e-9 * max(1.0, np.abs(x_ref).max()))
        ref = solve_qp(qp, eps_abs=1e-10, eps_rel=1e-12, max_iter=2000, max_iter_in=200)
        if ref.ok:
            gain = np.abs(sol.z).sum() * ref.primal_residual
            assert sol.objective <= ref.objective + gain + 1e-9 * max(1.0, abs(ref.objective))
    assert covered >= 3


def test_the_joint_solver_from_the_axes_equals_one_built_from_scratch():
    """``ActiveSetSolver.joint`` (the 3-axis problem with coupling rows, assembled from the
    axes' own range-space matrices) against the solver built from the stacked matrices
    directly; and its answers on half-space problems satisfy the full problem's optimality
    conditions and match a tight ProxSuite solve."""
    from darhp.planner.qp import QpProblem
    from darhp.planner.trajectory import derivative_rows

    rng = np.random.default_rng(51)
    grid = smoothing._Grid(np.diff(TIMES), PARAMS)
    parts = [grid.active_set(k) for k in range(3)]
    H, A, C_lim, l_lim, u_lim, offsets = grid.joint_blocks()
    n = H.shape[0]
    solved = 0
    for trial in range(12):
        h = int(rng.integers(1, 5))
        C_hs = np.zeros((h, n))
        for j in range(h):
            seg = int(rng.integers(0, 4))
            row = derivative_rows(5, 0, float(rng.uniform(0, 1.0)))
            normal = rng.normal(size=3)
            normal /= np.linalg.norm(normal)
            for k in range(3):
                C_hs[j, offsets[k] + seg * 6 : offsets[k] + (seg + 1) * 6] = normal[k] * row
        l_hs, u_hs = rng.uniform(-1.0, 3.0, h), np.full(h, np.inf)
        joint = ActiveSetSolver.joint(parts, C_hs, l_hs, u_hs)
        if trial < 3:
            full = ActiveSetSolver(
                H, A, np.vstack([C_lim, C_hs]), np.r_[l_lim, l_hs], np.r_[u_lim, u_hs]
            )
            for name in ("_H", "_A", "_C", "_l", "_u"):
                np.testing.assert_array_equal(getattr(joint, name), getattr(full, name))
            for name in ("_G", "_S", "_Y"):
                want = getattr(full, name)
                np.testing.assert_allclose(
                    getattr(joint, name), want, rtol=0, atol=1e-9 * np.abs(want).max()
                )
        w = np.cumsum(rng.uniform(-2.0, 2.0, (4, 3)), axis=0) + np.array([0.0, 0.0, 3.0])
        state = np.stack([P0, rng.normal(0, 1.0, 3), A0])
        g = np.zeros(n)
        b = np.zeros(A.shape[0])
        x_eq = np.zeros(n)
        r = 0
        for k, tpl in enumerate(grid.axes):
            gk, bk = smoothing._linear_terms(grid.st, tpl.n, w[:, k], state[:, k], tpl.A.shape[0])
            g[offsets[k] : offsets[k + 1]] = gk
            b[r : r + len(bk)] = bk
            r += len(bk)
        qp = QpProblem(
            H=H,
            g=g,
            A=A,
            b=b,
            C=np.vstack([C_lim, C_hs]),
            l=np.r_[l_lim, l_hs],
            u=np.r_[u_lim, u_hs],
        )
        x_eq = closed_form(qp)
        sol = joint.solve(g, b, x_eq)
        if sol is None:  # ProxQP then (some of these random planes are infeasible)
            continue
        solved += 1
        assert_kkt_optimal(qp, sol)
        ref = solve_qp(qp, eps_abs=1e-10, eps_rel=1e-12, max_iter=4000, max_iter_in=200)
        if ref.ok:
            gain = np.abs(sol.z).sum() * ref.primal_residual
            assert sol.objective <= ref.objective + gain + 1e-9 * max(1.0, abs(ref.objective))
            np.testing.assert_allclose(sol.x[:24], ref.x[:24], atol=1e-5)
    assert solved >= 5  # 6 of 12 here; 10 of 11 of the planner's recorded repairs
