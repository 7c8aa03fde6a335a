"""The detection-aware receding-horizon planner (paper Algorithm 1).

``RecedingHorizonPlanner.step(history, now_s, vehicle)`` is called by the service at its
own rate. It decides whether to replan and, if so, runs the paper's pipeline:

1. window [now, now + H] with times t_0 = now, ..., t_N = now + H (dt = H / N);
2. constant-velocity prediction of the actor poses at t_1..t_N (``planner.prediction``);
3. a view sphere of candidate viewpoints at r_d around each predicted actor centre;
4. the detectability score (render background + actor, variance ratio) and its cost
   L = ``detectability_cost(score)`` of every candidate the DAG search can reach from the
   root within its r_max (the paper prunes unreachable vertices; rendering them would be
   wasted; ``score_all_viewpoints`` scores all of them for logging);
5. the layered DAG search from the root x_c(t_0) with edges of length <= r_max and
   weights ||x_{i-1} - x_i|| + lambda L(x_i);
6. the smoothing QP through the chosen viewpoints from the initial state (p, v, a) at t_0;
7. a yaw profile that points the camera at the predicted actor centre.

Replan triggers (any of, all reported in ``StepResult.reason``): no plan yet; a new or
cleared map; a new actor cloud; the accumulated prediction error (metres, see
``planner.prediction.AccumulatedError``) above ``replan_error_threshold_m``; the plan older
than ``max_plan_age_fraction * horizon_s``; ``now_s`` before the plan's start (time went
backwards). A failed replan keeps the triggers, so the next step retries.

Initial state and root: when the current plan covers ``now_s`` and the vehicle is within
``tracking_tolerance_m`` of the plan's position there, the new plan starts from the *plan's*
state at now (position, velocity, acceleration, yaw): that is the paper's x_c(t) and makes
consecutive plans join without a jump in the setpoints (the vehicle tracks the setpoints,
not its own noisy estimate). Otherwise (first plan, the vehicle was pushed off, offboard
not yet engaged) the plan starts from the vehicle's state. ``PlanReport.initial_state_source``
says which.

Failures never raise: the DAG having no path within r_max is retried with r_max times
``r_max_relax_factor``; if that fails too because the drone is farther from every view than
that (``r_max``), the *catch-up* flies a clear path towards the nearest view at up to
``catch_up_speed_m_s`` (``_catch_up``; never the stale previous plan); for any other reason
the previous plan is kept while it still covers now (and, with a map, still keeps the
clearance on the current map), else a search runs with r_max large enough that every edge
exists. ``StepResult.error`` describes any
failure and ``StepResult.infeasible`` names the constraint that made it (see
``Infeasibility``). Exceptions are raised only for bad inputs (wrong types, NaN).

Collision and occlusion safety (``PlannerConfig.clearance_m``, 0 disables; needs a map). The
map's ``planner.clearance.ClearanceField`` (exact distance to the map's points and the filled
inside of its columns, built once per map by ``prepare_map``, in the caller's worker) is used
four times per replan:

- candidate viewpoints closer than the clearance are dropped before scoring (they are never
  rendered and lose every incoming edge; candidates below ``min_altitude_m`` are not even
  generated);
- DAG edges whose straight step comes closer than the clearance are masked out
  (``planner.dag.shortest_path(edge_mask=...)``), the root's edges included (a root already
  inside the margin may leave it, never get closer);
- the smoothed spline is checked densely with a certified bound between samples
  (``planner.safety.check_trajectory``); where it cuts a corner it is repaired by separating
  half-spaces and re-solved (``planner.safety.repair_trajectory``);
- the line of sight from every chosen viewpoint to the predicted actor centre is checked
  (``PlanReport.line_of_sight``); hidden views already cost the maximum through the render
  (``planner.detectability``: fewer than ``min_actor_px`` visible actor pixels score 0).

When the search, the QP or the repair cannot give a safe plan, the fallback chain is: the
previous plan, if it covers now and keeps the clearance on the current map; else a *hold*
plan that brakes to a hover at the root (``Plan.safety is Safety.HOLD``, indices -1), itself
checked and repaired; else no plan at all: ``StepResult.hold`` tells the caller to hold with
its own means (the service commands a hold), and the planner drops its plan. No returned
plan's trajectory violates the clearance against the map it was made from (``Plan.safety``
and ``Plan.min_clearance_m`` say how it stands).

Without a map (or without an actor cloud) lambda is 0: a plain chase along the view
spheres, and the report says so (``Note.NO_MAP``, ...). Timings (ms) per stage come from the injected ``timer``
(a callable returning seconds); the default timer returns 0.0, so the planner itself never
reads a clock. Same inputs give the same plan (no randomness anywhere).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from types import TracebackType

import numpy as np

from . import _stage_kernels as _sk
from .clearance import (
    MAX_COORD_M,
    ClearanceField,
    FieldNearest,
    build_clearance_field,
    kernel_args,
    pairs_clear,
    points_clear,
    segments_clear,
)
from .cloud import RgbCloud
from .config import PlannerConfig
from .dag import DagResult, shortest_path, shortest_path_stacked
from .detectability import PreparedActor, detectability_costs, score_viewpoints_detail
from .errors import InputError, NoFeasiblePath
from .geometry import Pose, StampedPose, VehicleState
from .outcomes import Constraint, Note, ReasonPiece, Safety, Trigger, reason_text
from .prediction import AccumulatedError, MotionFit, _observations
from .render import PreparedBackground, prepare_actor, prepare_background
from .safety import (
    NearestFn,
    RepairResult,
    TrajectoryCheck,
    check_trajectory,
    nearest_radius_m,
    repair_trajectory,
)
from .smoothing import SmoothResult, SplineSmoother
from .trajectory import PolyTrajectory
from .viewsphere import _rings, view_spheres_at
from .yaw import YawTrajectory

__all__ = [
    "CONSTRAINTS",
    "Infeasibility",
    "Plan",
    "PlanReport",
    "PreparedMap",
    "RecedingHorizonPlanner",
    "Setpoint",
    "StepResult",
    "prepare_map",
]

CATCH_UP_MARGIN_M = 1e-6
CATCH_UP_RAMP_M_S2 = (
    4.0  # the catch-up's speed ramp x 2 when the smoothing has no acceleration limit
)
NEAREST_REACH_M = 1.0  # nearest-obstacle queries look this far beyond clearance + repair margin
# the sentence of each trigger without numbers, as ``StepResult.reason`` says it
_TRIGGER_TEXT = {
    Trigger.NO_PLAN: "no plan yet",
    Trigger.NEW_MAP: "new map",
    Trigger.MAP_CLEARED: "map cleared",
    Trigger.NEW_ACTOR_CLOUD: "new actor cloud",
}
# what can make a replan infeasible (``Infeasibility.constraint``)
CONSTRAINTS = tuple(Constraint)
# the stages of ``PlanReport.timings_ms`` that partition a replan, and the side totals beside them
STAGES = ("predict", "render_score", "dag", "qp", "safety", "yaw")
SIDE_TOTALS = ("clearance_checks", "repair")


def _zero_timer() -> float:
    return 0.0


@dataclass(frozen=True, slots=True)
class Setpoint:
    """One sample of a plan, ENU.

    Attributes
    ----------
    p_enu_m, v_enu_m_s, a_enu_m_s2 : (3,) position (m), velocity (m/s), acceleration (m/s^2).
    yaw_rad : heading of the camera (body x), ENU, unwrapped radians.
    yaw_rate_rad_s : its rate, rad/s.
    """

    p_enu_m: np.ndarray
    v_enu_m_s: np.ndarray
    a_enu_m_s2: np.ndarray
    yaw_rad: float
    yaw_rate_rad_s: float


@dataclass(frozen=True, slots=True)
class PlanReport:
    """How a plan was made: the numbers behind it, for logs, status and evaluation.

    Nothing here is needed to fly the plan (``Plan`` holds that).

    Attributes
    ----------
    actor_p_enu_m : (N, 3) predicted actor centres at t_1..t_N (the view-sphere centres).
    candidates_enu_m : N arrays (M_i, 3), every candidate viewpoint of each step.
    scores : N arrays (M_i,), variance ratio of each candidate; NaN where not scored (not
        reachable within the r_max used, blocked by the clearance, or lambda = 0). The chosen
        ones are always scored when lambda > 0.
    indices : chosen candidate index per step; -1 in a hold plan (no obstacle-free path:
        the viewpoints are the root) and in a catch-up plan.
    lambda_detect : the lambda used (0 for a plain chase).
    r_max_m : the r_max the DAG search used (may be relaxed, see ``notes``).
    dag_cost : DAG path cost (m + lambda * cost).
    root_enu_m : (3,) DAG root and trajectory start.
    initial_state_source : "plan" (previous plan at t0) or "vehicle".
    qp_status : the smoothing QP's status.
    pieces : why this plan was made, in order: its triggers, then what happened on the way
        (fallbacks, lambda = 0, clearance), each a ``ReasonPiece`` (kind and sentence).
    prediction : the fitted actor motion the plan was made for (velocity, observations used,
        outliers, duplicate and out-of-order stamps, staleness).
    timings_ms : stage -> milliseconds measured with the planner's timer: ``predict``
        (prediction, view spheres, initial state), ``render_score`` (rendering and scoring the
        reachable candidates), ``dag`` (the clearance checks of candidates and steps,
        reachability and search, with its fallbacks), ``qp`` (the smoothing QP, and a hold
        plan's), ``safety`` (the trajectory's clearance check, its repair, line of sight),
        ``yaw``, ``total`` (wall time of the whole replan, about the sum of those six); and,
        not added again to ``total``: ``clearance_checks`` (every clearance query: candidates,
        steps, trajectory, line of sight; the issue's "safety checks") and ``repair`` (the
        repair's re-solves, 0 when the first curve was clear).
    blocked_viewpoints : candidates removed for being too close to the map (clearance).
    blocked_steps : edges within the r_max used that were removed because their straight
        step passes too close to the map (edges into blocked candidates not counted).
    visible_fractions : N arrays (M_i,): the share of the actor's pixels a candidate's render
        shows after occlusion by the map (``planner.detectability.ViewScores``); NaN where
        not rendered or the actor is out of frame.
    line_of_sight : per step, whether the straight line from the chosen viewpoint (the root
        for a hold plan) to the predicted actor centre keeps ``line_of_sight_radius_m`` from
        the map; all True without a map.
    repair_iterations : re-solves the repair needed (0 if none).
    """

    actor_p_enu_m: np.ndarray
    candidates_enu_m: tuple[np.ndarray, ...]
    scores: tuple[np.ndarray, ...]
    indices: tuple[int, ...]
    lambda_detect: float
    r_max_m: float
    dag_cost: float
    root_enu_m: np.ndarray
    initial_state_source: str
    qp_status: str
    pieces: tuple[ReasonPiece, ...]
    prediction: MotionFit
    timings_ms: Mapping[str, float] = field(default_factory=dict)
    blocked_viewpoints: int = 0
    blocked_steps: int = 0
    visible_fractions: tuple[np.ndarray, ...] = ()
    line_of_sight: tuple[bool, ...] = ()
    repair_iterations: int = 0

    @property
    def reason(self) -> str:
        """The human-readable reason, built from ``pieces``."""
        return reason_text(self.pieces)

    @property
    def triggers(self) -> tuple[Trigger, ...]:
        """Why the plan was made (the ``Trigger`` pieces), in order."""
        return tuple(p.kind for p in self.pieces if isinstance(p.kind, Trigger))

    @property
    def notes(self) -> tuple[Note, ...]:
        """What happened on the way (the ``Note`` pieces), in order."""
        return tuple(p.kind for p in self.pieces if isinstance(p.kind, Note))

    @property
    def chosen_scores(self) -> np.ndarray:
        """(N,) scores of the chosen viewpoints (NaN for -1 indices: hold and catch-up)."""
        return np.array(
            [s[i] if i >= 0 else np.nan for s, i in zip(self.scores, self.indices)],
            dtype=np.float64,
        )


@dataclass(frozen=True, slots=True)
class Plan:
    """A DA-RHP plan over [t0_s, t0_s + H]: what the service flies and checks.

    Attributes
    ----------
    t0_s : start of the window (the ``now_s`` of the replan), seconds.
    trajectory : position spline (``planner.trajectory.PolyTrajectory``), ENU.
    yaw : yaw profile (``planner.yaw.YawTrajectory``), ENU radians.
    times_s : (N+1,) knot times t_0..t_N, seconds.
    viewpoints_enu_m : (N, 3) chosen viewpoints at t_1..t_N (published with the path).
    safety : how the trajectory stands against the map (``planner.outcomes.Safety``):
        ``UNCHECKED`` (no map or clearance 0), ``CLEAR`` (the smoothed spline kept the
        clearance), ``REPAIRED`` (it did after ``report.repair_iterations`` re-solves with
        separating half-spaces), ``HOLD`` (a braking hold at the root, checked like the
        others; see ``report.reason``).
    min_clearance_m : a certified lower bound of the distance from the trajectory to the map
        over [t0, t_N] (``TrajectoryCheck.lower_bound_m``, capped at the radius the check
        looks within, a little over clearance + 1 m); inf when unchecked.
    report : how it was made (``PlanReport``: scores, candidates, timings, reason, ...).
    """

    t0_s: float
    trajectory: PolyTrajectory
    yaw: YawTrajectory
    times_s: np.ndarray
    viewpoints_enu_m: np.ndarray
    safety: Safety
    min_clearance_m: float
    report: PlanReport

    @property
    def t_end_s(self) -> float:
        return float(self.times_s[-1])

    def covers(self, t_s: float) -> bool:
        return float(self.times_s[0]) <= t_s <= self.t_end_s

    def sample(self, t_s: float) -> Setpoint:
        """The setpoint at ``t_s``; before t0 the start state, after t_N the trajectory's
        end behaviour (``PolyTrajectory`` holds its end state)."""
        t = max(float(t_s), float(self.times_s[0]))
        p, v, a = self.trajectory.state(t)
        return Setpoint(
            p_enu_m=p,
            v_enu_m_s=v,
            a_enu_m_s2=a,
            yaw_rad=float(self.yaw.yaw(t)),
            yaw_rate_rad_s=float(self.yaw.yaw_rate(t)),
        )


@dataclass(frozen=True, slots=True)
class StepResult:
    """What one ``step`` did.

    Attributes
    ----------
    replanned : a new plan was made this step.
    plan : the plan to fly now (new, or the previous one), or None if there is none yet.
    reason : why it replanned, or why not.
    error : a failure description (no observations, no feasible path, QP failure), else None.
    accumulated_error_m : the accumulated prediction error before this step's decision.
    hold : True when the planner has no safe plan to offer at all (not even a braking hold
        that keeps the clearance): ``plan`` is None and the caller must hold by its own means.
    infeasible : what stopped the planner from making the plan it wanted (also set when it
        fell back to the previous plan or a hold plan), else None.
    triggers : why this step replanned (empty when it did not try), in the order ``reason``
        names them.
    notes : what happened on the way when it tried (``planner.outcomes.Note``), in the order
        ``reason`` names them after the triggers.
    """

    replanned: bool
    plan: Plan | None
    reason: str
    error: str | None = None
    accumulated_error_m: float = 0.0
    hold: bool = False
    infeasible: Infeasibility | None = None
    triggers: tuple[Trigger, ...] = ()
    notes: tuple[Note, ...] = ()


@dataclass(frozen=True, slots=True)
class Infeasibility:
    """Why a replan could not give the plan it searched for.

    Attributes
    ----------
    constraint : a ``planner.outcomes.Constraint``: ``ALTITUDE`` (a step has no candidate above
        ``min_altitude_m``), ``CLEARANCE_VIEWPOINTS`` (every candidate of a step is within
        ``clearance_m`` of the map), ``CLEARANCE_STEPS`` (candidates are clear and within
        r_max, but every straight step to them passes the map too closely), ``R_MAX`` (no
        clear candidate within reach), ``QP`` (the smoothing QP failed),
        ``TRAJECTORY_CLEARANCE`` (the smoothed trajectory could not be repaired to keep the
        clearance).
    step : the 1-based prediction step concerned, or None.
    detail : a human-readable explanation with the numbers.
    """

    constraint: Constraint
    step: int | None
    detail: str


@dataclass(frozen=True, slots=True)
class PreparedMap:
    """A map made ready for the planner by ``prepare_map``.

    Attributes
    ----------
    background : the renderer's LODs and block index (``planner.render``).
    clearance : the map's clearance field, or None when ``clearance_m`` is 0.
    """

    background: PreparedBackground
    clearance: ClearanceField | None


@dataclass(slots=True)
class _State:
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    yaw: float
    source: str


def _sq_dists(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n, m) squared distances between the rows of ``a`` (n, 3) and ``b`` (m, 3)."""
    d = a[:, None, :] - b[None, :, :]
    return np.einsum("ijk,ijk->ij", d, d)


def _reach_sq(r_m: float) -> float:
    """Squared step bound a hair over ``r_m`` (inf for an infinite one), so that the walks
    over the layers here reach a superset of what ``shortest_path`` reaches within r_m."""
    return float(r_m * (1.0 + 1e-9) + 1e-9) ** 2 if math.isfinite(r_m) else math.inf


def _stack(
    root: np.ndarray, layers: Sequence[np.ndarray], grid: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The root (3,), the layers stacked (M, 3) and their row offsets (L + 1,), as the graph
    kernels of ``planner._stage_kernels`` take them (float64 C arrays: one signature). With
    ``grid``, the (L, n, 3) C array whose rows ``layers`` are, its rows without a copy."""
    root_a = np.array(root, dtype=np.float64)
    if grid is not None:
        n_layers, n, _ = grid.shape
        return root_a, grid.reshape(n_layers * n, 3), np.arange(n_layers + 1, dtype=np.int64) * n
    pts = np.concatenate(layers).astype(np.float64, copy=False) if len(layers) else np.zeros((0, 3))
    offsets = np.array([0, *itertools.accumulate(len(layer) for layer in layers)], np.int64)
    return root_a, pts, offsets


# a replan's start without a plan that covers now: read-only float64 arrays as a Plan's own
# (one knot: no segment; ``_sk.replan_start`` skips the plan), so one compiled signature
_NO_PLAN = (np.zeros(1), np.zeros((0, 6, 3)), np.zeros(1), np.zeros(1))
for _a in _NO_PLAN:
    _a.setflags(write=False)
_NO_MASKS = np.ones(0, np.bool_)  # the stacked masks of a graph without any (never read)
_NO_STACK = (
    np.zeros(3),
    np.zeros((0, 3)),
    np.zeros(1, np.int64),
)  # _Ctx.stack before _replan sets it


def _flat_masks(masks: Sequence[np.ndarray] | None) -> np.ndarray:
    """The edge masks raveled and stacked (an empty array for None)."""
    if masks is None or not len(masks):
        return np.ones(0, np.bool_)
    return np.concatenate([np.asarray(m, dtype=np.bool_).ravel() for m in masks])


def _split(flat: np.ndarray, offsets: np.ndarray) -> list[np.ndarray]:
    """Views of ``flat`` between consecutive ``offsets``."""
    bounds = offsets.tolist()
    return [flat[lo:hi] for lo, hi in zip(bounds[:-1], bounds[1:])]


def _reachable(
    root: np.ndarray,
    layers: Sequence[np.ndarray],
    r_m: float,
    edge_mask: Sequence[np.ndarray] | None = None,
) -> list[np.ndarray]:
    """Masks (M_i,) of the candidates reachable from ``root`` through the layers with steps
    <= r_m (a hair more, so that it is a superset of what ``shortest_path`` reaches) over
    edges allowed by ``edge_mask`` (as in ``shortest_path``)."""
    stack = _stack(root, layers)
    return _split(
        _reachable_flat(stack, r_m, _flat_masks(edge_mask), edge_mask is not None), stack[2]
    )


def _reachable_flat(
    stack: tuple[np.ndarray, np.ndarray, np.ndarray],
    r_m: float,
    flat_masks: np.ndarray,
    use_masks: bool,
) -> np.ndarray:
    """``_reachable`` on a ``_stack`` and stacked masks: (M,) bool over the stacked layers."""
    root_a, pts, offsets = stack
    return _sk.reachable(root_a, pts, offsets, flat_masks, use_masks, _reach_sq(r_m))


def _edge_masks(
    field: ClearanceField,
    clearance_m: float,
    root: np.ndarray,
    layers: Sequence[np.ndarray],
    r_m: float = math.inf,
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(edge masks (n_{i-1}, n_i) bool as ``shortest_path`` takes them, node masks (n_i,)
    bool: the candidate keeps the clearance). Steps are checked only between clear nodes and
    no longer than ``r_m`` (the rest are False: a search with a longer reach needs masks made
    for it); the root's always may start inside the margin (``skip_blocked_start``)."""
    stack = _stack(root, layers)
    clear, node_ok, m_off = _edge_masks_flat(field, clearance_m, stack, r_m)
    return _mask_views(clear, m_off, stack[2]), _split(node_ok, stack[2])


def _mask_views(clear: np.ndarray, m_off: np.ndarray, offsets: np.ndarray) -> list[np.ndarray]:
    """The stacked edge masks as the (n_{i-1}, n_i) views ``shortest_path`` takes."""
    sizes = [1, *np.diff(offsets).tolist()]
    return [m.reshape(sizes[i], sizes[i + 1]) for i, m in enumerate(_split(clear, m_off))]


def _edge_masks_flat(
    field: ClearanceField,
    clearance_m: float,
    stack: tuple[np.ndarray, np.ndarray, np.ndarray],
    r_m: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``_edge_masks`` on a ``_stack``: (stacked edge masks, node mask (M,), mask offsets),
    in one compiled call (``_sk.edge_masks``: the kernels of the checked queries on the same
    arrays); through the checked queries (``_edge_masks_checked``) for an empty field or
    points they refuse (which then raise ``InputError``)."""
    root_a, pts, offsets = stack
    if not field.empty and len(pts):
        ok, clear, node_ok, m_off = _sk.edge_masks(
            root_a,
            pts,
            offsets,
            _reach_sq(r_m),
            float(clearance_m),
            MAX_COORD_M,
            *kernel_args(field),
        )
        if ok:
            return clear, node_ok, m_off
    return _edge_masks_checked(field, clearance_m, stack, r_m)


def _edge_masks_checked(
    field: ClearanceField,
    clearance_m: float,
    stack: tuple[np.ndarray, np.ndarray, np.ndarray],
    r_m: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``_edge_masks_flat`` through the checked public queries, one per kind for all layers
    (the reference of the fused kernel, and its path for an empty field or bad points)."""
    root_a, pts, offsets = stack
    node_ok = points_clear(field, pts, clearance_m) if len(pts) else np.zeros(0, bool)
    m_off, flat, src, dst, n_root = _sk.candidate_steps(
        root_a, pts, offsets, node_ok, _reach_sq(r_m)
    )
    clear = np.zeros(int(m_off[-1]), np.bool_)
    if n_root:  # the root: may leave a margin it starts in
        clear[flat[:n_root]] = segments_clear(
            field, root_a[None, :], pts[dst[:n_root]], clearance_m, skip_blocked_start=True
        )[0]
    if len(flat) > n_root:  # every step between layers in one row-wise query
        clear[flat[n_root:]] = pairs_clear(field, pts[src[n_root:]], pts[dst[n_root:]], clearance_m)
    return clear, node_ok, m_off


def _count_blocked_steps(
    root: np.ndarray,
    layers: Sequence[np.ndarray],
    masks: Sequence[np.ndarray],
    node_ok: Sequence[np.ndarray],
    r_m: float,
) -> int:
    """Edges within ``r_m`` between clear nodes (the root included) that the masks remove."""
    root_a, pts, offsets = _stack(root, layers)
    ok = np.concatenate(node_ok) if len(node_ok) else np.zeros(0, bool)
    flat = _flat_masks(masks)
    return int(_sk.count_blocked(root_a, pts, offsets, ok, flat, float(r_m) ** 2))


def _count_blocked_flat(
    stack: tuple[np.ndarray, np.ndarray, np.ndarray], graph: _ClearanceGraph, r_m: float
) -> int:
    """``_count_blocked_steps`` on a ``_stack`` and its graph."""
    root_a, pts, offsets = stack
    return int(
        _sk.count_blocked(
            root_a, pts, offsets, graph.node_ok_flat, graph.flat_edges, float(r_m) ** 2
        )
    )


def _diagnose(
    root: np.ndarray,
    layers: Sequence[np.ndarray],
    node_ok: Sequence[np.ndarray] | None,
    masks: Sequence[np.ndarray] | None,
    r_m: float,
    clearance_m: float,
) -> Infeasibility:
    """Which constraint first leaves a step without a reachable candidate (walking the layers
    from the root as the DAG search does, with steps <= ``r_m``)."""
    n = len(layers)
    r2 = _reach_sq(r_m)
    prev = np.asarray(root, dtype=np.float64)[None, :]
    rows = np.zeros(1, np.int64)
    for i, layer in enumerate(layers):
        step = i + 1
        if len(layer) == 0:
            return Infeasibility(
                Constraint.ALTITUDE,
                step,
                f"step {step} of {n} has no candidate viewpoint above min_altitude_m",
            )
        ok = node_ok[i] if node_ok is not None else np.ones(len(layer), bool)
        if not ok.any():
            return Infeasibility(
                Constraint.CLEARANCE_VIEWPOINTS,
                step,
                f"all {len(layer)} candidates of step {step} of {n} are within "
                f"clearance {clearance_m:g} m of the map",
            )
        d2 = _sq_dists(prev, layer)
        within = (d2 <= r2) & ok[None, :]
        if not within.any():
            near = float(np.sqrt(d2[:, ok].min()))
            return Infeasibility(
                Constraint.R_MAX,
                step,
                f"the nearest clear candidate of step {step} of {n} is "
                f"{near:.2f} m from a reachable viewpoint of step {i}, more than r_max "
                f"{r_m:.3g} m",
            )
        allowed = within & (masks[i][rows] if masks is not None else True)
        if not allowed.any():
            return Infeasibility(
                Constraint.CLEARANCE_STEPS,
                step,
                f"every straight step within r_max {r_m:.3g} m into step {step} of {n} "
                f"({int(within.sum())} of them) passes within clearance {clearance_m:g} m "
                "of the map",
            )
        reach = np.any(allowed, axis=0)
        rows = np.flatnonzero(reach)
        prev = layer[reach]
    return Infeasibility(Constraint.R_MAX, None, "no path (diagnosis found every step reachable)")


def _corridor_layers(
    p0: np.ndarray, goal: np.ndarray, spacing_m: float, half_width_m: float, z_min_m: float
) -> tuple[list[np.ndarray], float]:
    """Layers (n_k, 3) of a search corridor from ``p0`` (3,) to ``goal`` (3,), ENU metres, and
    the step bound that joins them: one layer every <= ``spacing_m`` along the straight line
    (the last is the goal alone), each a grid across it (``spacing_m / 2`` apart, up to
    ``half_width_m`` to each side, and 0 to ``2 spacing_m`` above the line in four levels,
    never below ``z_min_m``). A path through them moves forward every step, sideways by up
    to three cells (56 degrees off the line) and up or down by up to one level."""
    d = np.asarray(goal, np.float64) - p0
    horiz = float(np.hypot(d[0], d[1]))
    k_layers = max(1, int(math.ceil(float(np.linalg.norm(d)) / spacing_m)))
    across = (
        np.array([-d[1] / horiz, d[0] / horiz, 0.0]) if horiz > 1e-9 else np.array([1.0, 0.0, 0.0])
    )
    lat = spacing_m / 2.0
    n_side = int(math.floor(half_width_m / lat))
    offsets = np.arange(-n_side, n_side + 1) * lat
    ups = np.arange(4) * (2.0 * spacing_m / 3.0)
    grid = (
        offsets[:, None, None] * across[None, None, :]
        + ups[None, :, None] * np.array([0.0, 0.0, 1.0])[None, None, :]
    ).reshape(-1, 3)
    layers = []
    for k in range(1, k_layers):
        pts = p0 + (k / k_layers) * d + grid
        pts[:, 2] = np.maximum(pts[:, 2], z_min_m)
        layers.append(pts)
    layers.append(np.asarray(goal, np.float64)[None, :].copy())
    step = float(np.linalg.norm(d)) / k_layers
    return layers, math.sqrt(
        step**2 + (3.0 * lat) ** 2 + (ups[1] if len(ups) > 1 else 0.0) ** 2
    ) * (1.0 + 1e-6)


def _along(path: np.ndarray, s_m: np.ndarray) -> np.ndarray:
    """Points (len(s_m), 3) at arc lengths ``s_m`` along the polyline ``path`` (n, 3), clamped
    to its end."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.clip(np.asarray(s_m, np.float64), 0.0, cum[-1])
    return np.column_stack([np.interp(s, cum, path[:, i]) for i in range(3)])


def _ramp_distances(times_s: np.ndarray, v0_m_s: float, v_m_s: float, a_m_s2: float) -> np.ndarray:
    """Distance covered by ``times_s`` (from 0) speeding up from ``v0_m_s`` towards ``v_m_s``
    at ``a_m_s2`` (slowing down at it when already faster)."""
    t = np.asarray(times_s, np.float64)
    t_ramp = abs(v_m_s - v0_m_s) / a_m_s2
    sign = 1.0 if v_m_s >= v0_m_s else -1.0
    tr = np.minimum(t, t_ramp)
    return v0_m_s * tr + 0.5 * sign * a_m_s2 * tr**2 + v_m_s * np.maximum(t - t_ramp, 0.0)


class Stopwatch:
    """Stage times of one replan, in milliseconds, on the planner's injected timer.

    ``lap(stage)`` books the time since the previous lap (or the start) to ``stage``, less
    what ``carve`` booked meanwhile to stages of their own: the laps and carved stages
    partition the replan, and ``finish()`` sets ``total`` to their sum. ``tally(key)`` books
    a side total that overlaps the stages (``clearance_checks``, ``repair``).
    """

    __slots__ = ("_timer", "_start", "_mark", "_carved", "ms")

    def __init__(self, timer: Callable[[], float]) -> None:
        self._timer = timer
        self._start = self._mark = timer()
        self._carved = 0.0  # seconds carved out since the last lap
        self.ms: dict[str, float] = {}

    def lap(self, stage: str) -> None:
        t = self._timer()
        self._book(stage, t - self._mark - self._carved)
        self._mark = t
        self._carved = 0.0

    def carve(self, stage: str) -> _Block:
        """``with watch.carve(stage):`` times the block as ``stage``, taken out of the lap it
        falls in."""
        return _Block(self, stage, True)

    def tally(self, key: str) -> _Block:
        """``with watch.tally(key):`` times the block into the side total ``key`` (the laps
        still count it)."""
        return _Block(self, key, False)

    def finish(self) -> dict[str, float]:
        """Every stage (0 where it did not run), the side totals and ``total`` (start to the
        last lap)."""
        out = {s: self.ms.get(s, 0.0) for s in STAGES}
        out.update({k: self.ms.get(k, 0.0) for k in SIDE_TOTALS})
        out["total"] = 1e3 * (self._mark - self._start)
        return out

    def _book(self, key: str, seconds: float) -> None:
        self.ms[key] = self.ms.get(key, 0.0) + 1e3 * seconds


class _Block:
    """The timed block of ``Stopwatch.carve`` / ``tally``: a plain context manager (a
    generator-based one costs microseconds per block; a replan times a dozen)."""

    __slots__ = ("_watch", "_key", "_carve", "_t")

    def __init__(self, watch: Stopwatch, key: str, carve: bool) -> None:
        self._watch = watch
        self._key = key
        self._carve = carve
        self._t = 0.0

    def __enter__(self) -> None:
        self._t = self._watch._timer()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        watch = self._watch
        dt = watch._timer() - self._t
        watch._book(self._key, dt)
        if self._carve:
            watch._carved += dt


class _ClearanceGraph:
    """The map's verdict on one replan's candidates, made for steps up to ``reach_m``:
    ``flat_edges`` the stacked edge masks (layer i's (n_{i-1}, n_i) block at
    ``mask_offsets[i]``), ``node_ok_flat`` (M,) over the stacked candidates (the candidate
    keeps the clearance), and, made when first asked for (only the checked search and the
    diagnosis of a failure read them), ``edges`` and ``node_ok``: their views per step as
    ``shortest_path`` takes them."""

    __slots__ = ("flat_edges", "mask_offsets", "node_ok_flat", "reach_m", "_offsets", "_edges")

    def __init__(
        self,
        masks: tuple[np.ndarray, np.ndarray, np.ndarray],
        offsets: np.ndarray,
        reach_m: float,
    ) -> None:
        """From ``_edge_masks_flat``'s result on the stack with these row ``offsets``."""
        self.flat_edges, self.node_ok_flat, self.mask_offsets = masks
        self.reach_m = reach_m
        self._offsets = offsets
        self._edges: list[np.ndarray] | None = None

    def extend(self, masks: tuple[np.ndarray, np.ndarray, np.ndarray], reach_m: float) -> None:
        """The edge masks checked again for steps up to a longer ``reach_m``."""
        self.flat_edges, _, self.mask_offsets = masks
        self.reach_m = reach_m
        self._edges = None

    @property
    def edges(self) -> list[np.ndarray]:
        if self._edges is None:
            self._edges = _mask_views(self.flat_edges, self.mask_offsets, self._offsets)
        return self._edges

    @property
    def node_ok(self) -> list[np.ndarray]:
        return _split(self.node_ok_flat, self._offsets)

    @property
    def blocked_viewpoints(self) -> int:
        return len(self.node_ok_flat) - int(np.count_nonzero(self.node_ok_flat))


@dataclass(slots=True)
class _Search:
    """What the DAG search found: the path (None: nothing within any reach tried), the r_max
    it used, notes for the reason, and why not."""

    dag: DagResult | None
    r_used_m: float
    notes: list[ReasonPiece]
    why: Infeasibility | None = None


@dataclass(frozen=True, slots=True)
class _Safe:
    """How a smoothed trajectory stands against the map (``_make_safe``): ``status``
    UNCHECKED (no field), CLEAR, REPAIRED, or None when it could not be made safe (then
    ``check`` is the first curve's and ``failed`` the repair that says why)."""

    status: Safety | None  # None: could not be made safe
    result: SmoothResult
    check: TrajectoryCheck | None
    iterations: int = 0
    failed: RepairResult | None = None


class _Scorer:
    """Renders and scores a replan's candidates on demand, each at most once: ``costs(r, graph)``
    gives the node costs (M,) over the stacked candidates (``ctx.stack``) for a search with
    reach ``r`` (only the candidates reachable within it over the graph's edges, and clear
    of the map, are rendered; the others cost as a view without the actor). Scores and
    visible fractions accumulate in ``ctx.scores`` / ``ctx.visible`` (views of
    ``ctx.scores_flat`` / ``ctx.visible_flat``)."""

    def __init__(
        self, planner: RecedingHorizonPlanner, ctx: _Ctx, node_ok: np.ndarray | None
    ) -> None:
        self._planner = planner
        self._ctx = ctx
        self._node_ok = node_ok

    def costs(self, r_m: float, graph: _ClearanceGraph | None) -> np.ndarray:
        ctx = self._ctx
        if ctx.lam == 0.0:
            return np.zeros(len(ctx.scores_flat))
        with ctx.watch.carve("render_score"):
            self._render(r_m, graph)
        # an unscored node (unreachable within r) gets the cost of a view without the actor
        params = self._planner.config.detectability
        if params.cost == "range":  # detectability_costs' kernel on the stacked scores
            return _sk.range_costs(
                ctx.scores_flat,
                float(params.hidden_cost_factor),
                float(params.cost_span_floor_fraction),
            )
        return np.concatenate(detectability_costs(ctx.scores, params))

    def _render(self, r_m: float, graph: _ClearanceGraph | None) -> None:
        pl, ctx = self._planner, self._ctx
        cfg = pl.config
        if cfg.score_all_viewpoints:
            want = np.ones(len(ctx.scores_flat), bool)
        else:
            want = _reachable_flat(
                ctx.stack,
                r_m,
                graph.flat_edges if graph is not None else _NO_MASKS,
                graph is not None,
            )
        if self._node_ok is not None:  # blocked candidates can never be chosen: not rendered
            want &= self._node_ok
        todo_flat = want & np.isnan(ctx.scores_flat)
        if not todo_flat.any():
            return
        todo = _split(todo_flat, ctx.stack[2])
        assert pl._background is not None and pl._actor is not None
        raw = score_viewpoints_detail(
            pl._camera,
            pl._background,
            pl._actor,
            ctx.actor_poses,
            [layer[t] for layer, t in zip(ctx.layers, todo)],
            cfg.detectability,
            target_height_m=cfg.view_sphere.target_height_m,
        )
        for sc, vis, t, r in zip(ctx.scores, ctx.visible, todo, raw):
            sc[t] = np.asarray(r.scores, dtype=np.float64)
            vis[t] = np.asarray(r.visible_fraction, dtype=np.float64)


def prepare_map(cloud: RgbCloud, config: PlannerConfig) -> PreparedMap:
    """Prepare a map (ENU) for ``config``: the renderer's LODs and block index and, with
    ``config.clearance_m > 0``, the clearance field of every point. Seconds at 10^5..10^6
    points, so a real-time caller runs it in a worker and hands the result to
    ``set_prepared_map`` (the planner keeps the old map until then)."""
    if not isinstance(cloud, RgbCloud):
        raise InputError(f"map must be an RgbCloud, got {type(cloud).__name__}")
    background = prepare_background(cloud, config.render)
    field = (
        build_clearance_field(cloud.xyz, voxel_m=config.clearance_voxel_m)
        if config.clearance_m > 0
        else None
    )
    return PreparedMap(background, field)


class RecedingHorizonPlanner:
    """DA-RHP (see the module docstring for the algorithm, triggers and fallbacks).

    Parameters
    ----------
    config : PlannerConfig
    timer : callable returning seconds (e.g. ``time.perf_counter``) for the stage timings;
        default returns 0.0 (timings are then 0).

    Not thread-safe: call every method from one thread (the service's planner thread).
    """

    def __init__(self, config: PlannerConfig, timer: Callable[[], float] | None = None) -> None:
        if not isinstance(config, PlannerConfig):
            raise TypeError(f"config must be a PlannerConfig, got {type(config).__name__}")
        self.config = config
        self._timer: Callable[[], float] = timer if timer is not None else _zero_timer
        self._camera = config.render.camera()
        self._smoother = SplineSmoother(
            config.smoothing
        )  # keeps the QP's matrices for the knot grid
        # made once: the view-sphere ring offsets (see _predict) and the yaw rate limit
        self._rings = _rings(config.view_sphere)
        self._yaw_rate_max_rad_s = float(config.yaw.yaw_rate_max_rad_s)
        self._background: PreparedBackground | None = None
        self._field: ClearanceField | None = None
        self._clear_m = 0.0  # the clearance enforced on the current field (config + any pad)
        self._actor: PreparedActor | None = None
        self._plan: Plan | None = None
        self._prev_checked: tuple[tuple[int, float, int, float], bool] | None = None  # (key, ok)
        self._acc = AccumulatedError()
        self._pending: dict[Trigger, None] = {}  # replan triggers from the inputs, an ordered set
        self.map_prepare_ms = 0.0
        self.counters: dict[str, int] = {
            "steps": 0,
            "replans": 0,
            "no_observations": 0,
            "dag_relaxed": 0,
            "dag_catch_up": 0,
            "dag_failed_kept_plan": 0,
            "qp_failed_kept_plan": 0,
            "qp_limits_relaxed": 0,
            "stale_history": 0,
            "clearance_blocked_viewpoints": 0,
            "clearance_blocked_steps": 0,
            "trajectory_repaired": 0,
            "trajectory_unrepairable": 0,
            "previous_plan_unsafe": 0,
            "hold_plans": 0,
            "no_safe_plan": 0,
            "line_of_sight_blocked": 0,
        }

    # ----------------------------------------------------------------- inputs
    @property
    def plan(self) -> Plan | None:
        """The current plan (None before the first successful replan, or after the planner
        found no safe plan at all)."""
        return self._plan

    @property
    def has_map(self) -> bool:
        return self._background is not None

    @property
    def clearance_field(self) -> ClearanceField | None:
        """The clearance field of the current map (None without a map or with clearance 0)."""
        return self._field

    @property
    def clearance_m(self) -> float:
        """The clearance enforced against ``clearance_field`` (0 when none)."""
        return self._clear_m if self._field is not None else 0.0

    @property
    def accumulated_error_m(self) -> float:
        return self._acc.total_m

    def set_map(self, cloud: RgbCloud | None) -> None:
        """Use a new background map (ENU) from the next replan, or none (plain chase).

        The map is prepared (``prepare_map``) here, in the caller; ``map_prepare_ms`` holds
        the time it took on the planner's timer. That takes seconds for 10^5..10^6 points: a
        real-time caller prepares in a worker and hands the result to ``set_prepared_map``.
        """
        if cloud is None:
            self._background = None
            self._field = None
            self._pending[Trigger.MAP_CLEARED] = None
            return
        if not isinstance(cloud, RgbCloud):
            raise TypeError(f"map must be an RgbCloud or None, got {type(cloud).__name__}")
        t0 = self._timer()
        prepared = prepare_map(cloud, self.config)
        self.map_prepare_ms = 1e3 * (self._timer() - t0)
        self.set_prepared_map(prepared)

    def prepare_map(self, cloud: RgbCloud) -> PreparedMap:
        """``prepare_map(cloud, self.config)``: touches no planner state, so a worker thread
        may call it while this planner keeps planning on the old map."""
        return prepare_map(cloud, self.config)

    def set_prepared_map(self, prepared: PreparedMap) -> None:
        """Use a map already prepared by ``prepare_map`` (e.g. in a worker thread: preparing
        a large map takes long for a control loop), from the next replan."""
        cfg = self.config
        if not isinstance(prepared, PreparedMap):
            raise TypeError(
                "expected a PreparedMap from prepare_map (not a bare PreparedBackground), "
                f"got {type(prepared).__name__}"
            )
        if cfg.clearance_m > 0 and prepared.clearance is None:
            raise InputError(
                "the map was prepared without a clearance field but clearance_m is "
                f"{cfg.clearance_m:g} m; prepare it with this planner's config"
            )
        self._background = prepared.background
        self._field = prepared.clearance if cfg.clearance_m > 0 else None
        self._clear_m = cfg.clearance_m
        self._pending[Trigger.NEW_MAP] = None

    def set_actor_cloud(self, cloud: RgbCloud) -> None:
        """The actor's appearance model P_a, in the actor body frame."""
        if not isinstance(cloud, RgbCloud):
            raise TypeError(f"actor cloud must be an RgbCloud, got {type(cloud).__name__}")
        self._actor = PreparedActor(*prepare_actor(cloud, self.config.render))
        self._pending[Trigger.NEW_ACTOR_CLOUD] = None

    # ------------------------------------------------------------------ step
    def step(
        self, history: Sequence[StampedPose], now_s: float, vehicle: VehicleState
    ) -> StepResult:
        """Decide whether to replan at ``now_s`` and do it (see module docstring).

        Parameters
        ----------
        history : recent actor observations (ENU), any order.
        now_s : current time on the observations' clock, seconds.
        vehicle : current drone state (ENU).
        """
        now = self._check_step_inputs(history, now_s, vehicle)
        self.counters["steps"] += 1
        if len(history) == 0:
            return self._no_observations()
        acc = self._acc.update(history)
        cfg = self.config
        said = {t: _TRIGGER_TEXT[t] for t in self._pending}  # trigger -> its sentence
        if self._plan is None:
            said = {Trigger.NO_PLAN: _TRIGGER_TEXT[Trigger.NO_PLAN], **said}
        else:
            age = now - self._plan.t0_s
            if acc > cfg.replan_error_threshold_m:
                said[Trigger.ACCUMULATED_ERROR] = (
                    f"accumulated error {acc:.3f} m > {cfg.replan_error_threshold_m:g} m"
                )
            max_age = cfg.max_plan_age_fraction * cfg.horizon_s
            if age > max_age:
                said[Trigger.PLAN_AGE] = f"plan age {age:.3f} s > {max_age:g} s"
            if age < 0:
                said[Trigger.TIME_BACKWARDS] = (
                    f"time went backwards ({age:.3f} s before the plan start)"
                )
        if not said:
            return StepResult(
                False, self._plan, f"plan still valid (accumulated error {acc:.3f} m)", None, acc
            )
        # the result names the triggers (StepResult.triggers: ctx.trigger_kinds)
        return self._replan(
            history, now, vehicle, tuple(ReasonPiece(t, x) for t, x in said.items()), acc
        )

    def _no_observations(self) -> StepResult:
        """What a step or a forced replan returns without observations: the plan kept,
        counted."""
        self.counters["no_observations"] += 1
        return StepResult(
            False, self._plan, "no actor observations", "no actor observations", self._acc.total_m
        )

    def replan(
        self,
        history: Sequence[StampedPose],
        now_s: float,
        vehicle: VehicleState,
        reason: str = "forced",
    ) -> StepResult:
        """Replan now regardless of the triggers (benchmarks, operator request)."""
        now = self._check_step_inputs(history, now_s, vehicle)
        if len(history) == 0:
            return self._no_observations()
        acc = self._acc.update(history)
        return self._replan(history, now, vehicle, (ReasonPiece(Trigger.FORCED, reason),), acc)

    # -------------------------------------------------------------- internals
    @staticmethod
    def _check_step_inputs(
        history: Sequence[StampedPose], now_s: float, vehicle: VehicleState
    ) -> float:
        if not isinstance(vehicle, VehicleState):
            raise TypeError(f"vehicle must be a VehicleState, got {type(vehicle).__name__}")
        if isinstance(now_s, bool) or not isinstance(now_s, int | float | np.floating | np.integer):
            raise TypeError(f"now_s must be a number of seconds, got {type(now_s).__name__}")
        if not math.isfinite(float(now_s)):
            raise InputError(f"now_s {now_s} is not finite")
        if isinstance(history, str | bytes) or not isinstance(history, Sequence):
            raise TypeError(
                f"history must be a sequence of StampedPose, got {type(history).__name__}"
            )
        return float(now_s)

    # ----------------------------------------------------------------- replan
    def _replan(
        self,
        history: Sequence[StampedPose],
        now: float,
        vehicle: VehicleState,
        triggers: tuple[ReasonPiece, ...],
        acc: float,
    ) -> StepResult:
        """The pipeline, stage by stage: predict -> candidates -> (clearance graph) -> score
        and search -> smooth -> make safe -> yaw (in ``_finish``); a stage that gives nothing
        hands over to the fallback chain (``_recover``)."""
        ctx = self._predict(history, now, vehicle, triggers, acc, Stopwatch(self._timer))
        ctx.stack = _stack(ctx.x0.p, ctx.layers, ctx.grid)
        graph = self._clearance_graph(ctx)
        found = self._search(
            ctx, graph, _Scorer(self, ctx, graph.node_ok_flat if graph is not None else None)
        )
        self._note_search(ctx, graph, found)
        ctx.watch.lap("dag")  # node and edge checks and the blocked-step count included
        if found.dag is None:
            assert found.why is not None
            return self._recover(ctx, found.why)
        dag = found.dag
        res = self._smooth(ctx, dag.points)
        if not res.ok or res.trajectory is None:
            self.counters["qp_failed_kept_plan"] += 1
            return self._fallback(
                ctx, Infeasibility(Constraint.QP, None, f"smoothing QP failed ({res.detail})")
            )
        if res.status != "solved":
            self.counters["qp_limits_relaxed"] += 1
            ctx.notes.append(ReasonPiece(Note.QP_LIMITS_RELAXED, f"QP {res.status}: {res.detail}"))
        safe = self._make_safe(ctx, np.asarray(dag.points), res)
        if not safe.status:
            return self._fallback(ctx, self._unsafe_why(ctx, safe))
        if safe.status == Safety.REPAIRED:
            ctx.notes.append(
                ReasonPiece(
                    Note.TRAJECTORY_REPAIRED,
                    f"trajectory repaired to keep clearance {self._clear_m:g} m "
                    f"({safe.iterations} re-solve(s))",
                )
            )
        return self._finish(ctx, dag, safe, safe.status, None)

    def _predict(
        self,
        history: Sequence[StampedPose],
        now: float,
        vehicle: VehicleState,
        triggers: tuple[ReasonPiece, ...],
        acc: float,
        watch: Stopwatch,
    ) -> _Ctx:
        """Stages 1-3: the knot times, the actor's predicted poses and centres, the view
        spheres around them, lambda and the initial state (the DAG's root)."""
        cfg = self.config
        # one compiled pass (``_sk.replan_start``): the fit, the knots t_0..t_N, predicted
        # body origins (feet) and centres at t_1..t_N, the view spheres around them
        # (view_spheres_at below when a ring must be lifted, dropped or merged), the state of
        # the current plan at now and the steps' unscored buffers; the history's types were
        # checked by self._acc.update
        vs = cfg.view_sphere
        ring, lowest_dz, distinct = self._rings
        params = cfg.prediction
        obs = _observations(history, params, now)
        plan = self._plan
        if plan is not None and plan.covers(now):
            traj, yaw_traj = plan.trajectory, plan.yaw
            knots, coeffs, yaw_t, yaw_v = (
                traj.times,
                traj.coefficients,
                yaw_traj.times,
                yaw_traj.yaw_rad,
            )
            t_plan = max(now, float(plan.times_s[0]))
        else:  # no plan that covers now: the kernel skips it (one knot)
            knots, coeffs, yaw_t, yaw_v, t_plan = *_NO_PLAN, now
        args = (
            *obs.kernel_args(params),
            float(params.min_speed_m_s),
            *obs.newest.pose.q_wxyz.tolist(),
            float(now),
            int(cfg.n_steps),
            float(cfg.horizon_s),
            float(vs.target_height_m),
            ring,
            knots,
            coeffs,
            yaw_t,
            yaw_v,
            t_plan,
            *vehicle.p_enu_m.tolist(),
        )
        out = _sk.replan_start(*args)
        p_ref, v, q, n_out, times, feet, centres, spheres, z_min, pva, dist, yaw0, unscored = out
        fit = obs.motion_fit(params, p_ref, v, n_out, q)
        notes: list[ReasonPiece] = []
        if fit.stale:
            self.counters["stale_history"] += 1
            notes.append(
                ReasonPiece(
                    Note.STALE_OBSERVATIONS,
                    f"stale observations ({fit.age_s:.2f} s old): actor held at its last position",
                )
            )
        pred_notes = [
            f"{n} {what}"
            for n, what in (
                (fit.n_outliers, "outlier(s) dropped"),
                (fit.n_duplicates, "duplicate stamp(s) dropped"),
                (fit.n_out_of_order, "out-of-order observation(s) sorted"),
            )
            if n
        ]
        if pred_notes:
            notes.append(
                ReasonPiece(Note.PREDICTION_CLEANED, "prediction: " + ", ".join(pred_notes))
            )
        # every step's scores and visible fractions in one buffer (NaN: not scored), a view per
        # step
        grid = None  # the view spheres as one (N, M, 3) array when they are the layers
        if distinct and z_min + lowest_dz >= vs.min_altitude_m:
            grid = spheres
            layers = list(spheres)
            scores, visible = list(unscored[0]), list(unscored[1])
            flat = unscored.reshape(2, -1)  # a view: the per-step arrays are its rows' pieces
        else:
            layers = view_spheres_at(centres, vs)
            bounds = [0, *itertools.accumulate(len(layer) for layer in layers)]
            flat = np.full((2, bounds[-1]), np.nan)
            scores = [flat[0, lo:hi] for lo, hi in zip(bounds[:-1], bounds[1:])]
            visible = [flat[1, lo:hi] for lo, hi in zip(bounds[:-1], bounds[1:])]
        lam = cfg.lambda_detect
        if self._background is None:
            lam = 0.0
            notes.append(ReasonPiece(Note.NO_MAP, "no map: chasing without detectability"))
        elif self._actor is None:
            lam = 0.0
            notes.append(
                ReasonPiece(Note.NO_ACTOR_CLOUD, "no actor cloud: chasing without detectability")
            )
        elif lam == 0.0:
            notes.append(ReasonPiece(Note.PLAIN_CHASE, "lambda_detect = 0: plain chase"))
        if len(knots) > 1 and dist <= cfg.tracking_tolerance_m:  # tracking: Plan.sample(now)
            x0 = _State(pva[0], pva[1], pva[2], float(yaw0), "plan")
        else:
            x0 = _State(
                vehicle.p_enu_m.copy(),
                vehicle.v_enu_m_s.copy(),
                vehicle.a_enu_m_s2.copy(),
                float(vehicle.yaw_rad),
                "vehicle",
            )
        ctx = _Ctx(
            now=now,
            acc=acc,
            triggers=triggers,
            notes=notes,
            times=times,
            fit=fit,
            feet=feet,
            centres=centres,
            layers=layers,
            lam=lam,
            x0=x0,
            watch=watch,
            scores=scores,
            visible=visible,
            scores_flat=flat[0],
            visible_flat=flat[1],
            grid=grid,
        )
        watch.lap("predict")
        return ctx

    def _clearance_graph(self, ctx: _Ctx) -> _ClearanceGraph | None:
        """Which candidates and steps keep the clearance (None without a map's field), for
        the steps the strict search can take (``_search`` extends it for longer reaches when
        the relaxed search or the catch-up runs: most replans never need those checked)."""
        field = self._active_field()
        if field is None:
            return None
        reach = self.config.r_max_m
        with ctx.watch.tally("clearance_checks"):
            masks = _edge_masks_flat(field, self._clear_m, ctx.stack, reach)
        return _ClearanceGraph(masks, ctx.stack[2], reach)

    def _extend_graph(self, ctx: _Ctx, graph: _ClearanceGraph | None, reach_m: float) -> None:
        """Check the steps up to ``reach_m`` too (a search with a longer reach needs them)."""
        if graph is None or graph.reach_m >= reach_m:
            return
        field = self._active_field()
        assert field is not None
        with ctx.watch.tally("clearance_checks"):
            graph.extend(_edge_masks_flat(field, self._clear_m, ctx.stack, reach_m), reach_m)

    def _consistency_costs(self, ctx: _Ctx) -> np.ndarray | None:
        """``consistency_weight`` times, for every stacked candidate (``ctx.stack``), the distance (m)
        between its offset from the predicted actor centre and the previous plan's offset at
        that step's time (interpolated between the previous plan's knots, its first or last
        one outside them). None without a weight or a previous plan that chose viewpoints."""
        kappa = self.config.consistency_weight
        prev = self._plan
        if kappa <= 0 or prev is None:
            return None
        chosen = prev.report.indices
        if len(chosen) == 0 or min(chosen) < 0:
            return None
        t_prev = np.asarray(prev.times_s, dtype=np.float64)[1:]
        off_prev = np.asarray(prev.viewpoints_enu_m) - np.asarray(prev.report.actor_p_enu_m)
        if off_prev.shape != (len(t_prev), 3) or not np.isfinite(off_prev).all():
            return None
        # every step at once, compiled (np.interp's arithmetic; tested bit-identical)
        _, pts, offsets = ctx.stack
        return _sk.consistency_costs(
            np.array(t_prev),
            np.array(off_prev, dtype=np.float64, order="C"),
            np.array(ctx.times[1:]),
            np.array(ctx.centres, dtype=np.float64, order="C"),
            pts,
            offsets,
            float(kappa),
        )

    def _search(self, ctx: _Ctx, graph: _ClearanceGraph | None, scorer: _Scorer) -> _Search:
        """Stages 4-5: score the reachable candidates and search the DAG, with the search's own
        fallbacks (r_max relaxed, then every edge allowed). ``dag`` None with ``why`` means:
        the caller's fallback chain takes over."""
        cfg = self.config
        root, layers, lam = ctx.x0.p, ctx.layers, ctx.lam

        def edges() -> list[np.ndarray] | None:
            return graph.edges if graph is not None else None

        def diagnose(r_m: float) -> Infeasibility:
            node_ok = graph.node_ok if graph is not None else None
            return _diagnose(root, layers, node_ok, edges(), r_m, self._clear_m)

        steady = self._consistency_costs(ctx) if lam > 0 else None

        def attempt(r_m: float) -> DagResult:
            # the stacked layers and masks straight to the search's kernel; on a failure the
            # checked search on the same layers raises what names the cause
            costs = scorer.costs(r_m, graph)
            weight = lam
            if steady is not None:
                costs, weight = lam * costs + steady, 1.0
            root_a, pts, offsets = ctx.stack
            res = shortest_path_stacked(
                root_a,
                pts,
                offsets,
                costs,
                graph.flat_edges if graph is not None else None,
                graph.mask_offsets if graph is not None else None,
                r_m,
                weight,
            )
            if res is not None:
                return res
            return shortest_path(root, layers, _split(costs, offsets), r_m, weight, edges())

        if any(len(layer) == 0 for layer in layers):
            return _Search(None, cfg.r_max_m, [], diagnose(cfg.r_max_m))
        try:
            return _Search(attempt(cfg.r_max_m), cfg.r_max_m, [])
        except NoFeasiblePath as exc:
            first = str(exc)
        r_relaxed = cfg.r_max_m * cfg.r_max_relax_factor
        self._extend_graph(ctx, graph, r_relaxed)
        try:
            res = attempt(r_relaxed)
            self.counters["dag_relaxed"] += 1
            return _Search(
                res,
                r_relaxed,
                [
                    ReasonPiece(
                        Note.R_MAX_RELAXED,
                        f"no path within r_max {cfg.r_max_m:g} m ({first}); "
                        f"relaxed to {r_relaxed:g} m",
                    )
                ],
            )
        except NoFeasiblePath:
            pass
        why = diagnose(r_relaxed)
        if why.constraint == Constraint.R_MAX or self._previous_if_safe(ctx.now) is not None:
            # r_max: far from every reachable view; the caller flies the catch-up, never the
            # stale previous plan
            return _Search(None, r_relaxed, [], why)
        # no usable plan; allow every edge so the drone heads for the actor
        pts = [root[None, :], *layers]
        r_catch = (
            max(
                float(np.max(np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)))
                for a, b in zip(pts[:-1], pts[1:])
            )
            + CATCH_UP_MARGIN_M
        )
        r_catch = max(r_catch, r_relaxed)
        self._extend_graph(ctx, graph, r_catch)
        try:
            res = attempt(r_catch)
        except NoFeasiblePath:
            # nothing obstacle-free at any reach (without masks every edge exists)
            return _Search(None, r_catch, [], diagnose(r_catch))
        self.counters["dag_catch_up"] += 1
        return _Search(
            res,
            r_catch,
            [
                ReasonPiece(
                    Note.EVERY_EDGE,
                    f"catch-up: viewpoints out of reach within {r_relaxed:g} m; "
                    f"searched with r_max {r_catch:.3g} m",
                )
            ],
        )

    def _note_search(self, ctx: _Ctx, graph: _ClearanceGraph | None, found: _Search) -> None:
        """Count and name what the clearance removed, and the search's fallbacks."""
        ctx.r_used = found.r_used_m
        if graph is not None:
            ctx.blocked_vp = graph.blocked_viewpoints
            self.counters["clearance_blocked_viewpoints"] += ctx.blocked_vp
            ctx.blocked_steps = _count_blocked_flat(ctx.stack, graph, found.r_used_m)
            self.counters["clearance_blocked_steps"] += ctx.blocked_steps
            if ctx.blocked_vp or ctx.blocked_steps:
                ctx.notes.append(
                    ReasonPiece(
                        Note.CLEARANCE_BLOCKED,
                        f"clearance {self.config.clearance_m:g} m: {ctx.blocked_vp} candidate(s) "
                        f"and {ctx.blocked_steps} step(s) blocked",
                    )
                )
        ctx.notes.extend(found.notes)

    def _smooth(self, ctx: _Ctx, waypoints: np.ndarray) -> SmoothResult:
        """Stage 6: the smoothing QP from the initial state through ``waypoints`` (N, 3)."""
        x0 = ctx.x0  # the planner's own inputs: finite, increasing knots (see smooth_trusted)
        res = self._smoother.smooth_trusted(ctx.times, waypoints, np.array([x0.p, x0.v, x0.a]))
        ctx.watch.lap("qp")
        return res

    def _unsafe_why(self, ctx: _Ctx, safe: _Safe) -> Infeasibility:
        chk, failed = safe.check, safe.failed
        where = (
            ""
            if chk is None or not math.isfinite(chk.first_violation_t_s)
            else (f" at t0 + {chk.first_violation_t_s - ctx.now:.2f} s")
        )
        start = (
            "far"
            if chk is None or not math.isfinite(chk.start_distance_m)
            else f"{chk.start_distance_m:.2f} m"
        )
        dist = "" if chk is None else f" (closest {chk.min_distance_m:.2f} m, start {start})"
        return Infeasibility(
            Constraint.TRAJECTORY_CLEARANCE,
            None,
            f"the smoothed trajectory comes within clearance {self._clear_m:g} m of the map"
            f"{where}{dist}; repair: {failed.detail if failed is not None else 'none'}",
        )

    # ------------------------------------------------------------ fallbacks
    def _recover(self, ctx: _Ctx, why: Infeasibility) -> StepResult:
        """The search found nothing: far from every view (r_max) -> the catch-up corridor;
        otherwise the fallback chain (previous plan, hold, none)."""
        if why.constraint == Constraint.R_MAX:
            return self._catch_up(ctx, why)
        if why.constraint not in (Constraint.CLEARANCE_VIEWPOINTS, Constraint.CLEARANCE_STEPS):
            self.counters["dag_failed_kept_plan"] += 1
        return self._fallback(ctx, why)

    def _catch_up(self, ctx: _Ctx, why: Infeasibility) -> StepResult:
        """Far from every reachable view: fly towards the nearest clear view of the last step
        along a clear path (``_corridor_layers``, searched like the DAG with the clearance
        masks), at up to ``catch_up_speed_m_s``. The plan's waypoints are spaced by that speed
        along the path, so the drone closes the gap at a bounded speed and the next replans
        (every half horizon) walk on from where it is."""
        cfg = self.config
        field = self._active_field()
        p0 = np.asarray(ctx.x0.p, dtype=np.float64)
        last = ctx.layers[-1]
        ok = (
            points_clear(field, last, self._clear_m)
            if field is not None
            else np.ones(len(last), bool)
        )
        if not ok.any():
            return self._fallback(ctx, why)
        goals = last[ok]
        goal = goals[int(np.argmin(np.linalg.norm(goals - p0, axis=1)))]
        layers, r = _corridor_layers(
            p0, goal, 0.5 * cfg.r_max_m, cfg.catch_up_half_width_m, cfg.min_altitude_m
        )
        masks = None
        if field is not None:
            with ctx.watch.tally("clearance_checks"):
                masks = _edge_masks(field, self._clear_m, p0, layers, r)[0]
        try:
            path = shortest_path(
                p0, layers, [np.zeros(len(layer)) for layer in layers], r, 0.0, masks
            )
        except NoFeasiblePath:
            return self._fallback(
                ctx,
                Infeasibility(
                    Constraint.CLEARANCE_STEPS,
                    None,
                    f"{why.detail}; catch-up: no clear path within "
                    f"{cfg.catch_up_half_width_m:g} m of the straight line to the nearest view",
                ),
            )
        poly = np.vstack([p0[None, :], path.points])
        n = len(ctx.layers)
        sm = cfg.smoothing
        speed0 = float(np.linalg.norm(ctx.x0.v))
        if sm.v_max_m_s is not None:
            speed0 = min(speed0, sm.v_max_m_s)
        ramp = 0.5 * (sm.a_max_m_s2 if sm.a_max_m_s2 is not None else CATCH_UP_RAMP_M_S2)
        s = _ramp_distances(ctx.times[1:] - ctx.times[0], speed0, cfg.catch_up_speed_m_s, ramp)
        waypoints = _along(poly, s)
        ctx.watch.lap("dag")
        res = self._smooth(ctx, waypoints)
        if not res.ok or res.trajectory is None:
            return self._fallback(
                ctx,
                Infeasibility(Constraint.QP, None, f"catch-up smoothing QP failed ({res.detail})"),
            )
        safe = self._make_safe(ctx, waypoints, res)
        if not safe.status:
            return self._fallback(
                ctx,
                Infeasibility(
                    Constraint.TRAJECTORY_CLEARANCE,
                    None,
                    "the catch-up trajectory comes within clearance "
                    f"{self._clear_m:g} m of the map; repair: {safe.failed.detail if safe.failed is not None else 'none'}",
                ),
            )
        self.counters["dag_catch_up"] += 1
        gap = float(np.linalg.norm(goal - p0))
        ctx.notes.append(
            ReasonPiece(
                Note.CATCH_UP,
                f"catch-up: {why.detail}; flying {float(s[-1]):.1f} m of a {float(path.cost):.1f} m "
                f"clear path towards the nearest view ({gap:.1f} m away) at up to "
                f"{cfg.catch_up_speed_m_s:g} m/s",
            )
        )
        waypoints.setflags(write=False)
        return self._finish(
            ctx, DagResult((-1,) * n, float(path.cost), waypoints, (0,) * n), safe, safe.status, why
        )

    def _fallback(self, ctx: _Ctx, why: Infeasibility) -> StepResult:
        """No safe plan from the search: keep the previous plan if it is still safe, else a
        braking hold at the root (checked and repaired like any plan), else none at all."""
        prev = self._previous_if_safe(ctx.now)
        if prev is not None:
            return StepResult(
                False,
                prev,
                ctx.reason,
                f"{why.detail}; keeping the previous plan",
                ctx.acc,
                infeasible=why,
                triggers=ctx.trigger_kinds,
                notes=ctx.note_kinds,
            )
        n = len(ctx.layers)
        hold_pts = np.repeat(np.asarray(ctx.x0.p, dtype=np.float64)[None, :], n, axis=0)
        res = self._smooth(ctx, hold_pts)
        if res.ok and res.trajectory is not None:
            safe = self._make_safe(ctx, hold_pts, res)
            if safe.status:
                self.counters["hold_plans"] += 1
                ctx.notes.append(ReasonPiece(Note.HOLD, f"{why.detail}; holding at the root"))
                hold_pts.setflags(write=False)
                return self._finish(
                    ctx, DagResult((-1,) * n, 0.0, hold_pts, (0,) * n), safe, Safety.HOLD, why
                )
        self.counters["no_safe_plan"] += 1
        self._plan = None
        return StepResult(
            False,
            None,
            ctx.reason,
            f"{why.detail}; no safe plan (not even a braking hold keeps the clearance): hold",
            ctx.acc,
            hold=True,
            infeasible=why,
            triggers=ctx.trigger_kinds,
            notes=ctx.note_kinds,
        )

    # ---------------------------------------------------------------- safety
    def _active_field(self) -> ClearanceField | None:
        """The field the checks use: the map's, while there is a map."""
        return self._field if self._background is not None else None

    def _nearest(self) -> NearestFn | None:
        field = self._active_field()
        if field is None:
            return None
        reach = max(
            nearest_radius_m(self._clear_m, self.config.safety),
            self._clear_m + self.config.safety.repair_margin_m + NEAREST_REACH_M,
        )

        return FieldNearest(field, reach)

    def _check(
        self, traj: PolyTrajectory, t0: float, t1: float, nearest: NearestFn
    ) -> TrajectoryCheck:
        return check_trajectory(traj, t0, t1, nearest, self._clear_m, self.config.safety)

    def _previous_if_safe(self, now: float) -> Plan | None:
        """The previous plan if it covers ``now`` and, from now on, keeps the clearance on the
        *current* map (a new map may have put an obstacle on it)."""
        prev = self._plan
        if prev is None or not prev.covers(now) or now >= prev.t_end_s:  # nothing left of it to fly
            return None
        nearest = self._nearest()
        if nearest is None:
            return prev
        key = (
            id(prev),
            now,
            id(self._field),
            self._clear_m,
        )  # the plan and field are kept alive by self
        if self._prev_checked is not None and self._prev_checked[0] == key:
            return prev if self._prev_checked[1] else None  # asked twice in one replan
        ok = self._check(prev.trajectory, now, prev.t_end_s, nearest).ok
        self._prev_checked = (key, ok)
        if ok:
            return prev
        self.counters["previous_plan_unsafe"] += 1
        return None

    def _make_safe(self, ctx: _Ctx, waypoints: np.ndarray, res: SmoothResult) -> _Safe:
        """Stage 7: check the smoothed trajectory against the map and repair it where it cuts
        a corner (the reference polyline: the root, then ``waypoints`` (N, 3))."""
        nearest = self._nearest()
        assert res.trajectory is not None
        if nearest is None:
            return _Safe(Safety.UNCHECKED, res, None)
        with ctx.watch.tally("clearance_checks"):
            chk = self._check(res.trajectory, float(ctx.times[0]), float(ctx.times[-1]), nearest)
        if chk.ok:
            ctx.watch.lap("safety")
            return _Safe(Safety.CLEAR, res, chk)
        reference = np.vstack([ctx.x0.p[None, :], waypoints])
        with ctx.watch.tally("repair"):
            rep: RepairResult = repair_trajectory(
                ctx.times,
                waypoints,
                reference,
                ctx.x0.p,
                ctx.x0.v,
                ctx.x0.a,
                self._smoother,
                self.config.safety,
                nearest,
                self._clear_m,
                res,
            )
        ctx.watch.lap("safety")
        if rep.ok and rep.result is not None and rep.result.trajectory is not None:
            self.counters["trajectory_repaired"] += 1
            return _Safe(Safety.REPAIRED, rep.result, rep.check, int(rep.iterations))
        self.counters["trajectory_unrepairable"] += 1
        return _Safe(None, res, chk, int(rep.iterations), rep)

    # ---------------------------------------------------------------- finish
    def _finish(
        self, ctx: _Ctx, dag: DagResult, safe: _Safe, safety: Safety, why: Infeasibility | None
    ) -> StepResult:
        """Stage 8, yaw, then the line of sight and the Plan; the planner's state moves on to it."""
        cfg = self.config
        traj = safe.result.trajectory
        assert traj is not None
        times = ctx.times
        n_yaw = max(2, int(math.ceil(cfg.horizon_s * cfg.yaw.samples_per_s - 1e-9)) + 1)
        # yaw_profile at n_yaw times over the window, pointing from the spline at the predicted
        # actor centres, in one compiled call (no re-checks of the planner's own arrays)
        fit = ctx.fit
        ty, yaw_rad, bearing_rad = _sk.yaw_on_plan(
            traj.times,
            traj.coefficients,
            n_yaw,
            fit.p_ref_enu_m,
            fit.v_enu_m_s,
            fit.t_ref_s,
            float(cfg.view_sphere.target_height_m),
            float(ctx.x0.yaw),
            self._yaw_rate_max_rad_s,
            float(cfg.yaw.min_horizontal_range_m),
        )
        yaw = YawTrajectory._trusted(ty, yaw_rad, bearing_rad)
        ctx.watch.lap("yaw")
        viewpoints = np.asarray(dag.points, dtype=np.float64)
        los = np.ones(len(viewpoints), bool)
        field = self._active_field()
        if field is not None:
            with ctx.watch.tally("clearance_checks"):
                los = pairs_clear(field, viewpoints, ctx.centres, cfg.line_of_sight_radius_m)
            if not los.all():
                self.counters["line_of_sight_blocked"] += 1
                steps = [i + 1 for i in np.flatnonzero(~los)]
                ctx.notes.append(
                    ReasonPiece(
                        Note.LINE_OF_SIGHT_BLOCKED,
                        f"line of sight to the actor blocked by the map at step(s) {steps}",
                    )
                )
        ctx.watch.lap("safety")
        for arr in (times, ctx.centres, ctx.x0.p, *ctx.layers, *ctx.scores, *ctx.visible):
            arr.setflags(write=False)  # a Plan is shared with other threads: never mutated
        los.setflags(write=False)
        chk = safe.check
        report = PlanReport(
            actor_p_enu_m=ctx.centres,
            candidates_enu_m=tuple(ctx.layers),
            scores=tuple(ctx.scores),
            indices=dag.indices,
            lambda_detect=ctx.lam,
            r_max_m=ctx.r_used,
            dag_cost=dag.cost,
            root_enu_m=np.asarray(ctx.x0.p, dtype=np.float64),
            initial_state_source=ctx.x0.source,
            qp_status=safe.result.status,
            pieces=ctx.pieces,
            prediction=ctx.fit,
            timings_ms=ctx.watch.finish(),
            blocked_viewpoints=ctx.blocked_vp,
            blocked_steps=ctx.blocked_steps,
            visible_fractions=tuple(ctx.visible),
            line_of_sight=tuple(bool(x) for x in los),
            repair_iterations=int(safe.iterations),
        )
        plan = Plan(
            t0_s=ctx.now,
            trajectory=traj,
            yaw=yaw,
            times_s=times,
            viewpoints_enu_m=viewpoints,
            safety=safety,
            min_clearance_m=(
                math.inf
                if chk is None or not math.isfinite(chk.lower_bound_m)
                else float(chk.lower_bound_m)
            ),
            report=report,
        )
        self._plan = plan
        self._acc.reset(ctx.fit)
        self._pending.clear()
        self.counters["replans"] += 1
        return StepResult(
            True,
            plan,
            ctx.reason,
            None,
            ctx.acc,
            infeasible=why,
            triggers=ctx.trigger_kinds,
            notes=report.notes,
        )


@dataclass(slots=True)
class _Ctx:
    """What one replan has worked out so far (shared by its stages and the fallbacks)."""

    now: float
    acc: float
    triggers: tuple[ReasonPiece, ...]  # why it replans
    notes: list[ReasonPiece]  # what happened on the way, in order (the reason after them)
    times: np.ndarray
    fit: MotionFit
    feet: np.ndarray  # (N, 3) predicted body origins at t_1..t_N
    centres: np.ndarray
    layers: list[np.ndarray]
    lam: float
    x0: _State
    watch: Stopwatch
    scores: list[np.ndarray]  # views of scores_flat, one per step
    visible: list[np.ndarray]  # views of visible_flat
    scores_flat: np.ndarray  # (M,) over the stacked candidates, NaN: not scored
    visible_flat: np.ndarray
    # the layers as the rows of one (N, M, 3) array (the view spheres), else None
    grid: np.ndarray | None = None
    # _stack(x0.p, layers, grid), made by _replan (the graph and the search's work, timed as
    # such)
    stack: tuple[np.ndarray, np.ndarray, np.ndarray] = _NO_STACK
    r_used: float = 0.0
    blocked_vp: int = 0
    blocked_steps: int = 0
    poses: list[Pose] | None = None  # actor_poses, once the scorer asked for them

    @property
    def actor_poses(self) -> list[Pose]:
        """The predicted actor poses at t_1..t_N (as ``fit.poses_at``), made when the scorer
        first renders: a replan that renders nothing (lambda 0, no actor cloud) never needs
        them."""
        if self.poses is None:
            q = self.fit.q_wxyz
            self.poses = [Pose._trusted(p, q) for p in self.feet]
        return self.poses

    @property
    def pieces(self) -> tuple[ReasonPiece, ...]:
        return (*self.triggers, *self.notes)

    @property
    def trigger_kinds(self) -> tuple[Trigger, ...]:
        return tuple(p.kind for p in self.triggers if isinstance(p.kind, Trigger))

    @property
    def note_kinds(self) -> tuple[Note, ...]:
        return tuple(p.kind for p in self.notes if isinstance(p.kind, Note))

    @property
    def reason(self) -> str:
        return reason_text(self.pieces)
