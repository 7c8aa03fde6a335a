"""``darhp replay-plan BAG``: run the planner offline over a recorded bag and write the plans.

Reads the planner inputs of a rosbag2 bag (MCAP or sqlite3; recorded by ``darhp record`` or by
``ros2 bag record`` with the same topics, under any namespace), and steps a
``RecedingHorizonPlanner`` over them in stamp time at ``--rate-hz`` with a kinematic vehicle
that follows its plans exactly (``service.offline``). Writes ``OUT/plans.jsonl`` (one line per
step: t, reason, error; for a replan the viewpoints, knot times, scores, timings and trajectory
samples) and ``OUT/summary.json``, and prints the summary: replans, replan time (median,
p90, max, measured with ``time.perf_counter``), scores of the chosen viewpoints.

Use it on the bench to see what the planner would have done with a flight's inputs (the
vehicle is idealised: it is always on the plan, so the plans differ from the flight's after
the first one where the real drone was off its plan).
"""

from __future__ import annotations

import logging
from collections import Counter
from pathlib import Path
from typing import Any

try:
    import tomllib
except ImportError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

import numpy as np

from ..planner.config import PlannerConfig
from ..util.config import from_mapping
from .offline import OfflineRun

log = logging.getLogger(__name__)


def load_planner_config(path: Path | None) -> PlannerConfig:
    """The ``[planner]`` table of a darhp TOML file (defaults if None or absent)."""
    if path is None:
        return PlannerConfig()
    with open(path, "rb") as f:
        data = tomllib.load(f)
    return from_mapping(PlannerConfig, data.get("planner", {}), where="planner")


def _stats(values: list[float]) -> dict[str, float] | None:
    if not values:
        return None
    a = np.asarray(values, dtype=np.float64)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return None
    return {
        "n": int(a.size),
        "min": float(a.min()),
        "median": float(np.median(a)),
        "mean": float(a.mean()),
        "p90": float(np.percentile(a, 90)),
        "max": float(a.max()),
    }


def summarise(
    run: OfflineRun, counts: dict[str, int], rejected: dict[str, dict[str, int]]
) -> dict[str, Any]:
    """The summary written to ``summary.json`` and printed."""
    replans = run.replans
    chosen = [float(x) for r in replans if r.plan is not None for x in r.plan.report.chosen_scores]
    return {
        "steps": len(run.steps),
        "waiting_steps": run.waiting,
        "replans": len(replans),
        "failed_steps": sum(1 for s in run.steps if s.error is not None),
        "replan_ms": _stats([r.step_ms for r in replans]),
        "stage_ms_median": {
            stage: float(np.median([r.plan.report.timings_ms[stage] for r in replans if r.plan]))
            for stage in (replans[0].plan.report.timings_ms if replans and replans[0].plan else {})
        },
        "chosen_scores": _stats(chosen),
        "lambda": sorted({r.plan.report.lambda_detect for r in replans if r.plan is not None}),
        "triggers": dict(Counter(str(t) for r in replans for t in r.triggers[:1])),
        "safety": dict(Counter(str(r.plan.safety) for r in replans if r.plan is not None)),
        "hold_steps": sum(1 for s in run.steps if s.hold),
        "infeasible": dict(Counter(str(s.constraint) for s in run.steps if s.constraint)),
        "span_s": (run.steps[-1].now_s - run.steps[0].now_s) if run.steps else 0.0,
        "maps": run.map_versions,
        "map_prepare_ms": run.map_prepare_ms,
        "actor_clouds": run.actor_versions,
        "input_errors": run.input_errors,
        "inputs": counts,
        "rejected_on_decode": rejected,
        "store": run.store_counters,
        "planner_counters": run.planner_counters,
    }
