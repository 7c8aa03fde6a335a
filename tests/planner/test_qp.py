"""planner.qp: the ProxSuite adapter on tiny QPs with analytic answers."""

from __future__ import annotations

import numpy as np
import pytest

from darhp.planner.errors import InputError
from darhp.planner.qp import QpProblem, solve_qp

# min (x0 - 1)^2 + (x1 - 2)^2  ==  1/2 x^T (2I) x + (-2, -4) x + 5
H = 2.0 * np.eye(2)
G = np.array([-2.0, -4.0])
NO_EQ = (np.zeros((0, 2)), np.zeros(0))
NO_IN = (np.zeros((0, 2)), np.zeros(0), np.zeros(0))


def problem(A=None, b=None, C=None, l=None, u=None):  # noqa: E741
    A_, b_ = NO_EQ if A is None else (np.asarray(A, float), np.asarray(b, float))
    C_, l_, u_ = (
        NO_IN if C is None else (np.asarray(C, float), np.asarray(l, float), np.asarray(u, float))
    )
    return QpProblem(H=H, g=G, A=A_, b=b_, C=C_, l=l_, u=u_)


def test_unconstrained_minimum():
    sol = solve_qp(problem(), eps_abs=1e-10)
    assert sol.ok and sol.status == "solved"
    np.testing.assert_allclose(sol.x, [1.0, 2.0], atol=1e-9)
    assert sol.objective == pytest.approx(-5.0, abs=1e-9)  # 1/2 x^T H x + g^T x at the minimum


def test_equality_constrained_projection():
    # on the line x0 + x1 = 1 the closest point to (1, 2) is (0, 1); KKT: Hx + g + A^T y = 0 -> y = 2
    sol = solve_qp(problem(A=[[1.0, 1.0]], b=[1.0]), eps_abs=1e-10)
    assert sol.ok
    np.testing.assert_allclose(sol.x, [0.0, 1.0], atol=1e-8)
    np.testing.assert_allclose(sol.y, [2.0], atol=1e-7)
    assert sol.primal_residual < 1e-8


def test_active_and_inactive_inequalities():
    # x0 <= 0.5 (active), x1 >= 2.5 (active), x0 + x1 <= 10 (inactive)
    C = [[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]
    sol = solve_qp(problem(C=C, l=[-np.inf, 2.5, -np.inf], u=[0.5, np.inf, 10.0]), eps_abs=1e-10)
    assert sol.ok
    np.testing.assert_allclose(sol.x, [0.5, 2.5], atol=1e-7)
    # multipliers: H x + g + C^T z = 0 -> z = (1, -1, 0) (ProxQP's sign: + on upper, - on lower)
    np.testing.assert_allclose(sol.z, [1.0, -1.0, 0.0], atol=1e-6)


def test_warm_start_reaches_the_same_answer():
    p = problem(A=[[1.0, 1.0]], b=[1.0], C=[[1.0, 0.0]], l=[-np.inf], u=[-0.5])
    cold = solve_qp(p, eps_abs=1e-10)
    warm = solve_qp(p, x0=np.array([3.0, -7.0]), eps_abs=1e-10)
    assert cold.ok and warm.ok
    # analytic: x0 = -0.5, x1 = 1.5
    np.testing.assert_allclose(cold.x, [-0.5, 1.5], atol=1e-7)
    np.testing.assert_allclose(warm.x, cold.x, atol=1e-7)
    with pytest.raises(InputError, match="warm start"):
        solve_qp(p, x0=np.zeros(3))


def test_infeasible_problem_is_reported_not_ok():
    # x0 >= 1 and x0 <= 0.9 cannot both hold
    p = problem(C=[[1.0, 0.0], [1.0, 0.0]], l=[1.0, -np.inf], u=[np.inf, 0.9])
    sol = solve_qp(p, max_iter=200)
    assert not sol.ok
    # ProxQP's infeasibility detection is weak: it may instead stop at max_iter
    assert sol.status in ("primal_infeasible", "max_iter_reached")
    assert sol.primal_residual > 0.01


def test_unbounded_problem_is_not_ok():
    p = QpProblem(
        H=np.zeros((1, 1)),
        g=np.array([1.0]),
        A=np.zeros((0, 1)),
        b=np.zeros(0),
        C=np.zeros((0, 1)),
        l=np.zeros(0),
        u=np.zeros(0),
    )
    sol = solve_qp(p, max_iter=200)
    assert not sol.ok
    assert sol.status in ("dual_infeasible", "max_iter_reached", "non_finite")


def test_iteration_cap_is_reported():
    p = problem(C=[[1.0, 0.0], [0.0, 1.0]], l=[-np.inf, 2.5], u=[0.5, np.inf])
    sol = solve_qp(p, max_iter=1, eps_abs=1e-12)
    assert sol.status == "max_iter_reached" and not sol.ok


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"H": np.eye(3)}, r"H has shape \(3, 3\)"),
        ({"H": np.array([[1.0, 1.0], [0.0, 1.0]])}, "not symmetric"),
        ({"g": np.array([np.nan, 0.0])}, "g contains NaN"),
        ({"A": np.zeros((1, 2))}, r"A has shape \(1, 2\); expected \(0, 2\)"),
        ({"l": np.array([np.nan]), "u": np.array([1.0]), "C": np.zeros((1, 2))}, "NaN"),
        ({"l": np.array([2.0]), "u": np.array([1.0]), "C": np.zeros((1, 2))}, "l > u"),
        ({"g": np.zeros((2, 1))}, "expected 1-D"),
    ],
)
def test_problem_validation(kwargs, match):
    args = {
        "H": H,
        "g": G,
        "A": NO_EQ[0],
        "b": NO_EQ[1],
        "C": NO_IN[0],
        "l": NO_IN[1],
        "u": NO_IN[2],
    }
    args.update(kwargs)
    with pytest.raises(InputError, match=match):
        QpProblem(**args)


def test_problem_arrays_are_read_only():
    p = problem()
    with pytest.raises(ValueError):
        p.H[0, 0] = 5.0


def test_compiled_solution_check_equals_the_problem_formulas():
    """``_sk.qp_check`` (DenseQpSolver's violation and objective in one compiled pass)
    against ``QpProblem.violation`` / ``objective`` on random problems with infinite bounds,
    empty constraint blocks and non-finite points: equal to rounding."""
    from darhp.planner import _stage_kernels as sk

    rng = np.random.default_rng(12)
    for trial in range(200):
        n = int(rng.integers(1, 12))
        n_eq = int(rng.integers(0, 4)) if trial % 5 else 0
        n_in = int(rng.integers(0, 10)) if trial % 7 else 0
        m = rng.normal(size=(n, n))
        lo = rng.normal(size=n_in) - 1.0
        up = lo + rng.uniform(0, 3, n_in)
        lo[rng.random(n_in) < 0.3] = -np.inf
        up[rng.random(n_in) < 0.3] = np.inf
        p = QpProblem(
            H=m @ m.T + np.eye(n),
            g=rng.normal(size=n),
            A=rng.normal(size=(n_eq, n)),
            b=rng.normal(size=n_eq),
            C=rng.normal(size=(n_in, n)),
            l=lo,
            u=up,
        )
        x = rng.normal(size=n) * 3
        finite, viol, obj = sk.qp_check(p.H, p.g, p.A, p.b, p.C, p.l, p.u, x)
        assert finite
        assert viol == pytest.approx(p.violation(x), rel=1e-12, abs=1e-12)
        assert obj == pytest.approx(p.objective(x), rel=1e-12, abs=1e-12)
        x[int(rng.integers(n))] = np.nan if trial % 2 else np.inf
        finite, viol, obj = sk.qp_check(p.H, p.g, p.A, p.b, p.C, p.l, p.u, x)
        assert not finite and viol == np.inf and np.isnan(obj)


def test_dense_solver_unchecked_solve_equals_the_checked_one():
    """``DenseQpSolver.solve(checked=False)`` (the smoother's call) returns the checked call's
    solution, status and residuals, and the checked call still refuses bad vectors. To
    rounding, not bit for bit: two ProxQP instances given the same problem differ in the last
    bits now and then (as two processes do), whichever call checks the vectors."""
    from darhp.planner.qp import DenseQpSolver

    rng = np.random.default_rng(3)
    n, n_eq, n_in = 8, 2, 12
    m = rng.normal(size=(n, n))
    H, A, C = m @ m.T + np.eye(n), rng.normal(size=(n_eq, n)), rng.normal(size=(n_in, n))
    lo, up = -np.ones(n_in), np.ones(n_in)
    a, b = DenseQpSolver(H, A, C, lo, up), DenseQpSolver(H, A, C, lo, up)
    for _ in range(20):
        g, rhs, x0 = rng.normal(size=n) * 3, rng.normal(size=n_eq) * 0.3, rng.normal(size=n)
        for start in (None, x0):
            s1 = a.solve(g, rhs, start)
            s2 = b.solve(g, rhs, start, checked=False)
            assert s1.status == s2.status == "solved"
            np.testing.assert_allclose(s1.x, s2.x, rtol=0, atol=1e-12)
            assert s2.primal_residual == pytest.approx(s1.primal_residual, abs=1e-12)
            assert s2.objective == pytest.approx(s1.objective, rel=1e-12, abs=1e-12)
            p = QpProblem(H=H, g=g, A=A, b=rhs, C=C, l=lo, u=up)
            assert s1.primal_residual == pytest.approx(p.violation(s1.x), rel=1e-9, abs=1e-12)
            assert s1.objective == pytest.approx(p.objective(s1.x), rel=1e-12, abs=1e-12)
    with pytest.raises(InputError):
        a.solve(np.full(n, np.nan), rhs)


def test_compiled_spline_cost_equals_the_numpy_formula():
    """``_sk.spline_cost`` (``SplineSmoother._cost``) against its numpy formula on random
    coefficients, to rounding."""
    from darhp.planner import _stage_kernels as sk

    rng = np.random.default_rng(9)
    for _ in range(100):
        n, n_w = int(rng.integers(6, 30)), int(rng.integers(1, 6))
        m = rng.normal(size=(n, n))
        h, e = m @ m.T, rng.normal(size=(n_w, n))
        c, w, rho = rng.normal(size=(n, 3)), rng.normal(size=(n_w, 3)), float(rng.uniform(1, 1e3))
        want = (
            0.5 * float((c * (h @ c)).sum())
            - 2.0 * rho * float((w * (e @ c)).sum())
            + rho * float((w * w).sum())
        )
        assert sk.spline_cost(h, e, c, w, rho) == pytest.approx(want, rel=1e-11, abs=1e-9)
