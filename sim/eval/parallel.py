"""Run independent tasks (missions, clips, scenes) on every core or on a Dask cluster.

``TaskRunner.map(fn, items)`` is ``map``: results in the order of ``items``, whatever ran
where. Tasks must be pure (their result depends only on their argument, every random draw
seeded from it), so a serial, a process-pool and a Dask run give identical results
(tested). ``fn`` and the items must pickle: module-level functions, ``functools.partial``
of them, dataclasses.

- ``workers=1``: in this process (the builtin ``map``), nothing to spawn.
- ``workers=N`` (default: the cores this process may use): a ``ProcessPoolExecutor`` of N
  *spawned* processes (never forked: the caller may hold threads, zenoh sessions or numba's
  thread pool). Each worker pins numba, OpenMP and BLAS to one thread before it imports
  them, so N workers use N cores.
- ``scheduler="tcp://host:8786"``: a ``dask.distributed`` cluster (``pip install
  'darhp[cluster]'``; every worker needs darhp installed at the same version). Workers are
  pinned the same way (``Client.run``) before the tasks go out.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any, TypeVar

log = logging.getLogger(__name__)

T = TypeVar("T")
R = TypeVar("R")

THREAD_VARS = ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


class ParallelError(RuntimeError):
    """The cluster cannot be reached or dask is not installed."""


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except AttributeError:  # not Linux
        return max(os.cpu_count() or 1, 1)


def pin_threads() -> None:
    """One thread for numba, OpenMP and BLAS in this (worker) process: the variables are
    set for libraries not yet imported, and numba's pool is capped if already loaded."""
    for var in THREAD_VARS:
        os.environ[var] = "1"
    import sys

    numba = sys.modules.get("numba")
    if numba is not None:
        try:
            numba.set_num_threads(1)
        except (ValueError, RuntimeError) as exc:  # a pool already launched with fewer
            log.debug("numba.set_num_threads(1): %s", exc)


def worker_threads(_item: object = None) -> dict[str, str]:
    """The thread variables as a worker process sees them (a task for tests)."""
    return {v: os.environ.get(v, "") for v in THREAD_VARS}


class TaskRunner:
    """Maps pure tasks over a process pool, a Dask cluster, or this process.

    Parameters
    ----------
    workers : processes for a local run; None = ``available_cores()``, 1 = in this
        process. Ignored with a scheduler (the cluster has its own workers).
    scheduler : a Dask scheduler address (``tcp://host:8786``) or a ``distributed.Client``.
    connect_timeout_s : how long to try to reach the scheduler.

    Use as a context manager (the pool or the client is closed on exit).
    """

    def __init__(
        self, workers: int | None = None, scheduler: Any = None, connect_timeout_s: float = 20.0
    ) -> None:
        if workers is not None and workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.scheduler = scheduler
        self.connect_timeout_s = float(connect_timeout_s)
        self.workers = available_cores() if workers is None else int(workers)
        self._pool: Any = None
        self._client: Any = None
        self._own_client = False

    @property
    def kind(self) -> str:
        """``"dask"``, ``"pool"`` or ``"serial"``."""
        if self.scheduler is not None:
            return "dask"
        return "pool" if self.workers > 1 else "serial"

    def describe(self) -> dict[str, Any]:
        """What ran the tasks (for a report's setup)."""
        if self.kind != "dask":
            return {"kind": self.kind, "workers": self.workers}
        out: dict[str, Any] = {"kind": "dask", "scheduler": str(self.scheduler)}
        if self._client is not None:
            info = self._client.scheduler_info()
            out["scheduler"] = str(info.get("address", self.scheduler))
            out["workers"] = len(info.get("workers", {}))
        return out

    def __enter__(self) -> TaskRunner:
        if self.kind == "dask":
            self._client = self._connect(self.scheduler)
            self._client.run(pin_threads)
        elif self.kind == "pool":
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            self._pool = ProcessPoolExecutor(
                max_workers=self.workers,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=pin_threads,
            )
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        if self._client is not None and self._own_client:
            self._client.close()
        self._client = None

    def _connect(self, scheduler: Any) -> Any:
        try:
            from distributed import Client
        except ImportError as exc:
            raise ParallelError(
                "--scheduler needs dask.distributed: pip install 'darhp[cluster]'"
            ) from exc
        if isinstance(scheduler, Client):
            return scheduler
        self._own_client = True
        try:
            return Client(str(scheduler), timeout=f"{self.connect_timeout_s}s")
        except (OSError, TimeoutError) as exc:
            raise ParallelError(f"cannot reach the Dask scheduler {scheduler}: {exc}") from exc

    def map(self, fn: Callable[[T], R], items: Iterable[T], chunksize: int = 1) -> Iterator[R]:
        """``fn`` over ``items``, results in ``items``' order (lazily: iterate to get them;
        a task's exception is raised when its result is reached)."""
        seq: Sequence[T] = list(items)
        if self.kind == "serial":
            return map(fn, seq)
        if self.kind == "pool":
            if self._pool is None:
                raise RuntimeError("TaskRunner used outside its 'with' block")
            return self._pool.map(fn, seq, chunksize=max(int(chunksize), 1))
        if self._client is None:
            raise RuntimeError("TaskRunner used outside its 'with' block")
        # pure=False: every item is its own task even if two items are equal
        futures = self._client.map(fn, seq, pure=False)
        return (f.result() for f in futures)


def run_tasks(
    fn: Callable[[T], R],
    items: Iterable[T],
    *,
    workers: int | None = None,
    scheduler: Any = None,
    progress: Callable[[R], None] | None = None,
    chunksize: int = 1,
) -> list[R]:
    """``list(TaskRunner(workers, scheduler).map(fn, items))``, calling ``progress`` with
    each result as it is reached."""
    out: list[R] = []
    with TaskRunner(workers, scheduler) as runner:
        for r in runner.map(fn, items, chunksize=chunksize):
            out.append(r)
            if progress is not None:
                progress(r)
    return out
