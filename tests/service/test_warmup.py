"""service.warmup: the warm-up reaches every planner kernel; the monitor sees compiles."""

from __future__ import annotations

import threading

import numpy as np
from numba import njit

from darhp.planner.config import PlannerConfig
from darhp.service.warmup import KernelMonitor, planner_dispatchers, warm_up


def test_the_warm_up_leaves_no_planner_kernel_without_code() -> None:
    report = warm_up(PlannerConfig())
    assert report.kernels == len(planner_dispatchers()) >= 20
    assert report.cold == ()
    assert report.end_mono_s > report.start_mono_s
    # it went through the repair and the plain (no map) chase, not only the easy path
    assert "repaired" in report.plans and "unchecked" in report.plans
    kernels = planner_dispatchers()
    assert kernels["_render_kernels.score_views"].overloads  # render + score


def test_the_monitor_records_a_compile_with_its_thread_and_duration() -> None:
    @njit(cache=False)
    def twice(x):
        return 2.0 * x

    seen = []
    with KernelMonitor() as mon:
        mon.on_event = seen.append
        t = threading.Thread(target=lambda: twice(np.float64(3.0)), name="compiler-test")
        t.start()
        t.join()
        assert twice(4.0) == 8.0  # already compiled: no lock taken
    assert mon.count >= 1 and len(seen) == mon.count
    assert any(e.thread == "compiler-test" and e.duration_s > 0 for e in mon.events)
    n = mon.count
    twice(np.int64(2))  # uninstalled: not recorded
    assert mon.count == n
