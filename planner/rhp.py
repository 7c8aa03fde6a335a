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
not yet engaged) the plan starts from the vehicle's state. ``Plan.initial_state_source``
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
  (``Plan.line_of_sight``); hidden views already cost the maximum through the render
  (``planner.detectability``: fewer than ``min_actor_px`` visible actor pixels score 0).

When the search, the QP or the repair cannot give a safe plan, the fallback chain is: the
previous plan, if it covers now and keeps the clearance on the current map; else a *hold*
plan that brakes to a hover at the root (``Plan.safety == "hold"``, indices -1), itself
checked and repaired; else no plan at all: ``StepResult.hold`` tells the caller to hold with
its own means (the service commands a hold), and the planner drops its plan. No returned
plan's trajectory violates the clearance against the map it was made from (``Plan.safety``
and ``Plan.min_clearance_m`` say how it stands).

Without a map (or without an actor cloud) lambda is 0: a plain chase along the view
spheres, and the reason says so. Timings (ms) per stage come from the injected ``timer``
(a callable returning seconds); the default timer returns 0.0, so the planner itself never
reads a clock. Same inputs give the same plan (no randomness anywhere).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from .clearance import (
    ClearanceField,
    build_clearance_field,
    nearest_obstacle,
    pairs_clear,
    points_clear,
    segments_clear,
)
from .cloud import RgbCloud
from .config import PlannerConfig
from .dag import DagResult, shortest_path
from .detectability import PreparedActor, detectability_cost, score_viewpoints_detail
from .errors import InputError, NoFeasiblePath
from .geometry import StampedPose, VehicleState
from .prediction import AccumulatedError, MotionFit, fit_constant_velocity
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
from .viewsphere import view_spheres_at
from .yaw import YawTrajectory, yaw_profile

__all__ = ["CONSTRAINTS", "Infeasibility", "Plan", "PreparedMap", "RecedingHorizonPlanner", "Setpoint", "StepResult",
           "prepare_map"]

CATCH_UP_MARGIN_M = 1e-6
CATCH_UP_RAMP_M_S2 = 4.0  # the catch-up's speed ramp x 2 when the smoothing has no acceleration limit
NEAREST_REACH_M = 1.0  # nearest-obstacle queries look this far beyond clearance + repair margin
# what can make a replan infeasible (``Infeasibility.constraint``)
CONSTRAINTS = ("altitude", "clearance_viewpoints", "clearance_steps", "r_max", "qp", "trajectory_clearance")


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
class Plan:
    """A DA-RHP plan over [t0_s, t0_s + H].

    Attributes
    ----------
    t0_s : start of the window (the ``now_s`` of the replan), seconds.
    trajectory : position spline (``planner.trajectory.PolyTrajectory``), ENU.
    yaw : yaw profile (``planner.yaw.YawTrajectory``), ENU radians.
    times_s : (N+1,) knot times t_0..t_N, seconds.
    viewpoints_enu_m : (N, 3) chosen viewpoints at t_1..t_N.
    actor_p_enu_m : (N, 3) predicted actor centres at t_1..t_N (the view-sphere centres).
    candidates_enu_m : N arrays (M_i, 3), every candidate viewpoint of each step.
    scores : N arrays (M_i,), variance ratio of each candidate; NaN where not scored (not
        reachable within the r_max used, blocked by the clearance, or lambda = 0). The chosen
        ones are always scored when lambda > 0.
    indices : chosen candidate index per step; -1 in a hold plan (no obstacle-free path:
        the viewpoints are the root).
    lambda_detect : the lambda used (0 for a plain chase).
    r_max_m : the r_max the DAG search used (may be relaxed, see ``reason``).
    dag_cost : DAG path cost (m + lambda * cost).
    root_enu_m : (3,) DAG root and trajectory start.
    initial_state_source : "plan" (previous plan at t0) or "vehicle".
    qp_status : the smoothing QP's status.
    reason : why this plan was made (triggers, fallbacks, lambda = 0 notes).
    blocked_viewpoints : candidates removed for being too close to the map (clearance).
    blocked_steps : edges within the r_max used that were removed because their straight
        step passes too close to the map (edges into blocked candidates not counted).
    visible_fractions : N arrays (M_i,): the share of the actor's pixels a candidate's render
        shows after occlusion by the map (``planner.detectability.ViewScores``); NaN where
        not rendered or the actor is out of frame.
    line_of_sight : per step, whether the straight line from the chosen viewpoint (the root
        for a hold plan) to the predicted actor centre keeps ``line_of_sight_radius_m`` from
        the map; all True without a map.
    safety : how the trajectory stands against the map: ``"unchecked"`` (no map or clearance
        0), ``"clear"`` (the smoothed spline kept the clearance), ``"repaired"`` (it did after
        ``repair_iterations`` re-solves with separating half-spaces), ``"hold"`` (a braking
        hold at the root, checked like the others; see ``reason``).
    min_clearance_m : a certified lower bound of the distance from the trajectory to the map
        over [t0, t_N] (``TrajectoryCheck.lower_bound_m``, capped at the radius the check
        looks within, a little over clearance + 1 m); inf when unchecked.
    repair_iterations : re-solves the repair needed (0 if none).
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
    """

    t0_s: float
    trajectory: PolyTrajectory
    yaw: YawTrajectory
    times_s: np.ndarray
    viewpoints_enu_m: np.ndarray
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
    reason: str
    prediction: MotionFit
    timings_ms: Mapping[str, float] = field(default_factory=dict)
    blocked_viewpoints: int = 0
    blocked_steps: int = 0
    visible_fractions: tuple[np.ndarray, ...] = ()
    line_of_sight: tuple[bool, ...] = ()
    safety: str = "unchecked"
    min_clearance_m: float = math.inf
    repair_iterations: int = 0

    @property
    def t_end_s(self) -> float:
        return float(self.times_s[-1])

    @property
    def chosen_scores(self) -> np.ndarray:
        """(N,) scores of the chosen viewpoints (NaN for a hold plan's -1 indices)."""
        return np.array([s[i] if i >= 0 else np.nan for s, i in zip(self.scores, self.indices)],
                        dtype=np.float64)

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
    """

    replanned: bool
    plan: Plan | None
    reason: str
    error: str | None = None
    accumulated_error_m: float = 0.0
    hold: bool = False
    infeasible: Infeasibility | None = None


@dataclass(frozen=True, slots=True)
class Infeasibility:
    """Why a replan could not give the plan it searched for.

    Attributes
    ----------
    constraint : one of ``CONSTRAINTS``: ``"altitude"`` (a step has no candidate above
        ``min_altitude_m``), ``"clearance_viewpoints"`` (every candidate of a step is within
        ``clearance_m`` of the map), ``"clearance_steps"`` (candidates are clear and within
        r_max, but every straight step to them passes the map too closely),
        ``"r_max"`` (no clear candidate within reach), ``"qp"`` (the smoothing QP failed),
        ``"trajectory_clearance"`` (the smoothed trajectory could not be repaired to keep the
        clearance).
    step : the 1-based prediction step concerned, or None.
    detail : a human-readable explanation with the numbers.
    """

    constraint: str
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
    return (r_m * (1.0 + 1e-9) + 1e-9) ** 2 if math.isfinite(r_m) else math.inf


def _reachable(root: np.ndarray, layers: Sequence[np.ndarray], r_m: float,
               edge_mask: Sequence[np.ndarray] | None = None) -> list[np.ndarray]:
    """Masks (M_i,) of the candidates reachable from ``root`` through the layers with steps
    <= r_m (a hair more, so that it is a superset of what ``shortest_path`` reaches) over
    edges allowed by ``edge_mask`` (as in ``shortest_path``)."""
    r2 = _reach_sq(r_m)
    prev = np.asarray(root, dtype=np.float64)[None, :]
    rows = np.zeros(1, np.int64)  # indices of ``prev`` in its layer (the root: row 0)
    out = []
    for i, layer in enumerate(layers):
        if len(prev) == 0 or len(layer) == 0:
            mask = np.zeros(len(layer), bool)
        else:
            ok = _sq_dists(prev, layer) <= r2
            if edge_mask is not None:
                ok &= edge_mask[i][rows]
            mask = np.any(ok, axis=0)
        out.append(mask)
        rows = np.flatnonzero(mask)
        prev = layer[mask]
    return out


def _edge_masks(field: ClearanceField, clearance_m: float, root: np.ndarray, layers: Sequence[np.ndarray],
                r_m: float = math.inf) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(edge masks (n_{i-1}, n_i) bool as ``shortest_path`` takes them, node masks (n_i,)
    bool: the candidate keeps the clearance). Steps are checked only between clear nodes and
    no longer than ``r_m`` (the rest are False: a search with a longer reach needs masks made
    for it); the root's always may start inside the margin (``skip_blocked_start``)."""
    # one query per kind for all layers (each clearance call has a fixed cost of its own)
    sizes = [len(layer) for layer in layers]
    splits = np.cumsum(sizes)[:-1]
    ok_all = points_clear(field, np.concatenate(layers), clearance_m) if sum(sizes) else np.zeros(0, bool)
    node_ok = list(np.split(ok_all, splits))
    masks: list[np.ndarray] = []
    prev = np.asarray(root, dtype=np.float64)[None, :]
    prev_ok = np.ones(1, bool)
    r2 = _reach_sq(r_m)
    steps: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []  # mask, j, k, from, to
    for i, layer in enumerate(layers):
        m = np.zeros((len(prev), len(layer)), bool)
        if prev_ok.any() and node_ok[i].any():
            j, k = np.nonzero(prev_ok[:, None] & node_ok[i][None, :] & (_sq_dists(prev, layer) <= r2))
            if i == 0 and len(k):  # the root: one row, may leave a margin it starts in
                m[0, k] = segments_clear(field, prev[:1], layer[k], clearance_m, skip_blocked_start=True)[0]
            elif len(k):
                steps.append((m, j, k, prev, layer))
        masks.append(m)
        prev, prev_ok = layer, node_ok[i]
    if steps:  # every step between layers in one row-wise query
        a = np.concatenate([frm[j] for _, j, _, frm, _ in steps])
        b = np.concatenate([to[k] for _, _, k, _, to in steps])
        clear = pairs_clear(field, a, b, clearance_m)
        at = 0
        for m, j, k, _, _ in steps:
            m[j, k] = clear[at : at + len(k)]
            at += len(k)
    return masks, node_ok


def _count_blocked_steps(root: np.ndarray, layers: Sequence[np.ndarray], masks: Sequence[np.ndarray],
                         node_ok: Sequence[np.ndarray], r_m: float) -> int:
    """Edges within ``r_m`` between clear nodes (the root included) that the masks remove."""
    r2 = r_m * r_m
    n = 0
    prev = np.asarray(root, dtype=np.float64)[None, :]
    prev_ok = np.ones(1, bool)
    for layer, m, ok in zip(layers, masks, node_ok):
        within = (_sq_dists(prev, layer) <= r2) & prev_ok[:, None] & ok[None, :]
        n += int(np.count_nonzero(within & ~m))
        prev, prev_ok = layer, ok
    return n


def _diagnose(root: np.ndarray, layers: Sequence[np.ndarray], node_ok: Sequence[np.ndarray] | None,
              masks: Sequence[np.ndarray] | None, r_m: float, clearance_m: float) -> Infeasibility:
    """Which constraint first leaves a step without a reachable candidate (walking the layers
    from the root as the DAG search does, with steps <= ``r_m``)."""
    n = len(layers)
    r2 = _reach_sq(r_m)
    prev = np.asarray(root, dtype=np.float64)[None, :]
    rows = np.zeros(1, np.int64)
    for i, layer in enumerate(layers):
        step = i + 1
        if len(layer) == 0:
            return Infeasibility("altitude", step, f"step {step} of {n} has no candidate viewpoint above "
                                 "min_altitude_m")
        ok = node_ok[i] if node_ok is not None else np.ones(len(layer), bool)
        if not ok.any():
            return Infeasibility("clearance_viewpoints", step,
                                 f"all {len(layer)} candidates of step {step} of {n} are within "
                                 f"clearance {clearance_m:g} m of the map")
        d2 = _sq_dists(prev, layer)
        within = (d2 <= r2) & ok[None, :]
        if not within.any():
            near = float(np.sqrt(d2[:, ok].min()))
            return Infeasibility("r_max", step, f"the nearest clear candidate of step {step} of {n} is "
                                 f"{near:.2f} m from a reachable viewpoint of step {i}, more than r_max "
                                 f"{r_m:.3g} m")
        allowed = within & (masks[i][rows] if masks is not None else True)
        if not allowed.any():
            return Infeasibility("clearance_steps", step,
                                 f"every straight step within r_max {r_m:.3g} m into step {step} of {n} "
                                 f"({int(within.sum())} of them) passes within clearance {clearance_m:g} m "
                                 "of the map")
        reach = np.any(allowed, axis=0)
        rows = np.flatnonzero(reach)
        prev = layer[reach]
    return Infeasibility("r_max", None, "no path (diagnosis found every step reachable)")


def _corridor_layers(p0: np.ndarray, goal: np.ndarray, spacing_m: float, half_width_m: float,
                     z_min_m: float) -> tuple[list[np.ndarray], float]:
    """Layers (n_k, 3) of a search corridor from ``p0`` (3,) to ``goal`` (3,), ENU metres, and
    the step bound that joins them: one layer every <= ``spacing_m`` along the straight line
    (the last is the goal alone), each a grid across it (``spacing_m / 2`` apart, up to
    ``half_width_m`` to each side, and 0 to ``2 spacing_m`` above the line in four levels,
    never below ``z_min_m``). A path through them moves forward every step, sideways by up
    to three cells (56 degrees off the line) and up or down by up to one level."""
    d = np.asarray(goal, np.float64) - p0
    horiz = float(np.hypot(d[0], d[1]))
    k_layers = max(1, int(math.ceil(float(np.linalg.norm(d)) / spacing_m)))
    across = np.array([-d[1] / horiz, d[0] / horiz, 0.0]) if horiz > 1e-9 else np.array([1.0, 0.0, 0.0])
    lat = spacing_m / 2.0
    n_side = int(math.floor(half_width_m / lat))
    offsets = np.arange(-n_side, n_side + 1) * lat
    ups = np.arange(4) * (2.0 * spacing_m / 3.0)
    grid = (offsets[:, None, None] * across[None, None, :]
            + ups[None, :, None] * np.array([0.0, 0.0, 1.0])[None, None, :]).reshape(-1, 3)
    layers = []
    for k in range(1, k_layers):
        pts = p0 + (k / k_layers) * d + grid
        pts[:, 2] = np.maximum(pts[:, 2], z_min_m)
        layers.append(pts)
    layers.append(np.asarray(goal, np.float64)[None, :].copy())
    step = float(np.linalg.norm(d)) / k_layers
    return layers, math.sqrt(step**2 + (3.0 * lat) ** 2 + (ups[1] if len(ups) > 1 else 0.0) ** 2) * (1.0 + 1e-6)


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


def prepare_map(cloud: RgbCloud, config: PlannerConfig) -> PreparedMap:
    """Prepare a map (ENU) for ``config``: the renderer's LODs and block index and, with
    ``config.clearance_m > 0``, the clearance field of every point. Seconds at 10^5..10^6
    points, so a real-time caller runs it in a worker and hands the result to
    ``set_prepared_map`` (the planner keeps the old map until then)."""
    if not isinstance(cloud, RgbCloud):
        raise InputError(f"map must be an RgbCloud, got {type(cloud).__name__}")
    background = prepare_background(cloud, config.render)
    field = (build_clearance_field(cloud.xyz, voxel_m=config.clearance_voxel_m)
             if config.clearance_m > 0 else None)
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
        self._smoother = SplineSmoother(config.smoothing)  # keeps the QP's matrices for the knot grid
        self._background: PreparedBackground | None = None
        self._field: ClearanceField | None = None
        self._clear_m = 0.0  # the clearance enforced on the current field (config + any pad)
        self._actor: PreparedActor | None = None
        self._plan: Plan | None = None
        self._prev_checked: tuple[tuple[int, float, int, float], bool] | None = None  # (key, ok)
        self._acc = AccumulatedError()
        self._pending: dict[str, None] = {}  # replan triggers from the inputs, an ordered set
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
            self._pending["map cleared"] = None
            return
        if not isinstance(cloud, RgbCloud):
            raise TypeError(f"map must be an RgbCloud or None, got {type(cloud).__name__}")
        t0 = self._timer()
        prepared = prepare_map(cloud, self.config)
        self.map_prepare_ms = 1e3 * (self._timer() - t0)
        self.set_prepared_map(prepared)

    def set_prepared_map(self, prepared: PreparedMap | PreparedBackground) -> None:
        """Use a map already prepared by ``prepare_map`` (e.g. in a worker thread: preparing
        200k points takes seconds, too long for a control loop).

        A bare ``PreparedBackground`` (``planner.render.prepare_background``) is accepted too:
        with ``clearance_m > 0`` its field is then built here, in the caller, from the finest
        LOD level (its points are within ``sqrt(3)/2 * base_voxel_m`` of original ones, so
        the clearance enforced is widened by that much), ~0.1-0.3 s at 200k points.
        """
        cfg = self.config
        if isinstance(prepared, PreparedMap):
            background, field, clear = prepared.background, prepared.clearance, cfg.clearance_m
            if cfg.clearance_m > 0 and field is None:
                raise InputError("the map was prepared without a clearance field but clearance_m is "
                                 f"{cfg.clearance_m:g} m; prepare it with this planner's config")
        elif isinstance(prepared, PreparedBackground):
            background = prepared
            pad = 0.5 * math.sqrt(3.0) * float(prepared.level_voxel_m[0])
            lv0 = prepared.xyz[prepared.offsets[0, 0]:prepared.offsets[0, -1]]
            field = build_clearance_field(lv0, voxel_m=cfg.clearance_voxel_m) if cfg.clearance_m > 0 else None
            clear = cfg.clearance_m + pad
        else:
            raise TypeError(f"expected a PreparedMap or PreparedBackground, got {type(prepared).__name__}")
        self._background = background
        self._field = field if cfg.clearance_m > 0 else None
        self._clear_m = clear
        self._pending["new map"] = None

    def set_actor_cloud(self, cloud: RgbCloud) -> None:
        """The actor's appearance model P_a, in the actor body frame."""
        if not isinstance(cloud, RgbCloud):
            raise TypeError(f"actor cloud must be an RgbCloud, got {type(cloud).__name__}")
        self._actor = PreparedActor(*prepare_actor(cloud, self.config.render))
        self._pending["new actor cloud"] = None

    # ------------------------------------------------------------------ step
    def step(self, history: Sequence[StampedPose], now_s: float, vehicle: VehicleState) -> StepResult:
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
            self.counters["no_observations"] += 1
            return StepResult(False, self._plan, "no actor observations", "no actor observations",
                              self._acc.total_m)
        acc = self._acc.update(history)
        reasons = list(self._pending)
        cfg = self.config
        if self._plan is None:
            reasons.insert(0, "no plan yet")
        else:
            age = now - self._plan.t0_s
            if acc > cfg.replan_error_threshold_m:
                reasons.append(f"accumulated error {acc:.3f} m > {cfg.replan_error_threshold_m:g} m")
            max_age = cfg.max_plan_age_fraction * cfg.horizon_s
            if age > max_age:
                reasons.append(f"plan age {age:.3f} s > {max_age:g} s")
            if age < 0:
                reasons.append(f"time went backwards ({age:.3f} s before the plan start)")
        if not reasons:
            return StepResult(False, self._plan, f"plan still valid (accumulated error {acc:.3f} m)",
                              None, acc)
        return self._replan(history, now, vehicle, "; ".join(reasons), acc)

    def replan(self, history: Sequence[StampedPose], now_s: float, vehicle: VehicleState,
               reason: str = "forced") -> StepResult:
        """Replan now regardless of the triggers (benchmarks, operator request)."""
        now = self._check_step_inputs(history, now_s, vehicle)
        if len(history) == 0:
            self.counters["no_observations"] += 1
            return StepResult(False, self._plan, "no actor observations", "no actor observations",
                              self._acc.total_m)
        acc = self._acc.update(history)
        return self._replan(history, now, vehicle, reason, acc)

    # -------------------------------------------------------------- internals
    @staticmethod
    def _check_step_inputs(history: Sequence[StampedPose], now_s: float, vehicle: VehicleState) -> float:
        if not isinstance(vehicle, VehicleState):
            raise TypeError(f"vehicle must be a VehicleState, got {type(vehicle).__name__}")
        if isinstance(now_s, bool) or not isinstance(now_s, int | float | np.floating | np.integer):
            raise TypeError(f"now_s must be a number of seconds, got {type(now_s).__name__}")
        if not math.isfinite(float(now_s)):
            raise InputError(f"now_s {now_s} is not finite")
        if isinstance(history, str | bytes) or not isinstance(history, Sequence):
            raise TypeError(f"history must be a sequence of StampedPose, got {type(history).__name__}")
        return float(now_s)

    def _initial_state(self, now: float, vehicle: VehicleState) -> _State:
        plan = self._plan
        if plan is not None and plan.covers(now):
            sp = plan.sample(now)
            if float(np.linalg.norm(sp.p_enu_m - vehicle.p_enu_m)) <= self.config.tracking_tolerance_m:
                return _State(sp.p_enu_m, sp.v_enu_m_s, sp.a_enu_m_s2, sp.yaw_rad, "plan")
        return _State(vehicle.p_enu_m.copy(), vehicle.v_enu_m_s.copy(), vehicle.a_enu_m_s2.copy(),
                      float(vehicle.yaw_rad), "vehicle")

    def _actor_centres(self, fit: MotionFit, times: np.ndarray) -> np.ndarray:
        """(M, 3) predicted actor centres: the predicted body origin (at the feet) raised by
        ``view_sphere.target_height_m`` (as ``planner.viewsphere.actor_center_enu_m``)."""
        p = fit.position_at(np.asarray(times, dtype=np.float64).reshape(-1))
        return np.asarray(p + np.array([0.0, 0.0, self.config.view_sphere.target_height_m]), dtype=np.float64)

    # ---------------------------------------------------------------- search
    def _search(self, root: np.ndarray, layers: list[np.ndarray], costs_for: Callable[[float], list[np.ndarray]],
                lam: float, now: float, masks: list[np.ndarray] | None, node_ok: list[np.ndarray] | None,
                remask: Callable[[float], list[np.ndarray]] | None = None,
                ) -> tuple[DagResult | None, float, list[str], Infeasibility | None]:
        """DAG search with the fallbacks; (result or None, r_max used, notes, why not).
        ``costs_for(r)`` gives the node costs valid for every node reachable within r;
        ``masks`` are the clearance edge masks (None: no obstacle check), made for steps up to
        r_max; ``remask(r)`` makes them for the relaxed search's and the catch-up's longer
        reach (only when those run: most replans never need the longer steps checked). None
        with a reason means: keep the previous plan if it is still safe, else hold."""
        cfg = self.config
        notes: list[str] = []
        if any(len(layer) == 0 for layer in layers):
            return None, cfg.r_max_m, notes, _diagnose(root, layers, node_ok, masks, cfg.r_max_m, self._clear_m)
        try:
            res = shortest_path(root, layers, costs_for(cfg.r_max_m), cfg.r_max_m, lam, masks)
            return res, cfg.r_max_m, notes, None
        except NoFeasiblePath as exc:
            first = str(exc)
        r_relaxed = cfg.r_max_m * cfg.r_max_relax_factor
        if masks is not None and remask is not None:
            masks = remask(r_relaxed)
        try:
            res = shortest_path(root, layers, costs_for(r_relaxed), r_relaxed, lam, masks)
            self.counters["dag_relaxed"] += 1
            notes.append(f"no path within r_max {cfg.r_max_m:g} m ({first}); relaxed to {r_relaxed:g} m")
            return res, r_relaxed, notes, None
        except NoFeasiblePath:
            pass
        why = _diagnose(root, layers, node_ok, masks, r_relaxed, self._clear_m)
        if why.constraint == "r_max" or self._previous_if_safe(now) is not None:
            # r_max: far from every reachable view; the caller flies the catch-up, never the
            # stale previous plan
            return None, r_relaxed, notes, why
        # catch-up: no usable plan; allow every edge so the drone heads for the actor
        pts = [root[None, :], *layers]
        r_catch = max(
            float(np.max(np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)))
            for a, b in zip(pts[:-1], pts[1:])
        ) + CATCH_UP_MARGIN_M
        r_catch = max(r_catch, r_relaxed)
        if masks is not None and remask is not None:
            masks = remask(r_catch)
        try:
            res = shortest_path(root, layers, costs_for(r_catch), r_catch, lam, masks)
        except NoFeasiblePath:
            # nothing obstacle-free at any reach (without masks every edge exists)
            return None, r_catch, notes, _diagnose(root, layers, node_ok, masks, r_catch, self._clear_m)
        self.counters["dag_catch_up"] += 1
        notes.append(f"catch-up: viewpoints out of reach within {r_relaxed:g} m; searched with r_max {r_catch:.3g} m")
        return res, r_catch, notes, None

    # ---------------------------------------------------------------- safety
    def _nearest(self) -> NearestFn | None:
        field = self._field
        if field is None or self._background is None:
            return None
        reach = max(nearest_radius_m(self._clear_m, self.config.safety),
                    self._clear_m + self.config.safety.repair_margin_m + NEAREST_REACH_M)

        def nearest(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return nearest_obstacle(field, pts, reach)

        return nearest

    def _check(self, traj: PolyTrajectory, t0: float, t1: float, nearest: NearestFn) -> TrajectoryCheck:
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
        key = (id(prev), now, id(self._field), self._clear_m)  # the plan and field are kept alive by self
        if self._prev_checked is not None and self._prev_checked[0] == key:
            return prev if self._prev_checked[1] else None  # asked twice in one replan
        ok = self._check(prev.trajectory, now, prev.t_end_s, nearest).ok
        self._prev_checked = (key, ok)
        if ok:
            return prev
        self.counters["previous_plan_unsafe"] += 1
        return None

    def _make_safe(self, ctx: _Ctx, waypoints: np.ndarray, reference: np.ndarray, res: SmoothResult,
                   ) -> tuple[str, SmoothResult, TrajectoryCheck | None, int, RepairResult | None]:
        """(status, result, check, repair iterations, failed repair): status "unchecked"
        without a field, "clear", "repaired", or "" when the trajectory could not be made to
        keep the clearance (then ``check`` is the first curve's and the repair says why)."""
        nearest = self._nearest()
        assert res.trajectory is not None
        if nearest is None:
            return "unchecked", res, None, 0, None
        tm = self._timer
        t_a = tm()
        t0, t1 = float(ctx.times[0]), float(ctx.times[-1])
        chk = self._check(res.trajectory, t0, t1, nearest)
        t_b = tm()
        ctx.check_s += t_b - t_a
        if chk.ok:
            self._lap(ctx, "safety")
            return "clear", res, chk, 0, None
        rep: RepairResult = repair_trajectory(ctx.times, waypoints, reference, ctx.x0.p, ctx.x0.v, ctx.x0.a,
                                              self._smoother, self.config.safety, nearest, self._clear_m, res)
        ctx.repair_s += self._lap(ctx, "safety") - t_b
        if rep.ok and rep.result is not None and rep.result.trajectory is not None:
            self.counters["trajectory_repaired"] += 1
            return "repaired", rep.result, rep.check, int(rep.iterations), None
        self.counters["trajectory_unrepairable"] += 1
        return "", res, chk, int(rep.iterations), rep

    # ----------------------------------------------------------------- replan
    def _replan(self, history: Sequence[StampedPose], now: float, vehicle: VehicleState,
                reason: str, acc: float) -> StepResult:
        cfg = self.config
        tm = self._timer
        t_start = tm()

        # 1-2. window and prediction
        times = now + np.arange(cfg.n_steps + 1, dtype=np.float64) * (cfg.horizon_s / cfg.n_steps)
        fit = fit_constant_velocity(history, cfg.prediction, now)
        if fit.stale:
            self.counters["stale_history"] += 1
            reason += f"; stale observations ({fit.age_s:.2f} s old): actor held at its last position"
        pred_notes = [f"{n} {what}" for n, what in ((fit.n_outliers, "outlier(s) dropped"),
                                                    (fit.n_duplicates, "duplicate stamp(s) dropped"),
                                                    (fit.n_out_of_order, "out-of-order observation(s) sorted"))
                      if n]
        if pred_notes:
            reason += "; prediction: " + ", ".join(pred_notes)
        actor_poses = fit.poses_at(times[1:])
        centres = self._actor_centres(fit, times[1:])

        # 3. view spheres, lambda and the initial state (the DAG's root)
        layers = view_spheres_at(centres, cfg.view_sphere)
        lam = cfg.lambda_detect
        if self._background is None:
            lam = 0.0
            reason += "; no map: chasing without detectability"
        elif self._actor is None:
            lam = 0.0
            reason += "; no actor cloud: chasing without detectability"
        elif lam == 0.0:
            reason += "; lambda_detect = 0: plain chase"
        x0 = self._initial_state(now, vehicle)
        ctx = _Ctx(now=now, acc=acc, reason=reason, times=times, fit=fit, centres=centres, layers=layers,
                   lam=lam, x0=x0, t_start=t_start,
                   scores=[np.full(len(layer), np.nan) for layer in layers],
                   visible=[np.full(len(layer), np.nan) for layer in layers])
        t_pred = tm()
        ctx.timings["predict"] = 1e3 * (t_pred - t_start)
        ctx.mark = t_pred

        # obstacle clearance: blocked candidates and steps leave the DAG
        field = self._field if self._background is not None else None
        masks: list[np.ndarray] | None = None
        node_ok: list[np.ndarray] | None = None
        if field is not None:  # the steps the strict search can take (longer ones: see remask)
            masks, node_ok = _edge_masks(field, self._clear_m, x0.p, layers, cfg.r_max_m)
            ctx.blocked_vp = int(sum(int((~ok).sum()) for ok in node_ok))
        mask_box = [masks]

        def remask(r_m: float) -> list[np.ndarray]:
            assert field is not None
            t_a = tm()
            new = _edge_masks(field, self._clear_m, x0.p, layers, r_m)[0]
            mask_box[0] = new
            ctx.check_s += tm() - t_a
            return new

        ctx.check_s = tm() - t_pred
        score_s = [0.0]

        def costs_for(r_m: float) -> list[np.ndarray]:
            if lam == 0.0:
                return [np.zeros(len(layer)) for layer in layers]
            t_a = tm()
            want = ([np.ones(len(layer), bool) for layer in layers] if cfg.score_all_viewpoints
                    else _reachable(x0.p, layers, r_m, mask_box[0]))
            if node_ok is not None:  # blocked candidates can never be chosen: not rendered
                want = [w & ok for w, ok in zip(want, node_ok)]
            todo = [w & np.isnan(sc) for w, sc in zip(want, ctx.scores)]
            if any(t.any() for t in todo):
                assert self._background is not None and self._actor is not None
                raw = score_viewpoints_detail(self._camera, self._background, self._actor, actor_poses,
                                              [layer[t] for layer, t in zip(layers, todo)], cfg.detectability,
                                              target_height_m=cfg.view_sphere.target_height_m)
                for sc, vis, t, r in zip(ctx.scores, ctx.visible, todo, raw):
                    sc[t] = np.asarray(r.scores, dtype=np.float64)
                    vis[t] = np.asarray(r.visible_fraction, dtype=np.float64)
            score_s[0] += tm() - t_a
            # an unscored node (unreachable within r_m) gets the cost of a view without the actor
            return [np.asarray(detectability_cost(np.nan_to_num(sc, nan=0.0)), dtype=np.float64).reshape(-1)
                    for sc in ctx.scores]

        # 4-5. detectability of the reachable candidates and the DAG from the initial state
        dag, r_used, notes, why = self._search(x0.p, layers, costs_for, lam, now, masks, node_ok,
                                               remask if field is not None else None)
        masks = mask_box[0]
        t_dag = tm()
        ctx.timings["render_score"] = 1e3 * score_s[0]
        ctx.timings["dag"] = 1e3 * (t_dag - t_pred) - ctx.timings["render_score"]  # node/edge checks included
        ctx.mark = t_dag
        ctx.r_used = r_used
        if masks is not None and node_ok is not None:
            self.counters["clearance_blocked_viewpoints"] += ctx.blocked_vp
            ctx.blocked_steps = _count_blocked_steps(x0.p, layers, masks, node_ok, r_used)
            self.counters["clearance_blocked_steps"] += ctx.blocked_steps
            if ctx.blocked_vp or ctx.blocked_steps:
                ctx.reason += (f"; clearance {cfg.clearance_m:g} m: {ctx.blocked_vp} candidate(s) and "
                               f"{ctx.blocked_steps} step(s) blocked")
        if notes:
            ctx.reason += "; " + "; ".join(notes)
        if dag is None:
            assert why is not None
            if why.constraint == "r_max":
                return self._catch_up(ctx, why)
            if why.constraint not in ("clearance_viewpoints", "clearance_steps"):
                self.counters["dag_failed_kept_plan"] += 1
            return self._fallback(ctx, why)

        # 6. smoothing QP, then the clearance of the curve itself
        res = self._smoother.smooth(times, dag.points, x0.p, x0.v, x0.a)
        self._lap(ctx, "qp")
        if not res.ok or res.trajectory is None:
            self.counters["qp_failed_kept_plan"] += 1
            return self._fallback(ctx, Infeasibility("qp", None, f"smoothing QP failed ({res.detail})"))
        if res.status != "solved":
            self.counters["qp_limits_relaxed"] += 1
            ctx.reason += f"; QP {res.status}: {res.detail}"
        reference = np.vstack([x0.p[None, :], dag.points])
        status, res, chk, iters, failed = self._make_safe(ctx, np.asarray(dag.points), reference, res)
        if not status:
            where = "" if chk is None or not math.isfinite(chk.first_violation_t_s) else (
                f" at t0 + {chk.first_violation_t_s - now:.2f} s")
            start = "far" if chk is None or not math.isfinite(chk.start_distance_m) else f"{chk.start_distance_m:.2f} m"
            dist = "" if chk is None else f" (closest {chk.min_distance_m:.2f} m, start {start})"
            why = Infeasibility("trajectory_clearance", None,
                                f"the smoothed trajectory comes within clearance {self._clear_m:g} m of the map"
                                f"{where}{dist}; repair: {failed.detail if failed is not None else 'none'}")
            return self._fallback(ctx, why)
        if status == "repaired":
            ctx.reason += f"; trajectory repaired to keep clearance {self._clear_m:g} m ({iters} re-solve(s))"
        return self._finish(ctx, dag, res, status, chk, iters, None)

    def _catch_up(self, ctx: _Ctx, why: Infeasibility) -> StepResult:
        """Far from every reachable view: fly towards the nearest clear view of the last step
        along a clear path (``_corridor_layers``, searched like the DAG with the clearance
        masks), at up to ``catch_up_speed_m_s``. The plan's waypoints are spaced by that speed
        along the path, so the drone closes the gap at a bounded speed and the next replans
        (every half horizon) walk on from where it is."""
        cfg = self.config
        field = self._field if self._background is not None else None
        p0 = np.asarray(ctx.x0.p, dtype=np.float64)
        last = ctx.layers[-1]
        ok = points_clear(field, last, self._clear_m) if field is not None else np.ones(len(last), bool)
        if not ok.any():
            return self._fallback(ctx, why)
        goals = last[ok]
        goal = goals[int(np.argmin(np.linalg.norm(goals - p0, axis=1)))]
        layers, r = _corridor_layers(p0, goal, 0.5 * cfg.r_max_m, cfg.catch_up_half_width_m,
                                     cfg.view_sphere.min_altitude_m)
        masks = None
        if field is not None:
            t_a = self._timer()
            masks = _edge_masks(field, self._clear_m, p0, layers, r)[0]
            ctx.check_s += self._timer() - t_a
        try:
            path = shortest_path(p0, layers, [np.zeros(len(layer)) for layer in layers], r, 0.0, masks)
        except NoFeasiblePath:
            return self._fallback(ctx, Infeasibility(
                "clearance_steps", None, f"{why.detail}; catch-up: no clear path within "
                f"{cfg.catch_up_half_width_m:g} m of the straight line to the nearest view"))
        poly = np.vstack([p0[None, :], path.points])
        n = len(ctx.layers)
        sm = cfg.smoothing
        speed0 = float(np.linalg.norm(ctx.x0.v))
        if sm.v_max_m_s is not None:
            speed0 = min(speed0, sm.v_max_m_s)
        ramp = 0.5 * (sm.a_max_m_s2 if sm.a_max_m_s2 is not None else CATCH_UP_RAMP_M_S2)
        s = _ramp_distances(ctx.times[1:] - ctx.times[0], speed0, cfg.catch_up_speed_m_s, ramp)
        waypoints = _along(poly, s)
        self._lap(ctx, "dag")
        res = self._smoother.smooth(ctx.times, waypoints, p0, ctx.x0.v, ctx.x0.a)
        self._lap(ctx, "qp")
        if not res.ok or res.trajectory is None:
            return self._fallback(ctx, Infeasibility("qp", None, f"catch-up smoothing QP failed ({res.detail})"))
        reference = np.vstack([p0[None, :], waypoints])
        status, res, chk, iters, failed = self._make_safe(ctx, waypoints, reference, res)
        if not status:
            return self._fallback(ctx, Infeasibility(
                "trajectory_clearance", None, "the catch-up trajectory comes within clearance "
                f"{self._clear_m:g} m of the map; repair: {failed.detail if failed is not None else 'none'}"))
        self.counters["dag_catch_up"] += 1
        gap = float(np.linalg.norm(goal - p0))
        ctx.reason += (f"; catch-up: {why.detail}; flying {float(s[-1]):.1f} m of a {float(path.cost):.1f} m "
                       f"clear path towards the nearest view ({gap:.1f} m away) at up to "
                       f"{cfg.catch_up_speed_m_s:g} m/s")
        waypoints.setflags(write=False)
        dag = DagResult((-1,) * n, float(path.cost), waypoints, (0,) * n)
        return self._finish(ctx, dag, res, status, chk, iters, why)

    def _lap(self, ctx: _Ctx, stage: str) -> float:
        """Add the time since the last lap to ``stage``; the laps partition the replan."""
        t = self._timer()
        ctx.timings[stage] = ctx.timings.get(stage, 0.0) + 1e3 * (t - ctx.mark)
        ctx.mark = t
        return t

    def _fallback(self, ctx: _Ctx, why: Infeasibility) -> StepResult:
        """No safe plan from the search: keep the previous plan if it is still safe, else a
        braking hold at the root (checked and repaired like any plan), else none at all."""
        prev = self._previous_if_safe(ctx.now)
        if prev is not None:
            return StepResult(False, prev, ctx.reason, f"{why.detail}; keeping the previous plan", ctx.acc,
                              infeasible=why)
        n = len(ctx.layers)
        hold_pts = np.repeat(np.asarray(ctx.x0.p, dtype=np.float64)[None, :], n, axis=0)
        res = self._smoother.smooth(ctx.times, hold_pts, ctx.x0.p, ctx.x0.v, ctx.x0.a)
        self._lap(ctx, "qp")
        if res.ok and res.trajectory is not None:
            reference = np.vstack([ctx.x0.p[None, :], hold_pts])
            status, res, chk, iters, _ = self._make_safe(ctx, hold_pts, reference, res)
            if status:
                self.counters["hold_plans"] += 1
                ctx.reason += f"; {why.detail}; holding at the root"
                hold_pts.setflags(write=False)
                dag = DagResult((-1,) * n, 0.0, hold_pts, (0,) * n)
                return self._finish(ctx, dag, res, "hold", chk, iters, why)
        self.counters["no_safe_plan"] += 1
        self._plan = None
        return StepResult(False, None, ctx.reason,
                          f"{why.detail}; no safe plan (not even a braking hold keeps the clearance): hold",
                          ctx.acc, hold=True, infeasible=why)

    def _finish(self, ctx: _Ctx, dag: DagResult, res: SmoothResult, safety: str, chk: TrajectoryCheck | None,
                iters: int, why: Infeasibility | None) -> StepResult:
        """Yaw, line of sight, the Plan; the planner's state moves on to it."""
        cfg = self.config
        traj = res.trajectory
        assert traj is not None
        # 7. yaw pointing at the predicted actor centre
        times = ctx.times
        n_yaw = max(2, int(math.ceil(cfg.horizon_s * cfg.yaw.samples_per_s - 1e-9)) + 1)
        ty = np.linspace(times[0], times[-1], n_yaw)
        traj_p = np.asarray(traj.position(ty))
        yaw = yaw_profile(ty, traj_p, self._actor_centres(ctx.fit, ty), ctx.x0.yaw,
                          cfg.yaw.yaw_rate_max_rad_s, min_range_m=cfg.yaw.min_horizontal_range_m)
        t_yaw = self._lap(ctx, "yaw")
        viewpoints = np.asarray(dag.points, dtype=np.float64)
        los = np.ones(len(viewpoints), bool)
        if self._field is not None and self._background is not None:
            los = pairs_clear(self._field, viewpoints, ctx.centres, cfg.line_of_sight_radius_m)
            if not los.all():
                self.counters["line_of_sight_blocked"] += 1
                steps = [i + 1 for i in np.flatnonzero(~los)]
                ctx.reason += f"; line of sight to the actor blocked by the map at step(s) {steps}"
        t_end = self._lap(ctx, "safety")
        ctx.check_s += t_end - t_yaw
        tl = ctx.timings
        tl.setdefault("qp", 0.0)
        tl["clearance_checks"] = 1e3 * ctx.check_s  # viewpoints, steps, trajectory, line of sight
        tl["repair"] = 1e3 * ctx.repair_s
        tl["total"] = 1e3 * (t_end - ctx.t_start)

        for arr in (times, ctx.centres, ctx.x0.p, *ctx.layers, *ctx.scores, *ctx.visible):
            arr.setflags(write=False)  # a Plan is shared with other threads: never mutated
        los.setflags(write=False)
        plan = Plan(
            t0_s=ctx.now,
            trajectory=traj,
            yaw=yaw,
            times_s=times,
            viewpoints_enu_m=viewpoints,
            actor_p_enu_m=ctx.centres,
            candidates_enu_m=tuple(ctx.layers),
            scores=tuple(ctx.scores),
            indices=dag.indices,
            lambda_detect=ctx.lam,
            r_max_m=ctx.r_used,
            dag_cost=dag.cost,
            root_enu_m=np.asarray(ctx.x0.p, dtype=np.float64),
            initial_state_source=ctx.x0.source,
            qp_status=res.status,
            reason=ctx.reason,
            prediction=ctx.fit,
            timings_ms=tl,
            blocked_viewpoints=ctx.blocked_vp,
            blocked_steps=ctx.blocked_steps,
            visible_fractions=tuple(ctx.visible),
            line_of_sight=tuple(bool(x) for x in los),
            safety=safety,
            min_clearance_m=(math.inf if chk is None or not math.isfinite(chk.lower_bound_m)
                             else float(chk.lower_bound_m)),
            repair_iterations=int(iters),
        )
        self._plan = plan
        self._acc.reset(ctx.fit)
        self._pending.clear()
        self.counters["replans"] += 1
        return StepResult(True, plan, ctx.reason, None, ctx.acc, infeasible=why)


@dataclass(slots=True)
class _Ctx:
    """What one replan has worked out so far (shared by the plan and its fallbacks)."""

    now: float
    acc: float
    reason: str
    times: np.ndarray
    fit: MotionFit
    centres: np.ndarray
    layers: list[np.ndarray]
    lam: float
    x0: _State
    t_start: float
    scores: list[np.ndarray]
    visible: list[np.ndarray]
    r_used: float = 0.0
    blocked_vp: int = 0
    blocked_steps: int = 0
    mark: float = 0.0  # end of the last timed lap
    check_s: float = 0.0
    repair_s: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)
