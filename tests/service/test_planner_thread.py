"""PlannerThread and InputClock: input hand-over, map preparation in a worker, failure
counting, plan swap. The planner and the store are small stand-ins here; the closed-loop
tests run the real RecedingHorizonPlanner and InputStore."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np
import pytest

from darhp.planner.geometry import Pose, StampedPose, VehicleState
from darhp.service.clock import InputClock
from darhp.service.config import ServiceConfig
from darhp.service.planner_thread import PlannerThread


def test_input_clock_takes_the_least_delayed_offset() -> None:
    mono = [100.0]
    c = InputClock(window=3, mono=lambda: mono[0])
    assert not c.synced and c.now() == 100.0
    c.observe(5000.0, 100.3)  # 0.3 s transport delay
    c.observe(5000.1, 100.2)  # 0.1 s
    c.observe(5000.2, 100.5)  # 0.3 s
    assert c.synced
    assert c.now() == pytest.approx(5000.0 - 100.1 + 100.0)  # offset 4900.0 - 0.1
    c.observe(5000.2, 200.0)  # same stamp again: ignored
    assert c.to_mono(c.to_input(42.0)) == pytest.approx(42.0)


def test_input_clock_follows_a_restarted_source() -> None:
    c = InputClock(window=5, mono=lambda: 0.0, restart_count=3)
    c.observe(5000.0, 10.0)
    c.observe(4000.0, 10.1)  # out of order: ignored
    c.observe(4000.1, 10.2)
    assert c.to_input(10.0) == pytest.approx(5000.0)
    c.observe(4000.2, 10.3)  # third older stamp in a row: the source restarted
    assert c.to_input(10.3) == pytest.approx(4000.2)


@dataclass
class _Why:
    constraint: str
    step: int | None
    detail: str


@dataclass
class _Result:
    replanned: bool
    plan: object
    reason: str
    error: str | None = None
    hold: bool = False
    infeasible: _Why | None = None


@dataclass
class _Report:
    lambda_detect: float
    reason: str = "test"
    timings_ms: dict = field(default_factory=dict)


@dataclass
class _Plan:
    t0_s: float
    report: _Report
    safety: str = "clear"


class _Planner:
    """A ``ServicePlanner`` whose steps and map preparation the tests script."""

    def __init__(self, prepare=None) -> None:
        self.prepared: list[object] = []
        self.mode = "ok"
        self.steps = 0
        self.plan = None
        self.clearance_field = None
        self.clearance_m = 0.0
        self.counters: dict[str, int] = {}
        self._prepare = (
            prepare if prepare is not None else (lambda cloud: ("prepared", len(cloud.xyz)))
        )

    def prepare_map(self, cloud):
        return self._prepare(cloud)

    def set_prepared_map(self, prepared) -> None:
        self.prepared.append(prepared)

    def set_actor_cloud(self, cloud) -> None:
        pass

    def step(self, history, now_s, vehicle):
        self.steps += 1
        if self.mode == "raise":
            raise RuntimeError("boom")
        if self.mode == "fail":
            return _Result(False, None, "no path", "no feasible path")
        if self.mode == "hold":
            return _Result(
                False,
                None,
                "unsafe",
                "no safe plan: hold",
                hold=True,
                infeasible=_Why("trajectory_clearance", None, "clips the house"),
            )
        return _Result(True, _Plan(now_s, _Report(20.0 if self.prepared else 0.0)), "test")


class _Cloud:
    def __init__(self, n: int) -> None:
        self.xyz = np.zeros((n, 3))


class _Store:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.history: list[StampedPose] = []
        self.received: float | None = None
        self.map: tuple[int, _Cloud] | None = None

    def add_pose(self, stamp: float) -> None:
        with self.lock:
            self.history.append(StampedPose(stamp, Pose.from_xyz_yaw(np.array([stamp, 0.0, 0.0]))))
            self.received = time.monotonic()

    def latest_pose(self):
        with self.lock:
            return self.history[-1] if self.history else None

    @property
    def last_pose_received_s(self):
        return self.received

    def pose_history(self):
        with self.lock:
            return list(self.history)

    def map_cloud(self):
        return self.map

    def actor_cloud(self):
        return None


def _wait(pred, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


def _thread(planner, store) -> PlannerThread:
    vs = VehicleState(np.zeros(3), np.zeros(3), np.zeros(3), 0.0)
    return PlannerThread(
        planner,
        store,
        lambda: vs,
        InputClock(),
        ServiceConfig(planner_rate_hz=100.0, planner_thread_nice=0),
    )


def test_waits_for_inputs_then_plans_and_swaps_the_plan() -> None:
    planner, store = _Planner(), _Store()
    pt = _thread(planner, store)
    pt.start()
    try:
        assert _wait(lambda: pt.stats.waiting > 2)
        assert pt.plan is None and planner.steps == 0
        store.add_pose(1000.0)
        assert _wait(lambda: pt.plan is not None)
        first = pt.plan
        assert _wait(
            lambda: pt.plan is not first
        )  # every step replans here: a new object each time
        assert pt.stats.lambda_used == 0.0
        np.testing.assert_allclose(pt.last_actor_p_enu_m, [1000.0, 0.0, 0.0])
        assert pt.healthy(1.0)
    finally:
        pt.stop()
    assert not pt.is_alive()


def test_failures_and_exceptions_keep_the_last_plan() -> None:
    planner, store = _Planner(), _Store()
    store.add_pose(5.0)
    pt = _thread(planner, store)
    pt.start()
    try:
        assert _wait(lambda: pt.plan is not None)
        planner.mode = "fail"
        kept = pt.plan
        assert _wait(lambda: pt.stats.failures >= 3)
        planner.mode = "raise"
        assert _wait(lambda: pt.stats.exceptions >= 3)
        assert pt.plan is kept
        assert pt.stats.last_error == "RuntimeError: boom"
        assert pt.is_alive()
    finally:
        pt.stop()


def test_what_an_input_makes_the_planner_do_is_logged_rate_limited(
    caplog: pytest.LogCaptureFixture,
) -> None:
    # issue 12: bad inputs made the planner raise InputError over and over, each one logged
    planner, store = _Planner(), _Store()
    store.add_pose(5.0)
    planner.mode = "raise"
    pt = _thread(planner, store)
    with caplog.at_level("WARNING", logger="darhp.service.planner_thread"):
        pt.start()
        try:
            assert _wait(lambda: pt.stats.exceptions >= 50)  # 100 Hz: about 0.5 s
        finally:
            pt.stop()
    raised = [r for r in caplog.records if "planner step raised" in r.getMessage()]
    assert len(raised) == 1 and pt.stats.exceptions >= 50  # counted every time, logged once per 5 s
    assert pt.stats.failed_since_plan == 0  # exceptions are not failed steps


def test_a_new_map_is_prepared_in_a_worker_and_handed_over() -> None:
    store = _Store()
    store.add_pose(5.0)
    release = threading.Event()
    threads: list[str] = []

    def prepare(cloud):
        threads.append(threading.current_thread().name)
        release.wait(5.0)
        return ("prepared", len(cloud.xyz))

    planner = _Planner(prepare)
    pt = _thread(planner, store)
    pt.start()
    try:
        store.map = (3, _Cloud(7))
        assert _wait(lambda: threads == ["map-prepare"])
        steps = planner.steps
        assert _wait(lambda: planner.steps > steps + 3)  # the planner keeps stepping meanwhile
        assert planner.prepared == []
        release.set()
        assert _wait(lambda: planner.prepared == [("prepared", 7)])
        assert pt.stats.map_version == 3
        assert _wait(lambda: pt.stats.lambda_used == 20.0)
    finally:
        pt.stop()


def test_no_safe_plan_drops_the_plan_so_the_supervisor_holds() -> None:
    planner, store = _Planner(), _Store()
    store.add_pose(5.0)
    pt = _thread(planner, store)
    pt.start()
    try:
        assert _wait(lambda: pt.plan is not None)
        planner.mode = "hold"  # the planner has nothing safe, not even a braking hold
        assert _wait(lambda: pt.plan is None and pt.stats.holds >= 2)
        assert pt.stats.infeasible.get("trajectory_clearance", 0) >= 2
        assert pt.stats.last_infeasible == "trajectory_clearance: clips the house"
        summary = pt.stats.summary()
        assert summary["holds"] >= 2 and summary["infeasible"]["trajectory_clearance"] >= 2
        planner.mode = "ok"
        assert _wait(lambda: pt.plan is not None)  # flying again once a safe plan comes
    finally:
        pt.stop()


def test_the_service_overhead_around_each_replan_is_measured_apart() -> None:
    clock = {"t": 0.0}  # the thread's timer, advanced by the fakes below

    class Timed(_Planner):
        def step(self, history, now_s, vehicle):
            clock["t"] += 0.020  # 20 ms in the step, of which the planner's stages report 5
            res = super().step(history, now_s, vehicle)
            res.plan.report.timings_ms = {"total": 5.0}
            return res

    def on_plan(plan) -> None:
        clock["t"] += 0.010  # publishing takes 10 ms

    store = _Store()
    vs = VehicleState(np.zeros(3), np.zeros(3), np.zeros(3), 0.0)
    pt = PlannerThread(
        Timed(),
        store,
        lambda: vs,
        InputClock(),
        ServiceConfig(planner_rate_hz=100.0, planner_thread_nice=0),
        on_plan=on_plan,
        timer=lambda: clock["t"],
    )
    store.add_pose(1000.0)
    pt.start()
    try:
        assert _wait(lambda: len(pt.stats.overhead_ms) >= 3)
    finally:
        pt.stop()
    for inputs, building, publish in list(pt.stats.overhead_ms):
        assert inputs == pytest.approx(0.0, abs=1e-9)
        assert building == pytest.approx(15.0)  # 20 ms step - 5 ms of stages
        assert publish == pytest.approx(10.0)
