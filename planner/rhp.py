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
``r_max_relax_factor``; if that fails too, the previous plan is kept while it still covers
now, else (no plan, or an expired one) a catch-up search runs with r_max large enough that
every edge exists. A smoothing QP that fails keeps the previous plan. ``StepResult.error``
describes any failure. Exceptions are raised only for bad inputs (wrong types, NaN).

Obstacle clearance (``PlannerConfig.clearance_m``, 0 disables; needs a map): candidate
viewpoints closer than the clearance to a map point (``planner.occupancy.points_clear``)
lose every incoming edge, and edges whose straight step passes an obstacle
(``segments_clear``, sampled every half voxel) are removed from the DAG, the root's edges
included (a root already too close to the map may leave that margin but not re-enter it).
Blocked candidates are not rendered. The fallbacks above search the same masked graph; when
even the catch-up search finds no obstacle-free sequence the plan *holds*: every
viewpoint is the root, so the QP brakes to a hover there (``Plan.indices`` are -1, the
reason and ``counters["clearance_hold"]`` say so). The smoothed trajectory is not itself
checked against the map (it can cut a corner between two clear steps);
``Plan.trajectory_blocked_samples`` counts its samples (at the yaw samples' times) that lie
in blocked cells.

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

from .cloud import RgbCloud
from .config import PlannerConfig
from .dag import DagResult, shortest_path
from .detectability import PreparedActor, detectability_cost, score_viewpoints
from .errors import InputError, NoFeasiblePath
from .geometry import StampedPose, VehicleState
from .occupancy import OccupancyGrid, points_clear, prepare_occupancy, segments_clear
from .prediction import AccumulatedError, MotionFit, fit_constant_velocity
from .render import PreparedBackground, prepare_actor, prepare_background
from .smoothing import PolyTrajectory, smooth_with_params
from .viewsphere import view_sphere
from .yaw import YawTrajectory, yaw_profile

__all__ = ["Plan", "RecedingHorizonPlanner", "Setpoint", "StepResult"]

CATCH_UP_MARGIN_M = 1e-6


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
    trajectory : position spline (``planner.smoothing.PolyTrajectory``), ENU.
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
    trajectory_blocked_samples : samples of the smoothed trajectory (at the yaw profile's
        times) lying in blocked cells of the occupancy grid (the QP is not obstacle aware).
    prediction : the fitted actor motion the plan was made for (velocity, observations used,
        outliers, duplicate and out-of-order stamps, staleness).
    timings_ms : stage -> milliseconds measured with the planner's timer: ``predict``
        (prediction, view spheres, initial state), ``render_score`` (rendering and scoring the
        reachable candidates), ``dag`` (obstacle clearance checks, reachability and search,
        with its fallbacks), ``qp``, ``yaw``, ``total`` (the sum of those five), and
        ``clearance``: the part of ``dag`` spent on the occupancy checks of the candidates,
        the steps and the trajectory (not added again to ``total``).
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
    trajectory_blocked_samples: int = 0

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
        return Setpoint(
            p_enu_m=np.asarray(self.trajectory.position(t), dtype=np.float64),
            v_enu_m_s=np.asarray(self.trajectory.velocity(t), dtype=np.float64),
            a_enu_m_s2=np.asarray(self.trajectory.acceleration(t), dtype=np.float64),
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
    """

    replanned: bool
    plan: Plan | None
    reason: str
    error: str | None = None
    accumulated_error_m: float = 0.0


@dataclass(slots=True)
class _State:
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    yaw: float
    source: str


def _reachable(root: np.ndarray, layers: Sequence[np.ndarray], r_m: float,
               edge_mask: Sequence[np.ndarray] | None = None) -> list[np.ndarray]:
    """Masks (M_i,) of the candidates reachable from ``root`` through the layers with steps
    <= r_m (a hair more, so that it is a superset of what ``shortest_path`` reaches) over
    edges allowed by ``edge_mask`` (as in ``shortest_path``)."""
    r2 = (r_m * (1.0 + 1e-9) + 1e-9) ** 2
    prev = np.asarray(root, dtype=np.float64)[None, :]
    rows = np.zeros(1, np.int64)  # indices of ``prev`` in its layer (the root: row 0)
    out = []
    for i, layer in enumerate(layers):
        if len(prev) == 0 or len(layer) == 0:
            mask = np.zeros(len(layer), bool)
        else:
            d = prev[:, None, :] - layer[None, :, :]
            ok = np.einsum("ijk,ijk->ij", d, d) <= r2
            if edge_mask is not None:
                ok &= edge_mask[i][rows]
            mask = np.any(ok, axis=0)
        out.append(mask)
        rows = np.flatnonzero(mask)
        prev = layer[mask]
    return out


def _edge_masks(occ: OccupancyGrid, root: np.ndarray, layers: Sequence[np.ndarray]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(edge masks (n_{i-1}, n_i) bool as ``shortest_path`` takes them, node masks (n_i,)
    bool: the candidate keeps the clearance). Steps are checked only between clear nodes
    (the root always: a blocked root may leave its margin, ``skip_blocked_start``)."""
    node_ok = [points_clear(occ, layer) for layer in layers]
    masks: list[np.ndarray] = []
    prev = np.asarray(root, dtype=np.float64)[None, :]
    prev_ok = np.ones(1, bool)
    for i, layer in enumerate(layers):
        m = np.zeros((len(prev), len(layer)), bool)
        if prev_ok.any() and node_ok[i].any():
            m[np.ix_(prev_ok, node_ok[i])] = segments_clear(occ, prev[prev_ok], layer[node_ok[i]],
                                                           skip_blocked_start=(i == 0))
        masks.append(m)
        prev, prev_ok = layer, node_ok[i]
    return masks, node_ok


def _count_blocked_steps(root: np.ndarray, layers: Sequence[np.ndarray], masks: Sequence[np.ndarray],
                         node_ok: Sequence[np.ndarray], r_m: float) -> int:
    """Edges within ``r_m`` between clear nodes (the root included) that the masks remove."""
    r2 = r_m * r_m
    n = 0
    prev = np.asarray(root, dtype=np.float64)[None, :]
    prev_ok = np.ones(1, bool)
    for layer, m, ok in zip(layers, masks, node_ok):
        d = prev[:, None, :] - layer[None, :, :]
        within = (np.einsum("ijk,ijk->ij", d, d) <= r2) & prev_ok[:, None] & ok[None, :]
        n += int(np.count_nonzero(within & ~m))
        prev, prev_ok = layer, ok
    return n


def prepare_map(cloud: RgbCloud, config: PlannerConfig) -> PreparedBackground:
    """Prepare a map (ENU) for ``config``: render LODs, block index and, with
    ``config.clearance_m > 0``, the occupancy grid. Seconds at 10^5..10^6 points, so a
    real-time caller runs it in a worker and hands the result to ``set_prepared_map``."""
    return prepare_background(cloud, config.render, clearance_m=config.clearance_m,
                              occupancy_voxel_m=config.occupancy_voxel_m)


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
        self._background: PreparedBackground | None = None
        self._occupancy: OccupancyGrid | None = None
        self._actor: PreparedActor | None = None
        self._plan: Plan | None = None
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
            "clearance_hold": 0,
            "trajectory_blocked_plans": 0,
        }

    # ----------------------------------------------------------------- inputs
    @property
    def plan(self) -> Plan | None:
        """The current plan (None before the first successful replan)."""
        return self._plan

    @property
    def has_map(self) -> bool:
        return self._background is not None

    @property
    def occupancy(self) -> OccupancyGrid | None:
        """The obstacle grid of the current map (None without a map or with clearance 0)."""
        return self._occupancy

    @property
    def accumulated_error_m(self) -> float:
        return self._acc.total_m

    def set_map(self, cloud: RgbCloud | None) -> None:
        """Use a new background map (ENU) from the next replan, or none (plain chase).

        The map is prepared (``planner.render.prepare_background``) here, in the caller;
        ``map_prepare_ms`` holds the time it took on the planner's timer. That takes seconds
        for 10^5..10^6 points: a real-time caller prepares in a worker and hands the result
        to ``set_prepared_map``.
        """
        if cloud is None:
            self._background = None
            self._occupancy = None
            self._pending["map cleared"] = None
            return
        if not isinstance(cloud, RgbCloud):
            raise TypeError(f"map must be an RgbCloud or None, got {type(cloud).__name__}")
        t0 = self._timer()
        self._background = prepare_map(cloud, self.config)
        self._occupancy = self._background.occupancy
        self.map_prepare_ms = 1e3 * (self._timer() - t0)
        self._pending["new map"] = None

    def set_prepared_map(self, background: PreparedBackground) -> None:
        """Use a map already prepared by ``prepare_background`` (e.g. in a worker thread:
        preparing 200k points takes seconds, too long for a control loop).

        With ``clearance_m > 0`` the map's ``occupancy`` is used when it was built with this
        config's clearance and voxel (``prepare_background(..., clearance_m=...)``);
        otherwise it is built here, in the caller, from the finest LOD level (points within
        ``sqrt(3) * base_voxel_m`` of the original ones, so the clearance is widened by that
        much to stay conservative): ~0.2 s for 200k points.
        """
        if not isinstance(background, PreparedBackground):
            raise TypeError(f"expected a PreparedBackground, got {type(background).__name__}")
        cfg = self.config
        occ = background.occupancy
        if cfg.clearance_m <= 0:
            occ = None
        elif occ is None or occ.clearance_m != cfg.clearance_m or occ.voxel_m != cfg.occupancy_voxel_m:
            lv0 = background.xyz[background.offsets[0, 0]:background.offsets[0, -1]]
            pad = math.sqrt(3.0) * float(background.level_voxel_m[0])
            occ = prepare_occupancy(lv0, cfg.clearance_m + pad, cfg.occupancy_voxel_m)
        self._background = background
        self._occupancy = occ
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

    def _search(self, root: np.ndarray, layers: list[np.ndarray], costs_for: Callable[[float], list[np.ndarray]],
                lam: float, now: float, masks: list[np.ndarray] | None = None,
                ) -> tuple[DagResult | None, float, list[str], str | None]:
        """DAG search with the fallbacks; (result or None, r_max used, notes, error).
        ``costs_for(r)`` gives the node costs valid for every node reachable within r;
        ``masks`` are the clearance edge masks (None: no obstacle check)."""
        cfg = self.config
        notes: list[str] = []
        empty = [i + 1 for i, layer in enumerate(layers) if len(layer) == 0]
        if empty:
            return None, cfg.r_max_m, notes, (
                f"no candidate viewpoints at step(s) {empty} (all below min_altitude_m?); "
                "keeping the previous plan")
        try:
            res = shortest_path(root, layers, costs_for(cfg.r_max_m), cfg.r_max_m, lam, masks)
            return res, cfg.r_max_m, notes, None
        except NoFeasiblePath as exc:
            first = str(exc)
        r_relaxed = cfg.r_max_m * cfg.r_max_relax_factor
        try:
            res = shortest_path(root, layers, costs_for(r_relaxed), r_relaxed, lam, masks)
            self.counters["dag_relaxed"] += 1
            notes.append(f"no path within r_max {cfg.r_max_m:g} m ({first}); relaxed to {r_relaxed:g} m")
            return res, r_relaxed, notes, None
        except NoFeasiblePath as exc:
            second = str(exc)
        if self._plan is not None and self._plan.covers(now):
            self.counters["dag_failed_kept_plan"] += 1
            return None, r_relaxed, notes, (
                f"no feasible viewpoint path within r_max {cfg.r_max_m:g} m nor {r_relaxed:g} m "
                f"({second}); keeping the previous plan")
        # catch-up: no usable plan; allow every edge so the drone heads for the actor
        pts = [root[None, :], *layers]
        r_catch = max(
            float(np.max(np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)))
            for a, b in zip(pts[:-1], pts[1:])
        ) + CATCH_UP_MARGIN_M
        r_catch = max(r_catch, r_relaxed)
        try:
            res = shortest_path(root, layers, costs_for(r_catch), r_catch, lam, masks)
        except NoFeasiblePath as exc:
            if masks is None:
                raise  # cannot happen: every edge exists
            # nothing obstacle-free at all: hold (brake to a hover at the root)
            self.counters["clearance_hold"] += 1
            n = len(layers)
            hold = np.repeat(np.asarray(root, dtype=np.float64)[None, :], n, axis=0)
            hold.setflags(write=False)
            notes.append(f"no obstacle-free viewpoint path even with r_max {r_catch:.3g} m ({exc}); "
                         "holding position")
            return DagResult((-1,) * n, 0.0, hold, (0,) * n), r_catch, notes, None
        self.counters["dag_catch_up"] += 1
        notes.append(f"catch-up: viewpoints out of reach within {r_relaxed:g} m ({second}); "
                     f"searched with r_max {r_catch:.3g} m")
        return res, r_catch, notes, None

    def _replan(self, history: Sequence[StampedPose], now: float, vehicle: VehicleState,
                reason: str, acc: float) -> StepResult:
        cfg = self.config
        tm = self._timer
        t_start = tm()
        timings: dict[str, float] = {}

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
        layers = [np.asarray(view_sphere(c, cfg.view_sphere), dtype=np.float64) for c in centres]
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
        t_pred = tm()
        timings["predict"] = 1e3 * (t_pred - t_start)

        # obstacle clearance: blocked candidates and steps leave the DAG
        occ = self._occupancy if self._background is not None else None
        masks: list[np.ndarray] | None = None
        node_ok: list[np.ndarray] = []
        n_blocked_vp = 0
        if occ is not None:
            masks, node_ok = _edge_masks(occ, x0.p, layers)
            n_blocked_vp = int(sum(int((~ok).sum()) for ok in node_ok))
        t_clear = tm()
        clearance_s = t_clear - t_pred
        scores = [np.full(len(layer), np.nan) for layer in layers]
        score_s = [0.0]

        def costs_for(r_m: float) -> list[np.ndarray]:
            if lam == 0.0:
                return [np.zeros(len(layer)) for layer in layers]
            t_a = tm()
            want = ([np.ones(len(layer), bool) for layer in layers] if cfg.score_all_viewpoints
                    else _reachable(x0.p, layers, r_m, masks))
            if masks is not None:  # blocked candidates can never be chosen: not rendered
                want = [w & ok for w, ok in zip(want, node_ok)]
            todo = [w & np.isnan(sc) for w, sc in zip(want, scores)]
            if any(t.any() for t in todo):
                assert self._background is not None and self._actor is not None
                raw = score_viewpoints(self._camera, self._background, self._actor, actor_poses,
                                       [layer[t] for layer, t in zip(layers, todo)], cfg.detectability,
                                       target_height_m=cfg.view_sphere.target_height_m)
                for sc, t, r in zip(scores, todo, raw):
                    sc[t] = np.asarray(r, dtype=np.float64)
            score_s[0] += tm() - t_a
            # an unscored node (unreachable within r_m) gets the cost of a view without the actor
            return [np.asarray(detectability_cost(np.nan_to_num(sc, nan=0.0)), dtype=np.float64).reshape(-1)
                    for sc in scores]

        # 4-5. detectability of the reachable candidates and the DAG from the initial state
        dag, r_used, notes, err = self._search(x0.p, layers, costs_for, lam, now, masks)
        t_dag = tm()
        timings["render_score"] = 1e3 * score_s[0]
        timings["dag"] = 1e3 * (t_dag - t_pred) - timings["render_score"]  # clearance included
        n_blocked_steps = 0
        if masks is not None:
            self.counters["clearance_blocked_viewpoints"] += n_blocked_vp
            n_blocked_steps = _count_blocked_steps(x0.p, layers, masks, node_ok, r_used)
            self.counters["clearance_blocked_steps"] += n_blocked_steps
            if n_blocked_vp or n_blocked_steps:
                reason += (f"; clearance {cfg.clearance_m:g} m: {n_blocked_vp} candidate(s) and "
                           f"{n_blocked_steps} step(s) blocked")
        if dag is None:
            return StepResult(False, self._plan, reason, err, acc)
        if notes:
            reason += "; " + "; ".join(notes)

        # 6. smoothing QP
        warm = self._plan.trajectory if self._plan is not None else None
        res = smooth_with_params(times, dag.points, x0.p, x0.v, x0.a, cfg.smoothing, warm_start=warm)
        t_qp = tm()
        timings["qp"] = 1e3 * (t_qp - t_dag)
        if not res.ok or res.trajectory is None:
            self.counters["qp_failed_kept_plan"] += 1
            return StepResult(False, self._plan, reason,
                              f"smoothing QP failed ({res.detail}); keeping the previous plan", acc)
        traj = res.trajectory
        if res.status != "solved":
            self.counters["qp_limits_relaxed"] += 1
            reason += f"; QP {res.status}: {res.detail}"

        # 7. yaw pointing at the predicted actor centre
        n_yaw = max(2, int(math.ceil(cfg.horizon_s * cfg.yaw.samples_per_s - 1e-9)) + 1)
        ty = np.linspace(times[0], times[-1], n_yaw)
        traj_p = np.asarray(traj.position(ty))
        yaw = yaw_profile(ty, traj_p, self._actor_centres(fit, ty), x0.yaw,
                          cfg.yaw.yaw_rate_max_rad_s, min_range_m=cfg.yaw.min_horizontal_range_m)
        t_yaw = tm()
        timings["yaw"] = 1e3 * (t_yaw - t_qp)
        n_traj_blocked = 0
        if occ is not None:
            n_traj_blocked = int(np.count_nonzero(~points_clear(occ, traj_p[1:])))  # t_0 is the root
            if n_traj_blocked:
                self.counters["trajectory_blocked_plans"] += 1
                reason += f"; {n_traj_blocked} trajectory sample(s) within the clearance margin"
        t_end = tm()
        timings["dag"] += 1e3 * (t_end - t_yaw)
        timings["clearance"] = 1e3 * (clearance_s + t_end - t_yaw)  # part of "dag", not added to total
        timings["total"] = 1e3 * (t_end - t_start)

        for arr in (times, centres, x0.p, *layers, *scores):
            arr.setflags(write=False)  # a Plan is shared with other threads: never mutated
        plan = Plan(
            t0_s=now,
            trajectory=traj,
            yaw=yaw,
            times_s=times,
            viewpoints_enu_m=np.asarray(dag.points, dtype=np.float64),
            actor_p_enu_m=centres,
            candidates_enu_m=tuple(layers),
            scores=tuple(scores),
            indices=dag.indices,
            lambda_detect=lam,
            r_max_m=r_used,
            dag_cost=dag.cost,
            root_enu_m=np.asarray(x0.p, dtype=np.float64),
            initial_state_source=x0.source,
            qp_status=res.status,
            reason=reason,
            prediction=fit,
            timings_ms=timings,
            blocked_viewpoints=n_blocked_vp,
            blocked_steps=n_blocked_steps,
            trajectory_blocked_samples=n_traj_blocked,
        )
        self._plan = plan
        self._acc.reset(fit)
        self._pending.clear()
        self.counters["replans"] += 1
        return StepResult(True, plan, reason, None, acc)
