"""``darhp bench qp --json``: the planner's spline QPs, solved by ProxSuite and its peers.

The problems are the planner's own, recorded from real replans: every call of
``SplineSmoother.smooth`` while a ``RecedingHorizonPlanner`` replans on the replan bench's
yard (``--points``), with the vehicle on the previous plan, at a random bearing, or arriving
fast (so that the speed / acceleration limits bind or must be relaxed), plus the half-space
re-solves of ``planner.safety.repair_trajectory`` on corner turns around a solid block (the
clearance field of its surface points, as in the planner). Each call is sorted by what the
planner's smoother did with it:

- ``free``: no inequality active (the closed form answers it);
- ``limits``: a speed / acceleration / altitude limit binds on some axis (per-axis QPs);
- ``halfspaces``: a repair re-solve with hard half-spaces (one joint 3-axis QP).

Methods, all on the same problems (``free`` and ``limits`` are solved as the three per-axis
soft QPs, ``halfspaces`` as the joint QP):

- ``proxsuite_per_call``: ProxSuite as the planner used it before the closed form: the
  matrices assembled in Python per call, a new dense ProxQP object per axis, cold start;
- ``proxsuite_kept_*``: ProxSuite used at its best: the dense QP object created and
  initialised once per problem structure, then only ``update(g=, b=)`` per solve; started
  cold (``_cold``, its equality-constrained guess), from the closed form (``_warm``), or from
  its previous result (``_prev``); ``_pdldlt`` the PrimalDualLDLT dense backend;
- ``osqp``, ``piqp`` (set up once, vectors updated), ``daqp``, ``quadprog``, ``clarabel``
  (a new problem per call through their own Python APIs). DAQP and quadprog need a positive
  definite Hessian (H is only semi-definite: a quadratic per segment has no jerk): they get
  ``H + gamma A^T A`` and ``g - gamma A^T b``, which equals the objective plus a constant on
  ``A x = b``, so the minimiser is the same. ``gamma`` = 1e3, the scale of the coefficient
  block (gamma = max |H| = 2e8, the slack weight's, left a condition number of 1e11 and
  quadprog called the constraints inconsistent);
- ``planner``: ``SplineSmoother.smooth`` itself (validation, closed form, limit check,
  QP fallback, the trajectory object): what the planner's QP stage costs now.

Reference: a ProxSuite solve at eps_abs 1e-10, polished by solving the KKT system of its
active set in numpy (kept when it is feasible to 1e-9 with multipliers of the right sign,
``reference_polished``). Reported per method and category: time per problem (all three axes
or the joint QP; median, p99, mean, in microseconds), iterations per problem, the largest
difference in the solution (coefficients and slacks, max norm) and in the objective
(relative to max(1, |f_ref|)) from the reference, and failed solves. Times are this
thread's CPU time (``--timer cpu``, default: not inflated by other jobs on the core) or wall
clock, on one pinned core; each problem is solved ``--repeats`` times in recorded order (warm
starts see the problems as the planner sends them).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import time
from collections.abc import Callable
from typing import Any

from .util import load_average, pin_one_core

TOL = 1e-7  # every solver's tolerance (the planner's qp_eps_abs)
GAMMA = 1e3  # augmented-Lagrangian weight that makes H positive definite for DAQP and quadprog
METHODS_AXIS = (
    "planner",
    "active_set",
    "proxsuite_per_call",
    "proxsuite_kept_cold",
    "proxsuite_kept_warm",
    "proxsuite_kept_prev",
    "proxsuite_kept_pdldlt",
    "osqp",
    "piqp",
    "daqp",
    "quadprog",
    "clarabel",
)
METHODS_JOINT = (
    "planner",
    "proxsuite_per_call",
    "proxsuite_prebuilt_warm",
    "osqp",
    "piqp",
    "daqp",
    "quadprog",
    "clarabel",
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print JSON (the only output format)")
    parser.add_argument(
        "--points", type=int, default=100_000, help="yard points for the recorded replans"
    )
    parser.add_argument("--replans", type=int, default=80, help="recorded replans (>= 1)")
    parser.add_argument(
        "--corners", type=int, default=24, help="corner turns whose repair re-solves are recorded"
    )
    parser.add_argument("--repeats", type=int, default=5, help="timed passes over the problems")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-pin", action="store_true", help="do not pin to one core")
    parser.add_argument(
        "--timer",
        choices=("cpu", "wall"),
        default="cpu",
        help="per-solve timer: this thread's CPU time (default; other jobs on the core do "
        "not inflate it) or wall clock",
    )
    parser.add_argument("--out", type=str, default=None, help="also write the JSON to this file")


# ----------------------------------------------------------------------------- recording
def _record(args: argparse.Namespace) -> list[dict[str, Any]]:
    """Every SplineSmoother.smooth (and smooth_trusted, the planner's own entry) call of
    real replans and repairs, with what it returned."""
    from unittest import mock

    import numpy as np

    from ..planner import smoothing
    from ..planner.clearance import build_clearance_field, nearest_obstacle
    from ..planner.config import PlannerConfig
    from ..planner.geometry import Pose, StampedPose, VehicleState
    from ..planner.rhp import RecedingHorizonPlanner
    from ..planner.safety import SafetyParams, nearest_radius_m, repair_trajectory
    from ..sim.world.synthetic import box_surface, snow_yard, white_actor
    from .replan import _actor_track

    calls: list[dict[str, Any]] = []
    real = smoothing.SplineSmoother.smooth

    def recording(
        self: Any, times: Any, waypoints: Any, p0: Any, v0: Any, a0: Any, **kw: Any
    ) -> Any:
        res = real(self, times, waypoints, p0, v0, a0, **kw)
        calls.append(
            {
                "times": np.array(times, float),
                "waypoints": np.array(waypoints, float),
                "state": np.stack([np.array(p0, float), np.array(v0, float), np.array(a0, float)]),
                "halfspaces": tuple(kw.get("halfspaces", ())),
                "params": self.params,
                "method": res.method,
                "ok": res.ok,
            }
        )
        return res

    def recording_trusted(self: Any, times: Any, waypoints: Any, state: Any) -> Any:
        # the planner's own solves: recorded as smooth calls of the same problem
        p0, v0, a0 = np.asarray(state, float)
        return recording(self, times, waypoints, p0, v0, a0)

    config = PlannerConfig()
    rng = np.random.default_rng(args.seed)
    with (
        mock.patch.object(smoothing.SplineSmoother, "smooth", recording),
        mock.patch.object(smoothing.SplineSmoother, "smooth_trusted", recording_trusted),
    ):
        planner = RecedingHorizonPlanner(config)
        planner.set_map(snow_yard(args.points, args.seed))
        planner.set_actor_cloud(white_actor(3000, args.seed))
        for k in range(args.replans):
            now = 0.7 * k + float(rng.uniform(0.0, 0.2))
            hist = []
            for j in range(10):
                ts = now - 0.1 * (9 - j)
                p, _ = _actor_track(ts)
                hist.append(StampedPose(ts, Pose.from_xyz_yaw(p + rng.normal(0, 0.03, 3), 0.0)))
            p, v = _actor_track(now)
            plan = planner.plan
            u = rng.random()
            if plan is not None and u < 0.4:  # tracking the plan
                sp = plan.sample(now)
                veh = VehicleState(
                    sp.p_enu_m + rng.normal(0, 0.1, 3), sp.v_enu_m_s, sp.a_enu_m_s2, sp.yaw_rad
                )
            else:  # somewhere around the actor; a third of these arriving fast (limits bind)
                bearing = float(rng.uniform(-np.pi, np.pi))
                off = np.array(
                    [5.0 * np.cos(bearing), 5.0 * np.sin(bearing), 2.0 + rng.uniform(0, 1.5)]
                )
                vel = v + rng.normal(0, 0.3, 3)
                if u > 0.8:
                    vel = (
                        vel
                        + rng.normal(0, 1.0, 3)
                        + 5.0 * rng.choice([-1.0, 1.0]) * np.eye(3)[rng.integers(0, 2)]
                    )
                veh = VehicleState(p + off, vel, np.zeros(3), bearing + np.pi)
            planner.replan(hist, now, veh, reason="bench")
        # corner turns around a 4 x 4 x 5 m block: the repair's half-space re-solves
        block = box_surface([0.0, 0.0, 0.0], [4.0, 4.0, 5.0], rng, spacing_m=0.1)  # all six faces
        field = build_clearance_field(block, voxel_m=config.clearance_voxel_m)
        safety = SafetyParams()
        clear = config.clearance_m
        reach = nearest_radius_m(clear, safety) + 1.0

        def nearest(q: Any) -> Any:
            return nearest_obstacle(field, q, reach)

        smoother = smoothing.SplineSmoother(config.smoothing)
        times = np.arange(5.0)
        for _ in range(args.corners):
            L = float(rng.uniform(3.5, 5.5))
            o = float(rng.uniform(1.05, 1.35))
            ref = np.array(
                [
                    [-o, 1 + 2 * L, 3],
                    [-o, 1 + L, 3],
                    [-o, -o, 3],
                    [-o + L, -o, 3],
                    [-o + 2 * L, -o, 3],
                ]
            )
            v0 = np.array([0.0, -L, 0.0])
            first = smoother.smooth(times, ref[1:], ref[0], v0, np.zeros(3))
            repair_trajectory(
                times,
                ref[1:],
                ref,
                ref[0],
                v0,
                np.zeros(3),
                smoother,
                safety,
                nearest,
                clear,
                first,
            )
    return calls


def _joint_call(fn: Any, probs: Any, cfs: Any, i: int, k: int) -> Any:
    """A peer solver on the joint (3-axis, half-space) problem ``k`` of record ``i``."""
    return fn(("j", i), probs[i][k], cfs[i][k])


# ----------------------------------------------------------------------------- problems
def _axis_problems(call: dict[str, Any]) -> list[Any]:
    """The three per-axis soft QPs of a call (as the planner's smoother poses them)."""
    from ..planner.smoothing import build_spline_qp

    p = call["params"]
    out = []
    for k in range(3):
        out.append(
            build_spline_qp(
                call["times"],
                call["waypoints"][:, k],
                call["state"][:, k],
                order=p.order,
                rho=p.rho,
                continuity=p.continuity,
                samples_per_segment=p.samples_per_segment,
                v_max=p.v_max_m_s,
                a_max=p.a_max_m_s2,
                p_min=p.z_min_m if k == 2 else None,
                slack_weight=p.slack_weight if p.soft_limits else None,
            )
        )
    return out


def _joint_problem(call: dict[str, Any]) -> Any:
    """The joint 3-axis QP with the call's half-spaces (the planner's own assembly)."""
    import numpy as np

    from ..planner import smoothing as sm
    from ..planner.qp import QpProblem
    from ..planner.trajectory import derivative_rows

    p = call["params"]
    t, w, state, hs = call["times"], call["waypoints"], call["state"], call["halfspaces"]
    grid = sm._Grid(np.diff(t), p)
    H, A, C_lim, l_lim, u_lim, offsets = grid.joint_blocks()
    n = H.shape[0]
    n_seg = t.shape[0] - 1
    K = p.order + 1
    g = np.zeros(n)
    b = np.zeros(A.shape[0])
    r = 0
    for k, tpl in enumerate(grid.axes):
        gk, bk = sm._linear_terms(grid.st, tpl.n, w[:, k], state[:, k], tpl.A.shape[0])
        g[offsets[k] : offsets[k + 1]] = gk
        b[r : r + bk.shape[0]] = bk
        r += bk.shape[0]
    C_hs = np.zeros((len(hs), n))
    for j, h in enumerate(hs):
        i = min(int(np.searchsorted(t, h.t_s, side="right")) - 1, n_seg - 1)
        row = derivative_rows(p.order, 0, h.t_s - t[i])
        for k in range(3):
            C_hs[j, offsets[k] + i * K : offsets[k] + (i + 1) * K] = h.normal[k] * row
    return QpProblem(
        H=H,
        g=g,
        A=A,
        b=b,
        C=np.vstack([C_lim, C_hs]),
        l=np.concatenate([l_lim, [h.offset_m for h in hs]]),
        u=np.concatenate([u_lim, np.full(len(hs), np.inf)]),
    )


def _reference(qp: Any) -> tuple[Any, float, bool]:
    """(x, objective, polished): tight ProxSuite, then the KKT system of its active set."""
    import numpy as np

    from ..planner.qp import solve_qp

    # 1e-10 (1e-12 relative): tighter can be out of reach in double precision on the soft
    # problems (multipliers ~1e8) and only runs to the iteration cap; the polish below is exact
    sol = solve_qp(qp, eps_abs=1e-10, eps_rel=1e-12, max_iter=2_000, max_iter_in=200)
    x = np.array(sol.x)
    scale = max(1.0, float(np.abs(sol.z).max(initial=0.0)))
    act = np.flatnonzero(np.abs(sol.z) > 1e-8 * scale)
    if act.size:
        cx = qp.C[act] @ x
        bound = np.where(np.abs(cx - qp.u[act]) < np.abs(cx - qp.l[act]), qp.u[act], qp.l[act])
        M = np.vstack([qp.A, qp.C[act]])
        rhs = np.concatenate([qp.b, bound])
    else:
        M, rhs = qp.A, qp.b
    m = M.shape[0]
    kkt = np.block([[qp.H, M.T], [M, np.zeros((m, m))]])
    try:
        z = np.linalg.solve(kkt, np.concatenate([-qp.g, rhs]))
    except np.linalg.LinAlgError:
        return x, qp.objective(x), False
    xp, mult = z[: qp.n], z[qp.n :]
    mu = mult[qp.A.shape[0] :]
    if act.size:  # ProxQP's sign: + on an upper bound, - on a lower one
        sign_ok = bool(
            np.all(np.where(bound == qp.u[act], mu >= -1e-9 * scale, mu <= 1e-9 * scale))
        )
    else:
        sign_ok = True
    if (
        qp.violation(xp) <= 1e-9
        and sign_ok
        and qp.objective(xp) <= qp.objective(x) + 1e-9 * max(1.0, abs(qp.objective(x)))
    ):
        return xp, qp.objective(xp), True
    return x, qp.objective(x), False


# ----------------------------------------------------------------------------- solvers
class _Solvers:
    """Each method as ``solve(key, qp, x_cf) -> (x, iterations, ok)``; ``key`` names the
    problem structure (what the planner keeps between solves), ``x_cf`` is the closed form."""

    def __init__(self) -> None:
        self.kept: dict[tuple[Any, ...], Any] = {}

    # ProxSuite ------------------------------------------------------------------------
    def _prox_kept(self, key: Any, qp: Any, backend: Any = None) -> Any:
        import numpy as np
        from proxsuite import proxqp

        k = ("prox", key, backend)
        s = self.kept.get(k)
        if s is None:
            kw = {} if backend is None else {"dense_backend": backend}
            s = proxqp.dense.QP(qp.n, qp.A.shape[0], qp.C.shape[0], **kw)
            st = s.settings
            st.eps_abs, st.eps_rel, st.max_iter, st.max_iter_in = TOL, 0.0, 100, 50
            st.eps_primal_inf = st.eps_dual_inf = 1e-8
            st.verbose = False
            s.init(
                qp.H, qp.g, qp.A, qp.b, qp.C, np.clip(qp.l, -1e20, 1e20), np.clip(qp.u, -1e20, 1e20)
            )
            self.kept[k] = s
        return s

    def proxsuite_kept(
        self, key: Any, qp: Any, x_cf: Any, start: str, backend: Any = None
    ) -> tuple[Any, int, bool]:
        from proxsuite import proxqp

        s = self._prox_kept(key, qp, backend)
        s.update(g=qp.g, b=qp.b)
        if start == "warm":
            s.settings.initial_guess = proxqp.WARM_START
            s.solve(x_cf, None, None)
        else:
            s.settings.initial_guess = (
                proxqp.WARM_START_WITH_PREVIOUS_RESULT
                if start == "prev"
                else proxqp.EQUALITY_CONSTRAINED_INITIAL_GUESS
            )
            s.solve()
        r = s.results
        return r.x, int(r.info.iter), r.info.status == proxqp.PROXQP_SOLVED

    # peers ------------------------------------------------------------------------------
    def active_set(self, key: Any, qp: Any, x_cf: Any) -> tuple[Any, int, bool]:
        """The smoother's verified active-set solve alone (kept per structure, as the
        smoother keeps it); not ok where it does not verify (the smoother then runs ProxQP).
        A start that violates nothing is its own answer (the closed form)."""
        import numpy as np

        from ..planner.qp import ActiveSetSolver

        k = ("active_set", key)
        s = self.kept.get(k)
        if s is None:
            s = self.kept[k] = ActiveSetSolver(qp.H, qp.A, qp.C, qp.l, qp.u)
        sol = s.solve(np.array(qp.g), np.array(qp.b), x_cf)
        if sol is None:
            return np.full(qp.n, np.nan), 8, False
        return sol.x, sol.iterations, True

    def osqp(self, key: Any, qp: Any, x_cf: Any) -> tuple[Any, int, bool]:
        import numpy as np
        import osqp
        from scipy import sparse

        lo = np.concatenate([qp.b, qp.l])
        up = np.concatenate([qp.b, qp.u])
        k = ("osqp", key)
        s = self.kept.get(k)
        if s is None:
            s = osqp.OSQP()
            s.setup(
                P=sparse.csc_matrix(np.triu(qp.H)),
                q=qp.g,
                A=sparse.csc_matrix(np.vstack([qp.A, qp.C])),
                l=lo,
                u=up,
                eps_abs=TOL,
                eps_rel=TOL,
                polishing=True,
                verbose=False,
                max_iter=20_000,
            )
            self.kept[k] = s
        else:
            s.update(q=qp.g, l=lo, u=up)
        r = s.solve()
        return r.x, int(r.info.iter), r.info.status == "solved"

    def piqp(self, key: Any, qp: Any, x_cf: Any) -> tuple[Any, int, bool]:
        import numpy as np
        import piqp

        k = ("piqp", key)
        s = self.kept.get(k)
        hl = np.clip(qp.l, -1e30, 1e30)
        hu = np.clip(qp.u, -1e30, 1e30)
        if s is None:
            s = piqp.DenseSolver()
            s.settings.eps_abs, s.settings.eps_rel, s.settings.verbose = TOL, 0.0, False
            s.setup(
                np.asfortranarray(qp.H),
                qp.g,
                np.asfortranarray(qp.A),
                qp.b,
                np.asfortranarray(qp.C),
                hl,
                hu,
            )
            self.kept[k] = s
        else:
            s.update(c=qp.g, b=qp.b)
        status = s.solve()
        return np.array(s.result.x), int(s.result.info.iter), str(status).endswith("PIQP_SOLVED")

    @staticmethod
    def _pd(qp: Any) -> tuple[Any, Any]:
        return qp.H + GAMMA * qp.A.T @ qp.A, qp.g - GAMMA * qp.A.T @ qp.b

    def daqp(self, key: Any, qp: Any, x_cf: Any) -> tuple[Any, int, bool]:
        import daqp
        import numpy as np

        k = ("daqp_pd", key)
        Hpd = self.kept.get(k)
        if Hpd is None:  # the regularised Hessian depends only on the structure
            Hpd = self._pd(qp)[0]
            self.kept[k] = Hpd
        f = qp.g - GAMMA * qp.A.T @ qp.b
        Aall = np.vstack([qp.A, qp.C])
        up = np.clip(np.concatenate([qp.b, qp.u]), -1e30, 1e30)
        lo = np.clip(np.concatenate([qp.b, qp.l]), -1e30, 1e30)
        sense = np.concatenate([np.full(qp.A.shape[0], 5), np.zeros(qp.C.shape[0])]).astype(
            np.int32
        )
        x, _, flag, info = daqp.solve(Hpd, f, Aall, up, lo, sense, primal_tol=TOL, dual_tol=TOL)
        return np.asarray(x), int(info["iterations"]), int(flag) == 1

    def quadprog(self, key: Any, qp: Any, x_cf: Any) -> tuple[Any, int, bool]:
        import numpy as np
        import quadprog

        k = ("quadprog", key)
        cached = self.kept.get(k)
        if cached is None:  # constraint matrix in quadprog's form: C^T x >= b, equalities first
            fin_l = np.isfinite(qp.l)
            fin_u = np.isfinite(qp.u)
            Cq = np.vstack([qp.A, qp.C[fin_l], -qp.C[fin_u]]).T.copy()
            cached = (self._pd(qp)[0], Cq, fin_l, fin_u)
            self.kept[k] = cached
        Hpd, Cq, fin_l, fin_u = cached
        a = -(qp.g - GAMMA * qp.A.T @ qp.b)
        bq = np.concatenate([qp.b, qp.l[fin_l], -qp.u[fin_u]])
        try:
            res = quadprog.solve_qp(Hpd, a, Cq, bq, qp.A.shape[0])
        except ValueError:
            return np.full(qp.n, np.nan), 0, False
        return res[0], int(res[3][0]), True

    def clarabel(self, key: Any, qp: Any, x_cf: Any) -> tuple[Any, int, bool]:
        import clarabel
        import numpy as np
        from scipy import sparse

        fin_l = np.isfinite(qp.l)
        fin_u = np.isfinite(qp.u)
        Am = sparse.csc_matrix(np.vstack([qp.A, qp.C[fin_u], -qp.C[fin_l]]))
        bv = np.concatenate([qp.b, qp.u[fin_u], -qp.l[fin_l]])
        cones = [
            clarabel.ZeroConeT(qp.A.shape[0]),
            clarabel.NonnegativeConeT(int(fin_u.sum() + fin_l.sum())),
        ]
        st = clarabel.DefaultSettings()
        st.verbose = False
        st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = TOL
        s = clarabel.DefaultSolver(sparse.csc_matrix(np.triu(qp.H)), qp.g, Am, bv, cones, st)
        sol = s.solve()
        return np.array(sol.x), int(sol.iterations), str(sol.status) == "Solved"


def _stats(values: list[float]) -> dict[str, float]:
    import numpy as np

    a = np.asarray(values, dtype=np.float64)
    return {
        "median": round(float(np.median(a)), 2),
        "p99": round(float(np.percentile(a, 99)), 2),
        "mean": round(float(a.mean()), 2),
    }


def _per_call_proxsuite(call: dict[str, Any], joint: bool) -> tuple[list[Any], int, bool]:
    """The pre-closed-form planner: structure, templates and a new ProxQP object per call."""
    import numpy as np

    from ..planner import smoothing as sm
    from ..planner.qp import QpProblem, solve_qp

    p = call["params"]
    if joint:
        qp = _joint_problem(call)
        sol = solve_qp(qp, eps_abs=p.qp_eps_abs, eps_rel=1e-12, max_iter=p.qp_max_iter)
        return [sol.x], sol.iterations, sol.ok
    st = sm._spline_structure(
        np.diff(call["times"]), p.order, p.rho, p.continuity, p.samples_per_segment
    )
    xs, iters, ok = [], 0, True
    for k in range(3):
        tpl = sm._axis_template(
            st,
            p.v_max_m_s,
            p.a_max_m_s2,
            p.z_min_m if k == 2 else None,
            p.slack_weight if p.soft_limits else None,
        )
        g, b = sm._linear_terms(
            st, tpl.n, call["waypoints"][:, k], call["state"][:, k], tpl.A.shape[0]
        )
        sol = solve_qp(
            QpProblem(H=tpl.H, g=g, A=tpl.A, b=b, C=tpl.C, l=tpl.l, u=tpl.u),
            eps_abs=p.qp_eps_abs,
            max_iter=p.qp_max_iter,
        )
        xs.append(sol.x)
        iters += sol.iterations
        ok = ok and sol.ok
    return xs, iters, ok


def run(args: argparse.Namespace) -> dict[str, Any]:
    calls = [c for c in _record(args) if c["ok"]]
    cats = {
        "free": [c for c in calls if c["method"] == "closed_form"],
        "limits": [c for c in calls if c["method"] in ("active_set", "qp")],
        "halfspaces": [c for c in calls if c["method"] in ("joint_qp", "joint_active_set")],
    }
    clock = time.thread_time if args.timer == "cpu" else time.perf_counter
    return {cat: _category(cat, cs, args.repeats, clock) for cat, cs in cats.items()}


def _category(
    cat: str, cs: list[dict[str, Any]], repeats: int, clock: Callable[[], float]
) -> dict[str, Any]:
    import numpy as np
    from proxsuite import proxqp

    from ..planner.qp import solve_qp
    from ..planner.smoothing import SplineSmoother

    if not cs:
        return {"problems": 0}
    joint = cat == "halfspaces"
    probs = [[_joint_problem(c)] if joint else _axis_problems(c) for c in cs]
    refs = [[_reference(q) for q in ps] for ps in probs]
    smoother = SplineSmoother(cs[0]["params"])
    # closed form of every axis (the warm start the planner gives its QPs)
    cfs = []
    offs: list[Any] = []
    for c, ps in zip(cs, probs):
        grid = smoother._grid(c["times"])
        free = grid.X @ np.concatenate([c["waypoints"], c["state"]])
        if joint:
            x = np.zeros(ps[0].n)
            offsets = grid.joint_blocks()[5]
            offs.append(offsets)
            n_c = free.shape[0]
            for k in range(3):
                x[offsets[k] : offsets[k] + n_c] = free[:, k]
            cfs.append([x])
        else:
            offs.append(None)
            cfs.append(
                [
                    np.concatenate([free[:, k], np.zeros(q.n - free.shape[0])])
                    for k, q in enumerate(ps)
                ]
            )
    solvers = _Solvers()
    methods: dict[str, Callable[[int, int], tuple[Any, int, bool]]] = {}

    def keyed(
        fn: Callable[..., tuple[Any, int, bool]],
    ) -> Callable[[int, int], tuple[Any, int, bool]]:
        return lambda i, k: fn((cat, k if not joint else i), probs[i][k], cfs[i][k])

    if joint:

        def prebuilt(i: int, k: int) -> tuple[Any, int, bool]:
            sol = solve_qp(probs[i][k], x0=cfs[i][k], eps_abs=TOL, eps_rel=1e-12, max_iter=100)
            return sol.x, sol.iterations, sol.ok

        methods["proxsuite_prebuilt_warm"] = prebuilt
    else:
        methods["proxsuite_kept_cold"] = keyed(
            lambda key, q, x: solvers.proxsuite_kept(key, q, x, "cold")
        )
        methods["proxsuite_kept_warm"] = keyed(
            lambda key, q, x: solvers.proxsuite_kept(key, q, x, "warm")
        )
        methods["proxsuite_kept_prev"] = keyed(
            lambda key, q, x: solvers.proxsuite_kept(key, q, x, "prev")
        )
        methods["active_set"] = keyed(solvers.active_set)
        methods["proxsuite_kept_pdldlt"] = keyed(
            lambda key, q, x: solvers.proxsuite_kept(
                key, q, x, "warm", proxqp.dense.DenseBackend.PrimalDualLDLT
            )
        )
    for name in ("osqp", "piqp", "daqp", "quadprog", "clarabel"):
        fn = getattr(solvers, name)
        methods[name] = keyed(fn) if not joint else functools.partial(_joint_call, fn, probs, cfs)
    res_cat: dict[str, Any] = {
        "problems": len(cs),
        "qps_per_problem": len(probs[0]),
        "variables": [q.n for q in probs[0]],
        "equalities": [int(q.A.shape[0]) for q in probs[0]],
        "inequalities": [int(q.C.shape[0]) for q in probs[0]],
        "reference_polished": int(sum(r[2] for rs in refs for r in rs)),
        "reference_qps": int(sum(len(rs) for rs in refs)),
        "methods": {},
    }
    if joint:
        res_cat["halfspaces_per_problem"] = _stats([float(len(c["halfspaces"])) for c in cs])

    def record(
        name: str, times_us: list[float], iters: list[int], xs: list[list[Any]], oks: list[bool]
    ) -> None:
        dx, dobj = 0.0, 0.0
        for ps, rs, xk in zip(probs, refs, xs):
            for q, (xr, fr, _), x in zip(ps, rs, xk):
                x = np.asarray(x, dtype=np.float64)
                if name == "active_set" and np.isnan(x).all():
                    continue  # did not verify (counted in failed): the smoother runs ProxQP
                if x.shape != xr.shape or not np.isfinite(x).all():
                    dx = dobj = float("inf")
                    continue
                dx = max(dx, float(np.abs(x - xr).max()))
                dobj = max(dobj, abs(q.objective(x) - fr) / max(1.0, abs(fr)))
        res_cat["methods"][name] = {
            "time_us": _stats(times_us),
            "iterations": {"median": float(np.median(iters)), "max": int(max(iters))},
            "max_abs_dx": float(f"{dx:.3g}"),
            "max_rel_dobjective": float(f"{dobj:.3g}"),
            "failed": int(sum(not o for o in oks)),
        }

    # the planner's own call (validation, closed form, QP fallback, trajectory)
    for name in ("planner", "proxsuite_per_call", *methods):
        times_us: list[float] = []
        iters: list[int] = []
        xs: list[list[Any]] = []
        oks: list[bool] = []
        for rep in range(repeats):
            for i, c in enumerate(cs):
                if name == "planner":
                    t0 = clock()
                    r = smoother.smooth(
                        c["times"],
                        c["waypoints"],
                        c["state"][0],
                        c["state"][1],
                        c["state"][2],
                        halfspaces=c["halfspaces"],
                    )
                    dt = clock() - t0
                    xi, it_i, ok_i = _planner_vectors(r, probs[i], offs[i]), r.iterations, r.ok
                elif name == "proxsuite_per_call":
                    t0 = clock()
                    xi, it_i, ok_i = _per_call_proxsuite(c, joint)
                    dt = clock() - t0
                else:
                    fn = methods[name]
                    xi, it_i, ok_i = [], 0, True
                    t0 = clock()
                    for k in range(len(probs[i])):
                        x, it, ok = fn(i, k)
                        xi.append(x)
                        it_i += it
                        ok_i = ok_i and ok
                    dt = clock() - t0
                times_us.append(1e6 * dt)
                if rep == repeats - 1:
                    iters.append(it_i)
                    xs.append([np.array(x, dtype=np.float64) for x in xi])
                    oks.append(ok_i)
        record(name, times_us, iters, xs, oks)
    return res_cat


def _planner_vectors(res: Any, probs: list[Any], offsets: Any) -> list[Any]:
    """The smoother's answer as the QPs' variable vectors: its coefficients, and for each
    slack the optimum given them (the largest violation of the slack's rows, or 0), so its
    objective is comparable with the reference's. ``offsets`` (4,): the joint QP's axis
    blocks (None: one QP per axis)."""
    import numpy as np

    if res.trajectory is None:
        return [np.full(q.n, np.nan) for q in probs]
    c = res.trajectory.coefficients  # (N, K, 3)
    n_c = c.shape[0] * c.shape[1]
    if offsets is None:
        pieces = [(q, [(0, c[:, :, k].reshape(-1))]) for k, q in enumerate(probs)]
    else:
        pieces = [(probs[0], [(int(offsets[k]), c[:, :, k].reshape(-1)) for k in range(3)])]
    out = []
    for q, blocks in pieces:
        x = np.zeros(q.n)
        is_coef = np.zeros(q.n, bool)
        for start, col in blocks:
            x[start : start + n_c] = col
            is_coef[start : start + n_c] = True
        v = q.C @ x
        for j in np.flatnonzero(~is_coef):
            rows = np.flatnonzero(q.C[:, j])
            sign = q.C[rows, j]
            need = np.where(sign > 0, q.l[rows] - v[rows], v[rows] - q.u[rows])
            x[j] = max(0.0, float(np.max(need[np.isfinite(need)], initial=0.0)))
        out.append(x)
    return out


def main(args: argparse.Namespace) -> int:
    if args.replans < 1 or args.repeats < 1:
        print("error: --replans and --repeats must be >= 1", file=sys.stderr)
        return 2
    affinity = None if args.no_pin else pin_one_core(single_thread_env=True)
    load_start = load_average()
    import numba
    import numpy as np

    results = run(args)
    rows = []
    for cat, res in results.items():
        for name, m in res.get("methods", {}).items():
            rows.append(
                [
                    cat,
                    name,
                    m["time_us"]["median"],
                    m["time_us"]["p99"],
                    m["iterations"]["median"],
                    m["max_abs_dx"],
                    m["max_rel_dobjective"],
                    m["failed"],
                ]
            )
    out = {
        "title": "The planner's spline QPs: ProxSuite and its peers (darhp bench qp)",
        "command": (
            f"darhp bench qp --json --points {args.points} --replans {args.replans} --corners {args.corners} "
            f"--repeats {args.repeats} --timer {args.timer}"
        ),
        "table": {
            "columns": [
                "problems",
                "method",
                "median us",
                "p99 us",
                "iterations (median)",
                "max |dx|",
                "max rel. d objective",
                "failed",
            ],
            "rows": rows,
        },
        "benchmark": "qp",
        "timer": "time.thread_time (CPU)" if args.timer == "cpu" else "time.perf_counter (wall)",
        "problem_counts": {cat: res.get("problems", 0) for cat, res in results.items()},
        "one_core": affinity is not None and len(affinity) == 1,
        "cpu_affinity": affinity,
        "numba_num_threads": int(numba.config.NUMBA_NUM_THREADS),  # type: ignore[attr-defined]
        "loadavg_start": load_start,
        "loadavg_end": load_average(),
        "numpy": np.__version__,
        "solver_versions": _versions(),
        "tolerance": TOL,
        "recorded_replans": args.replans,
        "recorded_corners": args.corners,
        "repeats": args.repeats,
        "categories": results,
        "note": "time_us per problem (the three axis QPs, or the joint QP); max_abs_dx / "
        "max_rel_dobjective against the polished reference; 'planner' is SplineSmoother.smooth "
        "(closed form, else per-axis ProxQP kept between solves, else the joint QP)",
    }
    text = json.dumps(out, indent=2)
    print(text)
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            f.write(text + "\n")
    return 0


def _versions() -> dict[str, str]:
    from importlib import metadata

    out = {}
    for name in ("proxsuite", "osqp", "piqp", "daqp", "quadprog", "clarabel"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out
