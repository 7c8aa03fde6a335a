"""``darhp bench warmup``: the planner warm-up from an empty and from a filled numba cache.

Runs ``darhp warmup --json`` twice in child processes with ``NUMBA_CACHE_DIR`` set to a new
empty folder: the first run compiles every kernel (a fresh install), the second loads them
from that cache (every later start). Prints one JSON object: each run's wall seconds,
kernels compiled and loaded, and how long numba's compiler lock was held, with the load
average. This is the time ``darhp run`` spends before it may arm (it overlaps the wait for
the vehicle); nothing of it happens while armed (``tests/service/test_cold_start.py``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from typing import Any

from .util import load_average


def _run(cache_dir: str) -> dict[str, Any]:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    t0 = time.monotonic()
    out = subprocess.run(
        [sys.executable, "-m", "darhp", "-q", "warmup", "--json"],
        env=env,
        capture_output=True,
        text=True,
        timeout=1800,
        check=True,
    )
    wall = time.monotonic() - t0
    report = json.loads(out.stdout)
    return {
        "process_wall_s": round(wall, 2),
        "warmup_s": report["seconds"],
        "compiled": report["compiled"],
        "loaded": report["loaded"],
        "compiler_lock_s": round(report["lock_s"], 2),
        "kernels": report["kernels"],
        "cold": report["cold"],
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="(always JSON; accepted for symmetry)")


def main(args: argparse.Namespace) -> int:
    with tempfile.TemporaryDirectory(prefix="darhp-numba-") as cache:
        load0 = load_average()
        cold = _run(cache)
        warm = _run(cache)
    print(
        json.dumps(
            {
                "bench": "warmup",
                "empty_cache": cold,
                "filled_cache": warm,
                "load_average": [load0, load_average()],
                "cpus": os.cpu_count(),
            },
            indent=2,
        )
    )
    return 0
