"""The planner thread: runs ``RecedingHorizonPlanner.step`` on the latest inputs.

Each iteration (at most ``service.planner_rate_hz``) it reads the ``InputStore`` (pose
history, map, actor cloud; a new map or actor cloud version is handed to the planner),
the vehicle state (ENU, from telemetry through the MapFrame) and now in the inputs'
clock, and calls ``planner.step``. The planner decides whether to replan. A new ``Plan``
is published by replacing ``self.plan`` (one reference assignment, atomic for the
streamer's reader). An exception or a failed step is logged and counted and the last
valid plan stays in place; the supervisor holds when it runs out.

The planner's heavy parts (numpy, numba) release the GIL, so the asyncio loop keeps its
deadlines while the planner works.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..planner.geometry import VehicleState
from ..util.ratelog import RateLimitedLog
from .clock import InputClock
from .config import ServiceConfig
from .planner_api import ServicePlanner

log = logging.getLogger(__name__)
FAILURE_LOG_INTERVAL_S = 5.0  # planner failures are counted always, logged at most this often


@dataclass
class PlannerStats:
    """Counters and recent timings of the planner thread."""

    steps: int = 0
    replans: int = 0
    failures: int = 0  # steps that returned an error (no feasible path, QP failure, ...)
    holds: int = 0  # steps where the planner had no safe plan at all: the plan was dropped (hold)
    infeasible: dict[str, int] = field(
        default_factory=dict
    )  # constraint -> steps it stopped a plan
    last_infeasible: str | None = None
    last_safety: str | None = (
        None  # Plan.safety of the latest plan ("clear", "repaired", "hold", ...)
    )
    exceptions: int = 0  # steps that raised
    waiting: int = 0  # iterations skipped for lack of inputs
    last_error: str | None = None
    failed_since_plan: int = 0  # failed steps since the plan being flown was made
    last_reason: str = ""
    lambda_used: float | None = None
    map_version: int | None = None
    actor_cloud_version: int | None = None
    replan_ms: deque[float] = field(default_factory=lambda: deque(maxlen=2000))
    # the service's own work around each replan, ms: (reading the inputs, the planner's step
    # outside its timed stages (input checks, triggers, building the Plan), publishing it)
    overhead_ms: deque[tuple[float, float, float]] = field(
        default_factory=lambda: deque(maxlen=2000)
    )
    last_timings_ms: dict[str, float] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        ms = np.fromiter(self.replan_ms, dtype=np.float64) if self.replan_ms else np.zeros(0)
        return {
            "steps": self.steps,
            "replans": self.replans,
            "failures": self.failures,
            "holds": self.holds,
            "infeasible": dict(self.infeasible),
            "last_infeasible": self.last_infeasible,
            "last_safety": self.last_safety,
            "exceptions": self.exceptions,
            "last_error": self.last_error,
            "failed_since_plan": self.failed_since_plan,
            "last_reason": self.last_reason,
            "lambda": self.lambda_used,
            "map_version": self.map_version,
            "replan_ms_median": float(np.median(ms)) if ms.size else None,
            "replan_ms_max": float(ms.max()) if ms.size else None,
            "last_timings_ms": dict(self.last_timings_ms),
        }


class PlannerThread:
    """Runs the planner in its own thread.

    Parameters
    ----------
    planner : RecedingHorizonPlanner (or anything with set_map/set_actor_cloud/step).
    store : comms.inputs.InputStore.
    vehicle_state : callable returning the current VehicleState (ENU) or None.
    clock : InputClock, updated here from each new observation.
    cfg : ServiceConfig (planner_rate_hz).
    receipt_to_mono : converts the store's receipt time to monotonic seconds.
    on_plan : called in this thread with each new Plan (e.g. to publish the path).
    timer : the planner's timer (time.perf_counter), also used for the step time.

    A new map is prepared by ``planner.prepare_map`` in a worker thread (seconds for 10^5
    points) and handed over with ``planner.set_prepared_map``; the planner keeps flying the
    old map meanwhile.
    """

    def __init__(
        self,
        planner: ServicePlanner,
        store: Any,
        vehicle_state: Callable[[], VehicleState | None],
        clock: InputClock,
        cfg: ServiceConfig,
        *,
        receipt_to_mono: Callable[[float], float] = lambda s: s,
        on_plan: Callable[[Any], None] | None = None,
        timer: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.planner = planner
        self.store = store
        self.vehicle_state = vehicle_state
        self.clock = clock
        self.cfg = cfg
        self.receipt_to_mono = receipt_to_mono
        self.on_plan = on_plan
        self.timer = timer
        self.plan: Any = None  # latest valid Plan; replaced whole, never mutated
        self.stats = PlannerStats()
        self.heartbeat_mono_s = time.monotonic()
        self.last_observation_mono_s: float | None = None
        self.last_actor_p_enu_m: np.ndarray | None = None
        self._last_failure_log_s = -float("inf")
        # every line an input can trigger (a new cloud, a failing or raising step) is rate-limited
        self._rlog = RateLimitedLog(log, FAILURE_LOG_INTERVAL_S)
        self._preparing: int | None = None  # map version being prepared in the worker
        self._prepared: tuple[int, Any, float] | None = None  # (version, prepared, seconds)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="planner", daemon=True)

    # ----------------------------------------------------------------- lifecycle
    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.warning(
                "planner thread still busy %.1f s after stop; leaving it (daemon)", timeout_s
            )

    def is_alive(self) -> bool:
        return self._thread.is_alive()

    def healthy(self, stall_timeout_s: float) -> bool:
        """Alive and has finished an iteration within ``stall_timeout_s``."""
        return self.is_alive() and time.monotonic() - self.heartbeat_mono_s <= stall_timeout_s

    # ----------------------------------------------------------------- loop
    def _lower_priority(self) -> None:
        """Raise this thread's nice value so the kernel runs the setpoint loop first."""
        nice = self.cfg.planner_thread_nice
        if nice <= 0 or not hasattr(os, "setpriority"):
            return
        try:
            tid = threading.get_native_id()
            os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + nice)
        except OSError as e:
            log.warning("could not lower the planner thread's priority: %s", e)

    def _run(self) -> None:
        period = 1.0 / self.cfg.planner_rate_hz
        self._lower_priority()
        log.info(
            "planner thread started (at most %.1f Hz, nice +%d)",
            self.cfg.planner_rate_hz,
            self.cfg.planner_thread_nice,
        )
        while not self._stop.is_set():
            t0 = time.monotonic()
            try:
                self._iterate()
            except Exception as e:  # noqa: BLE001 - logged (rate-limited): the thread must survive any planner bug
                self.stats.exceptions += 1
                self.stats.last_error = f"{type(e).__name__}: {e}"
                self._rlog.exception(
                    "raised",
                    "planner step raised (%d so far); keeping the last valid plan",
                    self.stats.exceptions,
                )
            self.heartbeat_mono_s = time.monotonic()
            self._stop.wait(max(0.0, period - (self.heartbeat_mono_s - t0)))
        log.info("planner thread stopped")

    def _sync_inputs(self) -> list[Any]:
        store = self.store
        latest = store.latest_pose()
        received = store.last_pose_received_s
        if latest is not None and received is not None:
            mono = self.receipt_to_mono(received)
            self.clock.observe(latest.stamp_s, mono)
            self.last_observation_mono_s = mono
            self.last_actor_p_enu_m = np.asarray(latest.pose.p_enu_m, dtype=np.float64)
        m = store.map_cloud()
        if m is not None and m[0] != self.stats.map_version:
            self._take_map(m[0], m[1])
        a = store.actor_cloud()
        if a is not None and a[0] != self.stats.actor_cloud_version:
            self._rlog.info("actor", "new actor cloud (version %d, %d points)", a[0], len(a[1].xyz))
            self.planner.set_actor_cloud(a[1])
            self.stats.actor_cloud_version = a[0]
        return list(store.pose_history())

    def _take_map(self, version: int, cloud: Any) -> None:
        done = self._prepared
        if done is not None:
            self._prepared = None
            self._preparing = None
            self.planner.set_prepared_map(done[1])
            self.stats.map_version = done[0]
            self._rlog.info(
                "map-done", "map version %d in use (prepared in %.1f s)", done[0], done[2]
            )
            if done[0] == version:
                return
        if self._preparing is None:
            self._preparing = version
            self._rlog.info(
                "map",
                "new map (version %d, %d points): preparing in a worker thread",
                version,
                len(cloud.xyz),
            )
            threading.Thread(
                target=self._prepare, args=(version, cloud), name="map-prepare", daemon=True
            ).start()

    def _prepare(self, version: int, cloud: Any) -> None:
        t0 = time.monotonic()
        try:
            prepared = self.planner.prepare_map(cloud)
        except Exception as e:  # noqa: BLE001 - logged (rate-limited): a bad map must not kill the service
            self._rlog.exception(
                "map-failed", "preparing map version %d failed; keeping the previous map", version
            )
            self.stats.last_error = f"map preparation failed: {e}"
            self.stats.map_version = version  # do not retry the same cloud
            self._preparing = None
            return
        self._prepared = (version, prepared, time.monotonic() - t0)

    def _iterate(self) -> None:
        t_in = self.timer()
        history = self._sync_inputs()
        vehicle = self.vehicle_state()
        if not history or vehicle is None or not self.clock.synced:
            self.stats.waiting += 1
            return
        now_s = self.clock.now()
        t0 = self.timer()
        result = self.planner.step(history, now_s, vehicle)
        t1 = self.timer()
        step_ms = (t1 - t0) * 1e3
        self._handle(result, step_ms)
        if result.replanned and result.plan is not None:
            stages_ms = float(result.plan.report.timings_ms.get("total", 0.0))
            self.stats.overhead_ms.append(
                (1e3 * (t0 - t_in), max(step_ms - stages_ms, 0.0), 1e3 * (self.timer() - t1))
            )

    def _handle(self, result: Any, step_ms: float) -> None:
        """Count, log and publish what one ``planner.step`` gave."""
        st = self.stats
        st.steps += 1
        st.last_reason = str(result.reason)
        why = result.infeasible
        if why is not None:
            st.infeasible[why.constraint] = st.infeasible.get(why.constraint, 0) + 1
            st.last_infeasible = f"{why.constraint}: {why.detail}"
        if result.hold:
            # no safe plan at all: drop the one being flown, the supervisor holds (NO_PLAN)
            st.holds += 1
            if self.plan is not None:
                self._rlog.warning(
                    "hold",
                    "planner has no safe plan (%s): dropping the current plan, holding",
                    result.error,
                )
            self.plan = None
        if result.error is not None:
            st.failures += 1
            st.failed_since_plan += 1
            st.last_error = str(result.error)
            now = time.monotonic()
            if now - self._last_failure_log_s >= FAILURE_LOG_INTERVAL_S:
                log.warning("planner failed (%d failures so far): %s", st.failures, result.error)
                self._last_failure_log_s = now
            return
        if result.replanned and result.plan is not None:
            plan = result.plan
            st.replans += 1
            st.replan_ms.append(step_ms)
            st.last_timings_ms = {str(k): float(v) for k, v in plan.report.timings_ms.items()}
            lam = float(plan.report.lambda_detect)
            if lam != st.lambda_used:
                if lam == 0.0:
                    self._rlog.warning(
                        "lambda",
                        "planning without detectability (lambda = 0): %s",
                        plan.report.reason,
                    )
                else:
                    self._rlog.info("lambda", "planning with detectability (lambda = %s)", lam)
            st.lambda_used = lam
            st.last_safety = str(plan.safety)
            if (
                why is not None
                and time.monotonic() - self._last_failure_log_s >= FAILURE_LOG_INTERVAL_S
            ):
                self._last_failure_log_s = time.monotonic()
                log.warning(
                    "planner fell back to a %s plan: %s", st.last_safety, st.last_infeasible
                )
            self.plan = plan
            st.failed_since_plan = 0
            log.debug("replanned (%s) in %.1f ms: %s", result.reason, step_ms, st.last_timings_ms)
            if self.on_plan is not None:
                self.on_plan(plan)
