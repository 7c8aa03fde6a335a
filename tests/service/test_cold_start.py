"""A first flight from an empty numba cache (issue 12: a fresh install paused the setpoint
stream for 2 s while the kernels compiled in flight, and PX4 left OFFBOARD).

The service runs in a child process with ``NUMBA_CACHE_DIR`` set to an empty folder, against
the simulated vehicle with a map. Asserted from the recorded events (not from how fast the
machine is): the warm-up compiled the kernels and finished before the arm command; numba
never took its compiler lock (no compile, no cache load) from the arm command on; and the
stream never paused: no interval between setpoints reached ``MAX_PAUSE_S``. That bound is
above a busy machine's scheduling noise (the 50 Hz stream's worst interval was 40-52 ms
at load 3-4, up to 0.42 s at load 14 with six other jobs on 2 cores, and 0.52 / 0.59 s once
each in CI runs on this 2-core VM, where the same flight run again alone gave 28 ms) and
below the pause a compile or cache load in flight caused (2.06 s); the compiler lock itself
is asserted directly. The 100 ms goal is measured, not asserted here (service/README.md,
"Cold start").
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[2]
MAX_PAUSE_S = 1.0


def test_first_flight_from_an_empty_numba_cache(tmp_path: Path) -> None:
    cache = tmp_path / "numba-cache"
    cache.mkdir()
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache), PYTHONUNBUFFERED="1")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "-q",
            "-s",
            "-p",
            "no:cacheprovider",
            "-o",
            "timeout=590",
            "tests/service/cold_start_flight.py",
        ],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("COLD-START-RECORD ")]
    assert proc.returncode == 0 and lines, proc.stderr[-4000:]
    rec = json.loads(lines[-1].split(" ", 1)[1])
    assert rec["chased"], rec["transitions"]
    stamps = {}
    for state, t in rec["transitions"]:
        stamps.setdefault(state, t)
    armed_at = stamps["arming"]
    w = rec["warmup"]
    # the cache really was empty: the warm-up compiled, and it ended before the arm command
    assert w is not None and w["compiled"] > 0 and not w["cold"], w
    assert any(cache.rglob("*.nbi")), "nothing was cached"
    assert w["end_mono_s"] <= armed_at
    # numba took its compiler lock before arming (the warm-up) and never after
    assert rec["kernel_events"] and min(t for t, _, _ in rec["kernel_events"]) < armed_at
    after = [e for e in rec["kernel_events"] if e[0] + e[1] >= armed_at]
    assert not after and rec["events_while_armed"] == 0, after
    # the stream never paused from its first setpoint on
    assert rec["first_setpoint_mono_s"] > armed_at and rec["setpoints_sent"] > 300
    assert max(rec["intervals_s"]) < MAX_PAUSE_S, max(rec["intervals_s"])
    assert rec["replans"] >= 3 and rec["lambda"] and rec["lambda"] > 0  # flew with the map
    assert rec["exit_code"] == 0
