"""Shared set-up for the ``darhp bench ...`` subcommands."""

from __future__ import annotations

import os

THREAD_VARS = ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def pin_one_core(*, single_thread_env: bool = False) -> list[int] | None:
    """Pin this process to the last CPU it may run on; return the new affinity.

    With ``single_thread_env`` the numba/OpenMP/BLAS thread-count variables are set to 1
    too (effective for libraries that read them after this call). Returns None where the
    platform has no ``sched_setaffinity``.
    """
    if single_thread_env:
        for var in THREAD_VARS:
            os.environ[var] = "1"
    if not hasattr(os, "sched_setaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpus[-1]})
    return sorted(os.sched_getaffinity(0))


def load_average() -> list[float] | None:
    """The 1, 5 and 15 minute load averages, rounded, or None where unavailable."""
    return [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None
