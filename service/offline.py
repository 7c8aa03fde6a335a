"""Offline planning over a recorded (or live-captured) input stream.

The planner is a pure function of (pose history, map, actor cloud, vehicle state, now). Here
both a live zenoh stream and a recorded bag become the same thing, an ordered list of
``InputEvent`` (header stamp in integer nanoseconds, input kind, decoded value), and
``plan_over_events`` steps a ``RecedingHorizonPlanner`` over it in *stamp time*:

- step times are ``t_k = t_first_pose + k * period`` in integer nanoseconds (``1 / rate_hz``),
  up to the last pose stamp; ``now_s`` is ``codec.stamp_from_ros(sec, nanosec)`` of ``t_k``,
  i.e. computed exactly as the decoder computes the stamps;
- before step k, every event with ``stamp_ns <= t_k`` is fed, in canonical order (stamp,
  kind, payload digest; arrival order never matters), through an ``InputStore`` with the
  service's own checks (``put_pose`` / ``put_cloud``: out-of-order and repeated stamps,
  history length and age). The future-stamp check is off (receipt times of a replay are not
  those of the flight);
- a new map or actor-cloud version is handed to the planner at once (``set_map`` in this
  thread): an input counts from its stamp. The live service prepares maps in a worker, so
  its first plans after a new map may still use the old one: that is the one place where
  the service's timing, not the data, decides;
- the vehicle is a ``VehicleModel``: ``KinematicFollower`` is on the current plan exactly
  (its state at t is ``plan.sample(t)``), starting behind the actor's first pose on the view
  sphere; ``sim.eval.replan_replay`` has one driven by the simulated PX4 (lockstep dynamics).

Two streams with equal events therefore give the same plans (no randomness, no clock reads
in the planner; the timer only fills ``timings_ms``); ``plan_fingerprint`` / ``compare_plans``
/ ``compare_runs`` check that. Bit-identical except for one thing outside our code:
ProxSuite 0.8's dense solve of one and the same QP (bitwise equal H, g, A, b, C, l, u, x0)
returns one of two results differing by ~4e-15 depending on the process's heap state (seen
in isolation: 300 solves of a captured smoothing QP gave 2 distinct x; with
OMP_NUM_THREADS=1 too; the SSE build of ProxSuite gave 1, its AVX2 and AVX-512 builds 2 each,
so most likely the alignment of its buffers), and the warm start carries that into later
plans. Compare floats
with a tolerance (1e-9 is ample) and discrete choices exactly.

Stamps are integer nanoseconds on the wire (ROS Time); a stream made in-process from float
stamps must be quantised the same way (``quantise_stamp_s``, ``value_event``) to give the
same plans.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from ..comms import codec
from ..comms.bag import NS_PER_S, InputEvent
from ..comms.config import CommsConfig
from ..comms.inputs import POSE, InputStore
from ..planner.config import PlannerConfig
from ..planner.errors import PlannerError
from ..planner.geometry import StampedPose, VehicleState
from ..planner.outcomes import Constraint, Trigger
from ..planner.rhp import Plan, RecedingHorizonPlanner

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- vehicle


class VehicleModel(Protocol):
    """The drone in an offline run: its state at ``now_s`` given the plan it flies."""

    def state_at(self, now_s: float, plan: Plan | None) -> VehicleState: ...


def start_state(first: StampedPose, planner_cfg: PlannerConfig) -> VehicleState:
    """At rest on the view sphere behind the actor's first pose (lowest ring, facing it).

    Position: actor feet + target_height_m up, then r_d back along the actor's heading at
    the lowest ring's elevation (z at least ``min_altitude_m``)."""
    vs = planner_cfg.view_sphere
    elev = math.radians(min(vs.elevations_deg)) if vs.elevations_deg else 0.0
    heading = float(first.pose.yaw_rad)
    back = -np.array([math.cos(heading), math.sin(heading), 0.0])
    p = np.asarray(first.pose.p_enu_m, dtype=np.float64) + vs.r_d_m * math.cos(elev) * back
    p[2] += vs.target_height_m + vs.r_d_m * math.sin(elev)
    p[2] = max(float(p[2]), float(vs.min_altitude_m))
    return VehicleState(p, np.zeros(3), np.zeros(3), heading)


class KinematicFollower:
    """A vehicle exactly on its plan: the state at t is ``plan.sample(t)``; ``start`` before
    the first plan."""

    def __init__(self, start: VehicleState) -> None:
        self.start = start

    def state_at(self, now_s: float, plan: Plan | None) -> VehicleState:
        if plan is None:
            return self.start
        sp = plan.sample(now_s)
        return VehicleState(sp.p_enu_m, sp.v_enu_m_s, sp.a_enu_m_s2, sp.yaw_rad)


# ----------------------------------------------------------------------------- planning


@dataclass(frozen=True, slots=True)
class StepRecord:
    """One planner step of an offline run.

    Attributes
    ----------
    index : step number k.
    t_ns : step time, integer ns on the stamps' clock; ``now_s`` the float passed to ``step``.
    replanned, reason, error : from ``StepResult``.
    plan : the new plan when ``replanned``, else None.
    vehicle : the vehicle state given to the planner.
    step_ms : the step's duration on the injected timer (0 with the default timer).
    hold : the planner had no safe plan at all (``StepResult.hold``).
    infeasible : ``"constraint: detail"`` of ``StepResult.infeasible``, else None.
    triggers : ``StepResult.triggers`` (``planner.outcomes.Trigger``; empty when it did not try).
    constraint : ``StepResult.infeasible.constraint`` (``planner.outcomes.Constraint``), else None.
    """

    index: int
    t_ns: int
    now_s: float
    replanned: bool
    reason: str
    error: str | None
    plan: Plan | None
    vehicle: VehicleState
    step_ms: float
    hold: bool = False
    infeasible: str | None = None
    triggers: tuple[Trigger, ...] = ()
    constraint: Constraint | None = None


@dataclass
class OfflineRun:
    """Result of ``plan_over_events``.

    Attributes
    ----------
    steps : every step (including the ones that did not replan).
    waiting : step times skipped before any pose was accepted.
    store_counters : the InputStore's per-key counters at the end.
    planner_counters : the planner's counters at the end.
    map_versions, actor_versions : how many maps / actor clouds were handed to the planner.
    map_prepare_ms : per map, the preparation time on the timer.
    input_errors : clouds the planner refused (the previous one stays in use, as in the
        service).
    """

    steps: list[StepRecord] = field(default_factory=list)
    waiting: int = 0
    store_counters: dict[str, dict[str, Any]] = field(default_factory=dict)
    planner_counters: dict[str, int] = field(default_factory=dict)
    map_versions: int = 0
    actor_versions: int = 0
    map_prepare_ms: list[float] = field(default_factory=list)
    input_errors: list[str] = field(default_factory=list)

    @property
    def replans(self) -> list[StepRecord]:
        return [s for s in self.steps if s.replanned]


def _zero_timer() -> float:
    return 0.0


def plan_over_events(
    events: Sequence[InputEvent],
    planner_cfg: PlannerConfig,
    *,
    comms_cfg: CommsConfig | None = None,
    rate_hz: float = 5.0,
    vehicle: VehicleModel | None = None,
    timer: Callable[[], float] | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
    on_step: Callable[[StepRecord], None] | None = None,
) -> OfflineRun:
    """Step a fresh ``RecedingHorizonPlanner`` over ``events`` in stamp time (module docstring).

    Parameters
    ----------
    events : InputEvent in canonical order (``DecodedStream.events``); re-sorted if not.
    planner_cfg : the planner's settings.
    comms_cfg : the store's limits (history length and age); default CommsConfig().
    rate_hz : step rate on the stamps' clock, Hz.
    vehicle : default ``KinematicFollower(start_state(first pose))``.
    timer : seconds for timings (e.g. ``time.perf_counter``); default all zeros, so that two
        runs' records compare equal field by field.
    start_ns : first step time to run the planner at (default the first pose stamp); earlier
        inputs still go into the store (history, map), the step grid stays on the first pose.
    end_ns : last step time (default the last pose stamp).
    on_step : called with each StepRecord as it is made (e.g. to write JSON lines).
    """
    if not rate_hz > 0 or not math.isfinite(rate_hz):
        raise ValueError(f"rate_hz must be a positive number, got {rate_hz}")
    evs = sorted(events, key=InputEvent.sort_key)
    poses = [e for e in evs if e.kind == POSE]
    run = OfflineRun()
    if not poses:
        return run
    tm = timer if timer is not None else _zero_timer
    cfg = comms_cfg or CommsConfig()
    period_ns = int(round(NS_PER_S / rate_hz))
    t_first = poses[0].stamp_ns
    t_last = poses[-1].stamp_ns if end_ns is None else int(end_ns)
    now_box = [0.0]
    store = InputStore(cfg, clock=lambda: now_box[0], stamp_clock=lambda: math.inf)
    planner = RecedingHorizonPlanner(planner_cfg, timer=timer)
    first_pose = poses[0].value
    assert isinstance(first_pose, StampedPose)
    model = (
        vehicle if vehicle is not None else KinematicFollower(start_state(first_pose, planner_cfg))
    )
    map_version: int | None = None
    actor_version: int | None = None
    i = 0
    k = 0
    while True:
        t_ns = t_first + k * period_ns
        if t_ns > t_last:
            break
        now_s = codec.stamp_from_ros(*divmod(t_ns, NS_PER_S))
        now_box[0] = now_s
        while i < len(evs) and evs[i].stamp_ns <= t_ns:
            ev = evs[i]
            if isinstance(ev.value, StampedPose):
                store.put_pose(ev.value)
            else:
                store.put_cloud(ev.kind, ev.value, ev.stamp_s)
            i += 1
        m = store.map_cloud()
        if m is not None and m[0] != map_version:
            map_version = m[0]
            try:
                planner.set_map(m[1])
            except (PlannerError, ValueError) as exc:  # as the service: keep the previous map
                log.warning("map at %.3f s refused by the planner: %s", now_s, exc)
                run.input_errors.append(f"map at t_ns {t_ns}: {exc}")
            else:
                run.map_prepare_ms.append(planner.map_prepare_ms)
                run.map_versions += 1
        a = store.actor_cloud()
        if a is not None and a[0] != actor_version:
            actor_version = a[0]
            try:
                planner.set_actor_cloud(a[1])
            except (PlannerError, ValueError) as exc:
                log.warning("actor cloud at %.3f s refused by the planner: %s", now_s, exc)
                run.input_errors.append(f"actor cloud at t_ns {t_ns}: {exc}")
            else:
                run.actor_versions += 1
        if start_ns is not None and t_ns < start_ns:
            k += 1
            continue
        history = store.pose_history()
        if not history:
            run.waiting += 1
            k += 1
            continue
        state = model.state_at(now_s, planner.plan)
        t0 = tm()
        res = planner.step(history, now_s, state)
        rec = StepRecord(
            k,
            t_ns,
            now_s,
            res.replanned,
            res.reason,
            res.error,
            res.plan if res.replanned else None,
            state,
            1e3 * (tm() - t0),
            bool(res.hold),
            None
            if res.infeasible is None
            else f"{res.infeasible.constraint}: {res.infeasible.detail}",
            res.triggers,
            None if res.infeasible is None else res.infeasible.constraint,
        )
        run.steps.append(rec)
        if on_step is not None:
            on_step(rec)
        k += 1
    run.store_counters = store.counters()
    run.planner_counters = dict(planner.counters)
    return run


# ----------------------------------------------------------------------------- comparison


def plan_fingerprint(plan: Plan, n_samples: int = 81) -> dict[str, Any]:
    """Everything a plan decides, as arrays and scalars (timings left out): knot times,
    viewpoints, predicted actor centres, all candidates and scores, chosen indices, lambda,
    r_max, DAG cost, root, initial-state source, QP status, reason, and the trajectory
    (position, velocity, acceleration) and yaw (angle, rate) at ``n_samples`` times."""
    ts = np.linspace(float(plan.times_s[0]), float(plan.times_s[-1]), n_samples)
    return {
        "t0_s": plan.t0_s,
        "times_s": np.asarray(plan.times_s),
        "viewpoints_enu_m": np.asarray(plan.viewpoints_enu_m),
        "actor_p_enu_m": np.asarray(plan.report.actor_p_enu_m),
        "candidates_enu_m": np.concatenate(
            [np.asarray(c).reshape(-1, 3) for c in plan.report.candidates_enu_m]
        ),
        "scores": np.concatenate([np.asarray(s).reshape(-1) for s in plan.report.scores]),
        "indices": tuple(int(i) for i in plan.report.indices),
        "lambda_detect": plan.report.lambda_detect,
        "r_max_m": plan.report.r_max_m,
        "dag_cost": plan.report.dag_cost,
        "root_enu_m": np.asarray(plan.report.root_enu_m),
        "initial_state_source": plan.report.initial_state_source,
        "qp_status": plan.report.qp_status,
        "reason": plan.report.reason,
        "position": np.asarray(plan.trajectory.position(ts)),
        "velocity": np.asarray(plan.trajectory.velocity(ts)),
        "acceleration": np.asarray(plan.trajectory.acceleration(ts)),
        "yaw_rad": np.asarray(plan.yaw.yaw(ts)),
        "yaw_rate_rad_s": np.asarray(plan.yaw.yaw_rate(ts)),
    }


def compare_plans(a: Plan, b: Plan, *, atol: float = 0.0) -> list[str]:
    """Differences between two plans' fingerprints (empty: identical; ``atol = 0`` means
    bit-identical arrays)."""
    fa, fb = plan_fingerprint(a), plan_fingerprint(b)
    out: list[str] = []
    for name, va in fa.items():
        vb = fb[name]
        if isinstance(va, np.ndarray):
            vb_arr = np.asarray(vb)
            if va.shape != vb_arr.shape:
                out.append(f"{name}: shape {va.shape} != {vb_arr.shape}")
                continue
            same_nan = bool(np.array_equal(np.isnan(va), np.isnan(vb_arr)))
            diff = (
                float(np.nanmax(np.abs(va - vb_arr)))
                if va.size and not np.all(np.isnan(va))
                else 0.0
            )
            if not same_nan:
                out.append(f"{name}: NaN in different places")
            elif atol == 0.0 and not np.array_equal(va, vb_arr, equal_nan=True):
                out.append(f"{name}: max |diff| {diff:.3g}")
            elif atol > 0.0 and diff > atol:
                out.append(f"{name}: max |diff| {diff:.3g} > {atol:g}")
        elif isinstance(va, float) and atol > 0.0:
            if abs(va - float(vb)) > atol:
                out.append(f"{name}: {va!r} != {vb!r}")
        elif va != vb:
            out.append(f"{name}: {va!r} != {vb!r}")
    return out


def compare_runs(a: OfflineRun, b: OfflineRun, *, atol: float = 0.0) -> list[str]:
    """Differences between two offline runs: step times, replan decisions, reasons, errors,
    vehicle states and every plan (see ``compare_plans``). Empty: identical."""
    out: list[str] = []
    if len(a.steps) != len(b.steps):
        out.append(f"{len(a.steps)} steps != {len(b.steps)} steps")
    for sa, sb in zip(a.steps, b.steps):
        where = f"step {sa.index} (t {sa.now_s:.3f})"
        if (sa.index, sa.t_ns, sa.replanned, sa.reason, sa.error) != (
            sb.index,
            sb.t_ns,
            sb.replanned,
            sb.reason,
            sb.error,
        ):
            out.append(
                f"{where}: {(sa.t_ns, sa.replanned, sa.reason, sa.error)} != "
                f"{(sb.t_ns, sb.replanned, sb.reason, sb.error)}"
            )
            continue
        va, vb = sa.vehicle, sb.vehicle
        dv = max(
            float(np.max(np.abs(va.p_enu_m - vb.p_enu_m))),
            float(np.max(np.abs(va.v_enu_m_s - vb.v_enu_m_s))),
            float(np.max(np.abs(va.a_enu_m_s2 - vb.a_enu_m_s2))),
            abs(va.yaw_rad - vb.yaw_rad),
        )
        if dv > atol or not math.isfinite(dv):
            out.append(f"{where}: vehicle states differ by {dv:.3g}")
        if sa.plan is not None and sb.plan is not None:
            out.extend(f"{where}: {d}" for d in compare_plans(sa.plan, sb.plan, atol=atol))
    return out


# ----------------------------------------------------------------------------- output


def _floats(a: Any) -> Any:
    arr = np.asarray(a, dtype=np.float64)
    return (
        [None if not math.isfinite(x) else float(x) for x in arr.reshape(-1)]
        if arr.ndim <= 1
        else [_floats(row) for row in arr]
    )


def _finite(x: float) -> float | None:
    v = float(x)
    return v if math.isfinite(v) else None


def step_to_json(rec: StepRecord, n_samples: int = 21) -> dict[str, Any]:
    """A JSON-ready dict of a step: t, reason, error, and for a replan the viewpoints, knot
    times, chosen and all scores, lambda, triggers and notes (``planner.outcomes`` values),
    timings and ``n_samples`` trajectory samples."""
    out: dict[str, Any] = {
        "t": rec.now_s,
        "t_ns": rec.t_ns,
        "step": rec.index,
        "replanned": rec.replanned,
        "reason": rec.reason,
        "error": rec.error,
        "step_ms": rec.step_ms,
        "hold": rec.hold,
        "infeasible": rec.infeasible,
        "vehicle_p_enu_m": _floats(rec.vehicle.p_enu_m),
    }
    plan = rec.plan
    if plan is not None:
        ts = np.linspace(float(plan.times_s[0]), float(plan.times_s[-1]), n_samples)
        out.update(
            {
                "times_s": _floats(plan.times_s),
                "viewpoints_enu_m": _floats(plan.viewpoints_enu_m),
                "actor_p_enu_m": _floats(plan.report.actor_p_enu_m),
                "chosen_scores": _floats(plan.report.chosen_scores),
                "scores": [_floats(s) for s in plan.report.scores],
                "indices": [int(i) for i in plan.report.indices],
                "lambda": _finite(plan.report.lambda_detect),
                "r_max_m": _finite(plan.report.r_max_m),
                "dag_cost": _finite(plan.report.dag_cost),
                "qp_status": plan.report.qp_status,
                "initial_state_source": plan.report.initial_state_source,
                "triggers": [str(t) for t in plan.report.triggers],
                "notes": [str(n) for n in plan.report.notes],
                "safety": plan.safety,
                "min_clearance_m": _finite(plan.min_clearance_m),
                "repair_iterations": int(plan.report.repair_iterations),
                "line_of_sight": [bool(x) for x in plan.report.line_of_sight],
                "visible_fractions": [_floats(v) for v in plan.report.visible_fractions],
                "timings_ms": {str(k): _finite(v) for k, v in plan.report.timings_ms.items()},
                "trajectory": {
                    "t_s": _floats(ts),
                    "p_enu_m": _floats(plan.trajectory.position(ts)),
                    "yaw_rad": _floats(plan.yaw.yaw(ts)),
                },
            }
        )
    return out
