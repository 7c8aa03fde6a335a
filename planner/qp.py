"""The one adapter to ProxSuite's dense ProxQP solver.

Problem form (ProxQP's)::

    minimise    1/2 x^T H x + g^T x
    subject to  A x = b,   l <= C x <= u

:func:`solve_qp` maps ProxSuite's ``QPSolverOutput`` to plain status strings (see
:data:`STATUS_NAMES`) and reports ``ok`` only for a solved problem with a finite solution,
so a failed solve is never mistaken for a trajectory. :class:`DenseQpSolver` keeps one ProxQP
object between solves of problems that differ only in ``g`` and ``b`` (the smoother's case:
the matrices depend on the knot durations and limits, the vectors on the waypoints and the
start state), so the matrices are copied, equilibrated and checked once. Note that ProxQP's infeasibility
detection is weak on some infeasible problems: it then runs to ``max_iter`` and reports
``"max_iter_reached"`` (still ``ok=False``); keep ``max_iter`` modest in real-time use.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from proxsuite import proxqp

from . import _stage_kernels as _sk
from .errors import InputError

__all__ = [
    "STATUS_NAMES",
    "ActiveSetSolver",
    "DenseQpSolver",
    "QpProblem",
    "QpSolution",
    "solve_qp",
]

#: ProxSuite status -> our status string.
STATUS_NAMES: dict[proxqp.QPSolverOutput, str] = {
    proxqp.PROXQP_SOLVED: "solved",
    proxqp.PROXQP_MAX_ITER_REACHED: "max_iter_reached",
    proxqp.PROXQP_PRIMAL_INFEASIBLE: "primal_infeasible",
    proxqp.PROXQP_DUAL_INFEASIBLE: "dual_infeasible",
    proxqp.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE: "solved_closest_primal_feasible",
    proxqp.PROXQP_NOT_RUN: "not_run",
}


def _ro(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True, slots=True)
class QpProblem:
    """A dense convex QP in ProxQP form (see module docstring).

    Attributes
    ----------
    H : np.ndarray, shape (n, n)
        Symmetric positive semi-definite Hessian.
    g : np.ndarray, shape (n,)
    A : np.ndarray, shape (n_eq, n)
    b : np.ndarray, shape (n_eq,)
    C : np.ndarray, shape (n_in, n)
    l, u : np.ndarray, shape (n_in,)
        Lower/upper bounds of ``C x``; use +-inf for a one-sided row.
    """

    H: np.ndarray
    g: np.ndarray
    A: np.ndarray
    b: np.ndarray
    C: np.ndarray
    l: np.ndarray  # noqa: E741 - ProxQP's name
    u: np.ndarray

    def __post_init__(self) -> None:
        arrays = {
            k: np.array(getattr(self, k), dtype=np.float64)
            for k in ("H", "g", "A", "b", "C", "l", "u")
        }
        for k in ("g", "b", "l"):
            if arrays[k].ndim != 1:
                raise InputError(f"QP vector {k} has shape {arrays[k].shape}; expected 1-D")
        n, n_eq, n_in = arrays["g"].shape[0], arrays["b"].shape[0], arrays["l"].shape[0]
        expected = {"H": (n, n), "A": (n_eq, n), "C": (n_in, n), "u": (n_in,)}
        for k, shape in expected.items():
            if arrays[k].shape != shape:
                raise InputError(f"QP matrix {k} has shape {arrays[k].shape}; expected {shape}")
        for k in ("H", "g", "A", "b", "C"):
            if not np.all(np.isfinite(arrays[k])):
                raise InputError(f"QP matrix {k} contains NaN or inf")
        if np.any(np.isnan(arrays["l"])) or np.any(np.isnan(arrays["u"])):
            raise InputError("QP bounds l/u contain NaN (use +-inf for a missing side)")
        if np.any(arrays["l"] > arrays["u"]):
            bad = int(np.flatnonzero(arrays["l"] > arrays["u"])[0])
            raise InputError(
                f"QP bound row {bad} has l > u ({arrays['l'][bad]} > {arrays['u'][bad]})"
            )
        H = arrays["H"]
        scale = max(1.0, float(np.abs(H).max(initial=0.0)))
        if not np.allclose(H, H.T, rtol=0.0, atol=1e-10 * scale):
            raise InputError("QP Hessian H is not symmetric")
        for k, a in arrays.items():
            object.__setattr__(self, k, _ro(a))

    @property
    def n(self) -> int:
        """Number of variables."""
        return int(self.g.shape[0])

    def objective(self, x: np.ndarray) -> float:
        """``1/2 x^T H x + g^T x``."""
        return float(0.5 * x @ self.H @ x + self.g @ x)

    def violation(self, x: np.ndarray) -> float:
        """Largest absolute violation of the equality and inequality constraints at ``x``."""
        eq = float(np.max(np.abs(self.A @ x - self.b), initial=0.0))
        cx = self.C @ x
        ineq = float(np.max(np.maximum(self.l - cx, cx - self.u), initial=0.0))
        return max(eq, ineq, 0.0)


@dataclass(frozen=True, slots=True)
class QpSolution:
    """What the solver returned.

    Attributes
    ----------
    status : str
        One of :data:`STATUS_NAMES` values, or ``"non_finite"`` if the solver returned NaN/inf.
    ok : bool
        ``status == "solved"`` and ``x`` is finite.
    x : np.ndarray, shape (n,)
        Primal solution (meaningless unless ``ok``).
    y : np.ndarray, shape (n_eq,)
        Equality multipliers.
    z : np.ndarray, shape (n_in,)
        Inequality multipliers.
    iterations : int
        Total inner iterations (ProxQP's ``info.iter``).
    objective : float
        ``1/2 x^T H x + g^T x`` at ``x``.
    primal_residual : float
        Largest constraint violation at ``x``, recomputed here (not ProxQP's scaled value).
    """

    status: str
    ok: bool
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    iterations: int
    objective: float
    primal_residual: float


# ProxQP treats |bound| >= 1e20 as infinite.
_PROXQP_INF = 1e20


def _dense_qp(
    n: int,
    n_eq: int,
    n_in: int,
    eps_abs: float,
    eps_rel: float,
    max_iter: int,
    max_iter_in: int,
    eps_infeasible: float,
) -> Any:
    """A ProxQP dense solver of this size with the planner's tolerances, quiet."""
    solver = proxqp.dense.QP(n, n_eq, n_in)
    st = solver.settings
    st.eps_abs, st.eps_rel = eps_abs, eps_rel
    st.max_iter, st.max_iter_in = max_iter, max_iter_in
    st.eps_primal_inf = st.eps_dual_inf = eps_infeasible
    st.verbose = False
    return solver


def solve_qp(
    problem: QpProblem,
    *,
    x0: np.ndarray | None = None,
    eps_abs: float = 1e-8,
    eps_rel: float = 0.0,
    max_iter: int = 1000,
    max_iter_in: int = 50,
    eps_infeasible: float = 1e-8,
) -> QpSolution:
    """Solve ``problem`` with ProxSuite's dense ProxQP.

    Parameters
    ----------
    problem : QpProblem
    x0 : np.ndarray, shape (n,), optional
        Primal warm start (e.g. the previous plan resampled); without it ProxQP starts from
        the equality-constrained initial guess.
    eps_abs, eps_rel : float
        ProxQP's absolute/relative stopping tolerances.
    max_iter : int
        Cap on ProxQP's *outer* (proximal) iterations; reaching it gives status
        ``"max_iter_reached"``. Each outer iteration runs up to ``max_iter_in`` inner ones
        (ProxQP's default 1500 let one hard, infeasible spline QP run 270,000 inner iterations,
        2.8 s), so the work is bounded by ``max_iter * max_iter_in``.
    max_iter_in : int
        Cap on inner iterations per outer iteration.
    eps_infeasible : float
        ProxQP's primal/dual infeasibility thresholds. Its default (1e-4) declared a feasible,
        velocity-limited spline QP of ours "primal infeasible"; 1e-8 solved it. Smaller values
        make true infeasibility slower to detect (then ``max_iter`` ends the solve).

    Returns
    -------
    QpSolution
        Never raises on solver failure: check ``.ok`` / ``.status``.
    """
    if eps_abs <= 0 or eps_rel < 0 or max_iter < 1 or max_iter_in < 1 or eps_infeasible <= 0:
        raise InputError(
            f"bad solver settings eps_abs={eps_abs}, eps_rel={eps_rel}, max_iter={max_iter}, "
            f"eps_infeasible={eps_infeasible}"
        )
    p = problem
    n_eq, n_in = p.b.shape[0], p.l.shape[0]
    l_ = np.clip(p.l, -_PROXQP_INF, _PROXQP_INF)
    u_ = np.clip(p.u, -_PROXQP_INF, _PROXQP_INF)
    solver = _dense_qp(p.n, n_eq, n_in, eps_abs, eps_rel, max_iter, max_iter_in, eps_infeasible)
    solver.init(
        p.H,
        p.g,
        p.A if n_eq else None,
        p.b if n_eq else None,
        p.C if n_in else None,
        l_ if n_in else None,
        u_ if n_in else None,
    )
    if x0 is not None:
        x0a = np.asarray(x0, dtype=np.float64)
        if x0a.shape != (p.n,) or not np.all(np.isfinite(x0a)):
            raise InputError(
                f"warm start x0 has shape {x0a.shape} or non-finite values; expected ({p.n},) finite"
            )
        solver.settings.initial_guess = proxqp.WARM_START
        solver.solve(x0a, np.zeros(n_eq), np.zeros(n_in))
    else:
        solver.settings.initial_guess = proxqp.EQUALITY_CONSTRAINED_INITIAL_GUESS
        solver.solve()
    res = solver.results
    x = np.array(res.x, dtype=np.float64)
    y = np.array(res.y, dtype=np.float64) if n_eq else np.zeros(0)
    z = np.array(res.z, dtype=np.float64) if n_in else np.zeros(0)
    status = STATUS_NAMES.get(res.info.status, f"unknown:{res.info.status}")
    finite = bool(np.all(np.isfinite(x)))
    if not finite:
        status = "non_finite"
    viol = p.violation(x) if finite else float("inf")
    return QpSolution(
        status=status,
        ok=status == "solved",
        x=_ro(x),
        y=_ro(y),
        z=_ro(z),
        iterations=int(res.info.iter),
        objective=p.objective(x) if finite else float("nan"),
        primal_residual=viol,
    )


class DenseQpSolver:
    """A dense ProxQP kept between solves: ``H, A, C, l, u`` fixed at construction, ``g`` and
    ``b`` given per solve (``update(g, b)``: no re-allocation, no new preconditioner).

    Same settings and statuses as :func:`solve_qp` (see there). Not thread-safe: one owner.

    Parameters
    ----------
    H, A, C, l, u : np.ndarray
        As in :class:`QpProblem` (float64, C-contiguous; validated once here).
    eps_abs, eps_rel, max_iter, max_iter_in, eps_infeasible
        As in :func:`solve_qp`.
    """

    __slots__ = ("_H", "_A", "_C", "_l", "_u", "_solver", "_n_eq", "_n_in")

    def __init__(
        self,
        H: np.ndarray,
        A: np.ndarray,
        C: np.ndarray,
        l: np.ndarray,  # noqa: E741
        u: np.ndarray,
        *,
        eps_abs: float = 1e-8,
        eps_rel: float = 0.0,
        max_iter: int = 1000,
        max_iter_in: int = 50,
        eps_infeasible: float = 1e-8,
    ) -> None:
        if eps_abs <= 0 or eps_rel < 0 or max_iter < 1 or max_iter_in < 1 or eps_infeasible <= 0:
            raise InputError(
                f"bad solver settings eps_abs={eps_abs}, eps_rel={eps_rel}, max_iter={max_iter}"
            )
        n = H.shape[0]
        p = QpProblem(
            H=H, g=np.zeros(n), A=A, b=np.zeros(A.shape[0]), C=C, l=l, u=u
        )  # validates shapes
        self._H, self._A, self._C, self._l, self._u = p.H, p.A, p.C, p.l, p.u
        self._n_eq, self._n_in = p.A.shape[0], p.C.shape[0]
        solver = _dense_qp(
            n, self._n_eq, self._n_in, eps_abs, eps_rel, max_iter, max_iter_in, eps_infeasible
        )
        solver.settings.initial_guess = proxqp.EQUALITY_CONSTRAINED_INITIAL_GUESS
        solver.init(
            p.H,
            p.g,
            p.A if self._n_eq else None,
            p.b if self._n_eq else None,
            p.C if self._n_in else None,
            np.clip(p.l, -_PROXQP_INF, _PROXQP_INF) if self._n_in else None,
            np.clip(p.u, -_PROXQP_INF, _PROXQP_INF) if self._n_in else None,
        )
        self._solver = solver

    @property
    def n(self) -> int:
        """Number of variables."""
        return int(self._H.shape[0])

    def solve(
        self,
        g: np.ndarray,
        b: np.ndarray,
        x0: np.ndarray | None = None,
        *,
        checked: bool = True,
    ) -> QpSolution:
        """Solve with linear term ``g`` (n,) and equality right-hand side ``b`` (n_eq,).

        ``x0`` (n,): primal warm start; without it ProxQP starts from the equality-constrained
        initial guess. ``checked=False`` skips the checks of ``g``, ``b`` and ``x0`` (shape,
        finite) for a caller that built them from validated inputs (the smoother: fresh
        float64 arrays of the right shapes). Never raises on solver failure: check ``.ok`` /
        ``.status``.
        """
        if checked:
            g = np.ascontiguousarray(g, dtype=np.float64)
            b = np.ascontiguousarray(b, dtype=np.float64)
            if g.shape != (self.n,) or b.shape != (self._n_eq,):
                raise InputError(
                    f"g {g.shape} / b {b.shape}; expected ({self.n},) / ({self._n_eq},)"
                )
            if not (np.isfinite(g).all() and np.isfinite(b).all()):
                raise InputError("QP vectors g/b contain NaN or inf")
            if x0 is not None:
                x0 = np.asarray(x0, dtype=np.float64)
                if x0.shape != (self.n,) or not np.isfinite(x0).all():
                    raise InputError(
                        f"warm start x0 has shape {x0.shape} or non-finite values; "
                        f"expected ({self.n},)"
                    )
        solver = self._solver
        solver.update(g=g, b=b if self._n_eq else None)
        if x0 is not None:
            solver.settings.initial_guess = proxqp.WARM_START
            solver.solve(x0, None, None)
        else:
            solver.settings.initial_guess = proxqp.EQUALITY_CONSTRAINED_INITIAL_GUESS
            solver.solve()
        res = solver.results
        x = np.array(res.x, dtype=np.float64)
        status = STATUS_NAMES.get(res.info.status, f"unknown:{res.info.status}")
        # finite, violation and objective in one compiled pass (the numpy formulas of
        # QpProblem.violation / objective, summed in plain order: equal to rounding)
        finite, viol, obj = _sk.qp_check(self._H, g, self._A, b, self._C, self._l, self._u, x)
        if not finite:
            status = "non_finite"
        return QpSolution(
            status=status,
            ok=status == "solved",
            x=_ro(x),
            y=_ro(np.array(res.y, dtype=np.float64) if self._n_eq else np.zeros(0)),
            z=_ro(np.array(res.z, dtype=np.float64) if self._n_in else np.zeros(0)),
            iterations=int(res.info.iter),
            objective=float(obj),
            primal_residual=float(viol),
        )


def _peaks(above: np.ndarray, below: np.ndarray, over: np.ndarray, under: np.ndarray) -> np.ndarray:
    """Rows (sorted) that are the most violated of their run: a run is consecutive rows all
    above their upper bound (excess ``over``) or all below their lower one (``under``)."""
    side = above.astype(np.int8) - below.astype(np.int8)  # +1 above, -1 below, 0 holds
    hit = np.flatnonzero(side)
    if hit.size <= 1:
        return hit
    excess = np.where(side[hit] > 0, over[hit], under[hit])
    starts = np.flatnonzero(
        np.concatenate(([True], (np.diff(hit) != 1) | (side[hit[1:]] != side[hit[:-1]])))
    )
    best = np.empty(starts.size, dtype=np.int64)
    ends = np.append(starts[1:], hit.size)
    for j, (a, e) in enumerate(zip(starts.tolist(), ends.tolist())):
        best[j] = hit[a + int(np.argmax(excess[a:e]))]
    return best


# the active set's answer is stationary within this times max(1, max |H x + g|)
STATIONARITY_TOL = 1e-6


class ActiveSetSolver:
    """An exact primal-dual active-set solve of the QP (see module docstring) for a *guessed*
    active set, verified against the KKT conditions of the full problem; ``None`` when it
    does not verify (the caller then runs ProxQP). ``H, A, C, l, u`` fixed at construction,
    ``g`` and ``b`` per solve, as in :class:`DenseQpSolver`.

    One round: with the working set W (rows of ``C``, each at the bound it is held at), solve
    the equality-constrained KKT system ``[H A^T C_W^T; A 0 0; C_W 0 0] [x; y; z_W] = [-g; b;
    bound_W]``, in range-space form: ``K^-1 [C^T; 0]`` and ``S = C K^-1 C^T`` are set up once, so a round
    solves only ``S_WW z_W = C_W x_eq - bound_W`` (one compiled kernel runs the rounds). The point is the optimum of the full problem when (i) every row
    of ``C`` holds within ``primal_tol`` (``A x = b`` too), and (ii) every row of W held at
    its upper bound has ``z >= 0`` and at its lower bound ``z <= 0`` (ProxQP's sign
    convention: ``H x + g + A^T y + C^T z = 0``), within ``dual_tol`` times the largest
    multiplier. Otherwise the next W drops the rows of W with a wrong-signed multiplier if
    there are any; else it adds the violated rows at the bound each breaks, but of each run
    of consecutive violated rows (a limit broken at neighbouring samples) only the most
    violated one. (Adding every violated row, or adding and dropping in the same round as
    Hintermueller-Ito-Kunisch's primal-dual active-set method does, made the rounds cycle
    on the smoother's recorded problems: a sampled limit is usually held at one sample per
    bulge.) A working set met twice ends the solve (a cycle). The convex problem makes a
    verified point *the* optimum, whatever path led to it. The first W is formed as an
    addition from the rows a start point (the smoother's closed form) violates.

    Parameters
    ----------
    H, A, C, l, u : np.ndarray
        As in :class:`QpProblem`; the KKT matrix must be nonsingular for the working sets
        met (H positive definite on the null space of the equalities and active rows, as for
        the smoother's soft problems); a singular one ends the solve with ``None``.
    max_rounds : int
        Cap on KKT solves (rounds) per call.
    max_dual_steps : int
        When the rounds cycle or run out: cap on the steps of Goldfarb and Idnani's dual
        method (``_sk.dual_active_set``: the most violated row added at a time, a held row
        released when its multiplier would change sign; it cannot cycle), which then
        answers from the same start; 0 never runs it.
    primal_tol : float
        Allowed violation of a row or equality at the answer (absolute).
    dual_tol : float
        Allowed wrong-signed multiplier, relative to ``max(1, max |z|)``.
    """

    __slots__ = (
        "_H",
        "_A",
        "_C",
        "_l",
        "_u",
        "_G",
        "_S",
        "_Y",
        "_KKT",
        "max_rounds",
        "max_dual_steps",
        "primal_tol",
        "dual_tol",
    )

    def __init__(
        self,
        H: np.ndarray,
        A: np.ndarray,
        C: np.ndarray,
        l: np.ndarray,  # noqa: E741
        u: np.ndarray,
        *,
        max_rounds: int = 8,
        max_dual_steps: int = 200,
        primal_tol: float = 1e-9,
        dual_tol: float = 1e-9,
    ) -> None:
        if max_rounds < 1 or max_dual_steps < 0 or not (primal_tol > 0 and dual_tol > 0):
            raise InputError(
                f"bad active-set settings max_rounds={max_rounds}, "
                f"max_dual_steps={max_dual_steps}, primal_tol={primal_tol}, dual_tol={dual_tol}"
            )
        n = H.shape[0]
        p = QpProblem(H=H, g=np.zeros(n), A=A, b=np.zeros(A.shape[0]), C=C, l=l, u=u)
        self._H, self._A, self._C, self._l, self._u = p.H, p.A, p.C, p.l, p.u
        m = p.A.shape[0]
        base = np.zeros((n + m, n + m))
        base[:n, :n] = p.H
        base[:n, n:] = p.A.T
        base[n:, :n] = p.A
        # the response of (x, y) to a unit force on each row of C, and of C x to it:
        # with W held, x = x_eq - G_x[:, W] z_W and C x = C x_eq - S[:, W] z_W
        rhs = np.zeros((n + m, p.C.shape[0]))
        rhs[:n] = p.C.T
        try:
            G = np.linalg.solve(base, rhs)
            K_inv = np.linalg.solve(base, np.eye(n + m))
        except np.linalg.LinAlgError as e:
            raise InputError("the equality-constrained KKT matrix is singular") from e
        self._G = np.ascontiguousarray(G)
        self._S = np.ascontiguousarray(p.C @ G[:n])
        self._Y = np.ascontiguousarray(K_inv[n:])  # y_eq = Y [-g; b]
        self._KKT = _ro(base)
        self.max_rounds = int(max_rounds)
        self.max_dual_steps = int(max_dual_steps)
        self.primal_tol = float(primal_tol)
        self.dual_tol = float(dual_tol)

    @property
    def n(self) -> int:
        """Number of variables."""
        return int(self._H.shape[0])

    @classmethod
    def joint(
        cls,
        parts: Sequence[ActiveSetSolver],
        C_extra: np.ndarray,
        l_extra: np.ndarray,
        u_extra: np.ndarray,
    ) -> ActiveSetSolver:
        """The solver of the problem that stacks ``parts``' variables (block-diagonal H, A,
        C; their equalities in order) with the rows ``C_extra`` (h, sum n) over all of them
        below their rows, bounds ``l_extra`` / ``u_extra`` (the smoother's 3-axis QP with
        half-spaces). The equality KKT matrix is block-diagonal, so its inverse applied to
        a row is each part's applied to that row's columns: only the extra rows are solved
        for (a small solve per part); the parts' own matrices are reused, and S's blocks
        between different parts' rows are zero. Settings from ``parts[0]``."""
        n_k = [q.n for q in parts]
        m_k = [q._A.shape[0] for q in parts]
        r_k = [q._C.shape[0] for q in parts]
        N, M, h = sum(n_k), sum(m_k), C_extra.shape[0]
        R = sum(r_k) + h
        ox = np.cumsum([0, *n_k])
        oy = np.cumsum([0, *m_k])
        oc = np.cumsum([0, *r_k])
        H = np.zeros((N, N))
        A = np.zeros((M, N))
        C = np.zeros((R, N))
        G = np.zeros((N + M, R))
        S = np.zeros((R, R))
        Y = np.zeros((M, N + M))
        C[oc[-1] :] = C_extra
        for k, q in enumerate(parts):
            xs, ys, cs = slice(ox[k], ox[k + 1]), slice(oy[k], oy[k + 1]), slice(oc[k], oc[k + 1])
            n = n_k[k]
            H[xs, xs] = q._H
            A[ys, xs] = q._A
            C[cs, xs] = q._C
            G[xs, cs] = q._G[:n]
            G[N + oy[k] : N + oy[k + 1], cs] = q._G[n:]
            E = C_extra[:, xs]  # the extra rows on this part's variables
            G_e = np.linalg.solve(q._KKT, np.vstack([E.T, np.zeros((m_k[k], h))]))
            G[xs, oc[-1] :] = G_e[:n]
            G[N + oy[k] : N + oy[k + 1], oc[-1] :] = G_e[n:]
            S[cs, cs] = q._S
            S[cs, oc[-1] :] = q._C @ G_e[:n]
            S[oc[-1] :, cs] = E @ q._G[:n]
            S[oc[-1] :, oc[-1] :] += E @ G_e[:n]
            Y[ys, xs] = q._Y[:, :n]
            Y[ys, N + oy[k] : N + oy[k + 1]] = q._Y[:, n:]
        out = object.__new__(cls)
        first = parts[0]
        out._H, out._A, out._C = _ro(H), _ro(A), _ro(C)
        out._l = _ro(np.concatenate([*(q._l for q in parts), np.asarray(l_extra, np.float64)]))
        out._u = _ro(np.concatenate([*(q._u for q in parts), np.asarray(u_extra, np.float64)]))
        out._G, out._S, out._Y, out._KKT = G, S, Y, np.zeros((0, 0))  # no joint of joints
        out.max_rounds, out.max_dual_steps = first.max_rounds, first.max_dual_steps
        out.primal_tol, out.dual_tol = first.primal_tol, first.dual_tol
        return out

    def solve(self, g: np.ndarray, b: np.ndarray, x_start: np.ndarray) -> QpSolution | None:
        """The verified optimum for ``g`` (n,), ``b`` (n_eq,); ``x_start`` (n,) must be the
        equality-constrained optimum (the smoother's closed form, slacks 0): the first
        working set is formed from the rows it violates, and each round is solved from it in
        range-space form (``z_W = S_WW^-1 (C_W x_start - bound_W)``, ``S = C K^-1 C^T`` set up
        once; the same point as the full KKT solve). ``None`` if no round verified within
        ``max_rounds``, a working set repeated, or a reduced matrix was singular. The inputs
        are trusted (float64, right shapes, finite: the smoother builds them). The answer is
        checked as ProxQP's are, recomputed from the problem: finite, every constraint within
        ``primal_tol``, and the stationarity residual within ``STATIONARITY_TOL`` (all in
        one compiled call, ``_sk.active_set_solve``). ``iterations`` of the answer counts the
        rounds."""
        code, rounds, x, y, z, viol, obj = _sk.active_set_solve(
            self._H,
            self._A,
            self._C,
            self._l,
            self._u,
            self._S,
            self._G,
            self._Y,
            x_start,
            g,
            b,
            self.max_rounds,
            self.primal_tol,
            self.dual_tol,
            STATIONARITY_TOL,
            self.max_dual_steps,
        )
        if code != 0:
            return None
        return QpSolution(
            status="solved",
            ok=True,
            x=_ro(x),
            y=_ro(y),
            z=_ro(z),
            iterations=int(rounds),
            objective=float(obj),
            primal_residual=float(viol),
        )
