"""``darhp bench ab --baseline PYTHON --json``: two checkouts' replans, paired.

On a shared VM the core's speed drifts by tens of percent within minutes, so two runs of
``darhp bench replan`` taken apart compare the machine as much as the code. This bench runs
both checkouts at once instead: one worker process per interpreter (``--baseline``, and
``--candidate``, default this one), each its own checkout's planner on the same map and the
same workload (``ab_worker.py``), pinned to the same core, taking turns *every replan* (the
order alternating), so that both see the same machine from one replan to the next. It
reports per stage the median of each side, their ratio, and the median and quartiles of the
per-replan ratios B/A (paired: the drift cancels in each pair). Run ``--baseline`` against
the candidate itself first (an A/A run): its ratios show what the method resolves (about 1 %
here, while the two sides' code placement alone can differ by a few percent between
processes).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

from .util import load_average

WORKER = Path(__file__).with_name("ab_worker.py")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print JSON (the only output format)")
    parser.add_argument(
        "--baseline", required=True, help="the python interpreter of the baseline checkout (A)"
    )
    parser.add_argument(
        "--candidate",
        default=sys.executable,
        help="the python interpreter of the candidate checkout (B; default: this one)",
    )
    parser.add_argument("--points", type=int, default=200_000, help="background points")
    parser.add_argument("--replans", type=int, default=43, help="replans per round (>= 4)")
    parser.add_argument("--rounds", type=int, default=4, help="rounds (a fresh planner each)")
    parser.add_argument("--skip", type=int, default=3, help="untimed replans at a round's start")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cpu", type=int, default=None, help="the core both workers run on")


class _Worker:
    """One checkout's worker process."""

    def __init__(self, python: str, args: argparse.Namespace, cpu: int) -> None:
        cmd = [python, str(WORKER), "--points", str(args.points), "--replans", str(args.replans)]
        cmd += ["--seed", str(args.seed), "--cpu", str(cpu)]
        env = dict(os.environ, NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1")
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env
        )
        hello = self.ask(None)
        if not hello.get("ready"):
            raise RuntimeError(f"{python}: the worker did not start")
        self.checkout = str(Path(hello["darhp"]).parent)

    def ask(self, cmd: str | None) -> dict[str, Any]:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        if cmd is not None:
            self.proc.stdin.write(cmd + "\n")
            self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError("a worker ended early (see its stderr)")
        out: dict[str, Any] = json.loads(line)
        return out

    def close(self) -> None:
        if self.proc.stdin is not None:
            self.proc.stdin.close()
        self.proc.wait(timeout=60)


def _git(checkout: str, *args: str) -> str:
    return subprocess.run(
        ["git", "-C", checkout, *args], capture_output=True, text=True, timeout=10
    ).stdout.strip()


def _commit(checkout: str) -> str | None:
    """The checkout's commit, "+dirty" when its files differ from it; None outside git."""
    try:
        head = _git(checkout, "rev-parse", "--short", "HEAD")
        dirty = _git(checkout, "status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.TimeoutExpired):
        return None
    return (head + ("+dirty" if dirty else "")) or None


def paired(a: list[dict[str, float]], b: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    """Per key of the pairs (replans both sides made): the sides' medians, their ratio, and
    the quartiles of the per-pair ratios B/A."""
    import numpy as np

    out: dict[str, dict[str, float]] = {}
    for key in a[0]:
        x = np.array([p[key] for p in a])
        y = np.array([p[key] for p in b])
        r = y / np.maximum(x, 1e-9)
        out[key] = {
            "a_median_ms": round(float(np.median(x)), 4),
            "b_median_ms": round(float(np.median(y)), 4),
            "ratio_of_medians": round(float(np.median(y) / max(np.median(x), 1e-9)), 3),
            "paired_ratio_median": round(float(np.median(r)), 3),
            "paired_ratio_q25": round(float(np.percentile(r, 25)), 3),
            "paired_ratio_q75": round(float(np.percentile(r, 75)), 3),
        }
    return out


def main(args: argparse.Namespace) -> int:
    if args.replans < args.skip + 1 or args.rounds < 1:
        print("error: --replans must exceed --skip, and --rounds >= 1", file=sys.stderr)
        return 2
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [0]
    cpu = cpus[-1] if args.cpu is None else args.cpu
    if cpu not in cpus:
        print(f"error: --cpu {cpu} is not available (allowed: {cpus})", file=sys.stderr)
        return 2
    load_start = load_average()
    workers = [_Worker(args.baseline, args, cpu), _Worker(args.candidate, args, cpu)]
    pairs: list[tuple[dict[str, float], dict[str, float]]] = []
    try:
        for rnd in range(args.rounds):
            for w in workers:
                w.ask("r")
            for k in range(args.replans):
                order = (0, 1) if (k + rnd) % 2 == 0 else (1, 0)
                got = {i: workers[i].ask(str(k)) for i in order}
                if k >= args.skip and got[0] and got[1]:
                    pairs.append((got[0], got[1]))
    finally:
        for w in workers:
            w.close()
    if not pairs:
        print("error: no replan succeeded on both sides", file=sys.stderr)
        return 1
    stats = paired([p[0] for p in pairs], [p[1] for p in pairs])
    rows = [
        [
            k,
            v["a_median_ms"],
            v["b_median_ms"],
            v["ratio_of_medians"],
            f"{v['paired_ratio_median']} [{v['paired_ratio_q25']}, {v['paired_ratio_q75']}]",
        ]
        for k, v in stats.items()
    ]
    checkouts = [w.checkout for w in workers]
    result = {
        "benchmark": "replan_ab",
        "title": "Replan, two checkouts paired replan by replan on one core",
        "command": "darhp bench ab "
        + " ".join(
            f"--{k} {v}"
            for k, v in (
                ("points", args.points),
                ("replans", args.replans),
                ("rounds", args.rounds),
                ("cpu", cpu),
            )
        )
        + " --baseline <A> --json",
        "table": {
            "columns": ["stage", "A median ms", "B median ms", "B/A", "paired B/A [q25, q75]"],
            "rows": rows,
        },
        "a": {"checkout": checkouts[0], "commit": _commit(checkouts[0])},
        "b": {"checkout": checkouts[1], "commit": _commit(checkouts[1])},
        "pairs": len(pairs),
        "stages": stats,
        "cpu": cpu,
        "loadavg_start": load_start,
        "loadavg_end": load_average(),
        "timer": "thread CPU time (time.thread_time)",
    }
    print(json.dumps(result, indent=2))
    return 0
