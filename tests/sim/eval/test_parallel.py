"""Serial, process-pool and Dask runs of the evaluation's tasks give identical results, and
the workers run numba and BLAS on one thread each."""

from __future__ import annotations

import numpy as np
import pytest

from darhp.planner.config import PlannerConfig
from darhp.sim.eval import detector as D
from darhp.sim.eval.evaluate import RunTask, run_task
from darhp.sim.eval.mission import MissionConfig
from darhp.sim.eval.parallel import (
    THREAD_VARS,
    ParallelError,
    TaskRunner,
    run_tasks,
    worker_threads,
)

distributed = pytest.importorskip("distributed")


@pytest.fixture(scope="module")
def cluster():
    """A two-process Dask cluster on loopback (no dashboard)."""
    with distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
        silence_logs=40,
    ) as c:
        yield c


def _runners(cluster):
    return {
        "serial": TaskRunner(1),
        "pool": TaskRunner(2),
        "dask": TaskRunner(scheduler=cluster.scheduler_address),
    }


def _summary_key(run):
    """Everything of a run that is not a wall-clock time."""
    s = run.summary()
    return {
        "metrics": s["travel_distance_m"],
        "detectability": run.detectability.tolist(),
        "path": run.log.p_enu_m.tolist(),
        "replans": s["replans"],
        "ious": {n: np.nan_to_num(t.iou, nan=-1).tolist() for n, t in run.trackers.items()},
        "boxes": {n: t.boxes for n, t in run.trackers.items()},
    }


def test_runners_give_identical_runs_and_pin_threads(cluster, tiny_detector):
    tasks = [
        RunTask(
            "seed0",
            0,
            None,
            "snow",
            3000,
            1.0,
            PlannerConfig(),
            MissionConfig(duration_s=1.0, footage_fps=5.0),
            lam,
            (160, 120, 120.0),
            ("KCF", "Detector"),
            False,
            tiny_detector[0],
            show=False,
        )
        for lam in (0.0, 20.0)
    ]
    results = {}
    for name, runner in _runners(cluster).items():
        with runner:
            assert runner.kind == name
            if name != "serial":  # (in process, nothing is pinned)
                threads = list(runner.map(worker_threads, range(2)))
                assert threads == [dict.fromkeys(THREAD_VARS, "1")] * 2
            # in reverse order: the results must not depend on which ran first
            runs = list(runner.map(run_task, tasks[::-1]))[::-1]
            images = D.footage_images(
                2, D.TRAIN_SEEDS[:2], map_fn=lambda fn, xs, r=runner: list(r.map(fn, xs))
            )
        results[name] = (
            [_summary_key(r) for r in runs],
            [(im.rgb.tobytes(), im.box) for im in images],
        )
    assert results["serial"][1][0] != results["serial"][1][1]  # two scenes, two images
    assert results["pool"] == results["serial"]
    assert results["dask"] == results["serial"]


def test_unreachable_scheduler_is_a_clear_error():
    with pytest.raises(ParallelError, match="cannot reach the Dask scheduler"):
        with TaskRunner(scheduler="tcp://127.0.0.1:9", connect_timeout_s=1.0):
            pass


def test_workers_must_be_positive():
    with pytest.raises(ValueError, match="workers must be >= 1"):
        TaskRunner(0)


def test_run_tasks_keeps_item_order_and_reports_each_result():
    seen: list[int] = []
    assert run_tasks(abs, [-3, 1, -2], workers=1, progress=seen.append) == [3, 1, 2]
    assert seen == [3, 1, 2]
