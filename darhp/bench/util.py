"""Shared set-up for the ``darhp bench ...`` subcommands."""

from __future__ import annotations

import os

THREAD_VARS = ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def pin_one_core(*, single_thread_env: bool = False, cpu: int | None = None) -> list[int] | None:
    """Pin this process to one CPU (``cpu``, or the last one it may run on); return the new
    affinity.

    With ``single_thread_env`` the numba/OpenMP/BLAS thread-count variables are set to 1
    too (effective for libraries that read them after this call). Returns None where the
    platform has no ``sched_setaffinity``. Raises ValueError when ``cpu`` is not one of the
    CPUs this process may run on.
    """
    if single_thread_env:
        for var in THREAD_VARS:
            os.environ[var] = "1"
    if not hasattr(os, "sched_setaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    if cpu is not None and cpu not in cpus:
        raise ValueError(f"CPU {cpu} is not available to this process (allowed: {cpus})")
    os.sched_setaffinity(0, {cpus[-1] if cpu is None else cpu})
    return sorted(os.sched_getaffinity(0))


def load_average() -> list[float] | None:
    """The 1, 5 and 15 minute load averages, rounded, or None where unavailable."""
    return [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None


def cpu_ticks(cpu: int) -> list[int] | None:
    """The kernel's time counters of one CPU (``/proc/stat``: user, nice, system, idle,
    iowait, irq, softirq, steal, ...), in clock ticks, or None where unavailable."""
    try:
        with open("/proc/stat") as fh:
            for line in fh:
                name, *fields = line.split()
                if name == f"cpu{cpu}":
                    return [int(x) for x in fields]
    except OSError:
        return None
    return None


def steal_percent(before: list[int] | None, after: list[int] | None) -> float | None:
    """The share of a CPU's time the hypervisor gave to others between two ``cpu_ticks``
    readings (the steal column), in %, or None when unknown."""
    if before is None or after is None or len(before) < 8 or len(after) < 8:
        return None
    delta = [b - a for a, b in zip(before, after, strict=False)][:8]
    total = sum(delta)
    return round(100.0 * delta[7] / total, 1) if total > 0 else None
