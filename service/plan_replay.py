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

import argparse
import json
import logging
import time
from collections import Counter
from pathlib import Path
from typing import Any

try:
    import tomllib
except ImportError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

import numpy as np

from ..comms.bag import read_bag_events
from ..comms.config import load_comms_config, with_namespace
from ..comms.errors import BagError
from ..comms.inputs import ACTOR_CLOUD, INPUT_KINDS, MAP_CLOUD, POSE
from ..planner.config import PlannerConfig
from ..util.config import ConfigError, from_mapping
from .offline import OfflineRun, StepRecord, plan_over_events, step_to_json

log = logging.getLogger(__name__)


def load_planner_config(path: Path | None) -> PlannerConfig:
    """The ``[planner]`` table of a darhp TOML file (defaults if None or absent)."""
    if path is None:
        return PlannerConfig()
    with open(path, "rb") as f:
        data = tomllib.load(f)
    return from_mapping(PlannerConfig, data.get("planner", {}), where="planner")


def parse_topics(items: list[str]) -> dict[str, str]:
    """``["target_pose=/a/b", ...]`` -> ``{"target_pose": "/a/b"}``; ValueError if malformed."""
    out: dict[str, str] = {}
    for item in items:
        kind, sep, topic = item.partition("=")
        if not sep or kind not in INPUT_KINDS or not topic:
            raise ValueError(
                f"bad --topic {item!r}; expected KIND=TOPIC with KIND in {INPUT_KINDS}"
            )
        out[kind] = topic
    return out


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


def _trigger(reason: str) -> str:
    """The first trigger of a reason string, without its numbers."""
    head = reason.split(";")[0].strip()
    for word in ("accumulated error", "plan age", "time went backwards"):
        if head.startswith(word):
            return word
    return head


def summarise(
    run: OfflineRun, counts: dict[str, int], rejected: dict[str, dict[str, int]]
) -> dict[str, Any]:
    """The summary written to ``summary.json`` and printed."""
    replans = run.replans
    chosen = [float(x) for r in replans if r.plan is not None for x in r.plan.chosen_scores]
    return {
        "steps": len(run.steps),
        "waiting_steps": run.waiting,
        "replans": len(replans),
        "failed_steps": sum(1 for s in run.steps if s.error is not None),
        "replan_ms": _stats([r.step_ms for r in replans]),
        "stage_ms_median": {
            stage: float(np.median([r.plan.timings_ms[stage] for r in replans if r.plan]))
            for stage in (replans[0].plan.timings_ms if replans and replans[0].plan else {})
        },
        "chosen_scores": _stats(chosen),
        "lambda": sorted({r.plan.lambda_detect for r in replans if r.plan is not None}),
        "triggers": dict(Counter(_trigger(r.reason) for r in replans)),
        "safety": dict(Counter(str(r.plan.safety) for r in replans if r.plan is not None)),
        "hold_steps": sum(1 for s in run.steps if s.hold),
        "infeasible": dict(Counter(s.infeasible.split(":", 1)[0] for s in run.steps if s.infeasible)),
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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", type=Path, help="rosbag2 directory (MCAP or sqlite3)")
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="output directory (default: BAG-plans next to the bag)",
    )
    parser.add_argument(
        "--rate-hz", type=float, default=5.0, help="planner step rate on the stamps' clock"
    )
    parser.add_argument(
        "--config", type=Path, default=None, help="darhp TOML ([planner] and [comms] tables)"
    )
    parser.add_argument(
        "--start", type=float, default=0.0, help="plan from this many seconds after the first pose"
    )
    parser.add_argument(
        "--duration", type=float, default=None, help="plan this many seconds (default: to the end)"
    )
    parser.add_argument(
        "--samples", type=int, default=21, help="trajectory samples per plan in the JSON"
    )
    parser.add_argument(
        "--topic",
        action="append",
        default=[],
        metavar="KIND=TOPIC",
        help="use TOPIC for input KIND (target_pose, target_cloud, map_cloud); repeatable",
    )
    parser.add_argument(
        "--namespace", default=None, help="prefer /NS/<key> topics (overrides the config)"
    )
    parser.add_argument("--force", action="store_true", help="overwrite OUT/plans.jsonl")


def main(args: argparse.Namespace) -> int:
    out: Path = args.out if args.out is not None else args.bag.parent / f"{args.bag.name}-plans"
    plans_path = out / "plans.jsonl"
    if plans_path.exists() and not args.force:
        log.error("%s exists; use --force to overwrite", plans_path)
        return 1
    try:
        planner_cfg = load_planner_config(args.config)
        comms_cfg = with_namespace(load_comms_config(args.config), args.namespace)
        topics = parse_topics(args.topic)
    except (ConfigError, OSError, tomllib.TOMLDecodeError, ValueError) as exc:
        log.error("config: %s", exc)
        return 2
    if not args.rate_hz > 0 or args.start < 0 or (args.duration is not None and args.duration <= 0):
        log.error("--rate-hz and --duration must be > 0, --start >= 0")
        return 2
    try:
        stream = read_bag_events(args.bag, comms_cfg, topics or None)
    except BagError as exc:
        log.error("%s", exc)
        return 1
    counts = {k: stream.count(k) for k in (POSE, ACTOR_CLOUD, MAP_CLOUD)}
    for kind, reasons in stream.rejected.items():
        log.warning("%s: rejected on decode: %s", kind, reasons)
    if counts[POSE] == 0:
        log.error("%s has no valid actor pose: nothing to plan", args.bag)
        return 1
    out.mkdir(parents=True, exist_ok=True)
    print(
        f"{args.bag}: {counts[POSE]} poses, {counts[MAP_CLOUD]} maps, {counts[ACTOR_CLOUD]} actor clouds; "
        f"planning at {args.rate_hz:g} Hz",
        flush=True,
    )
    with plans_path.open("w") as f:

        def write(rec: StepRecord) -> None:
            f.write(json.dumps(step_to_json(rec, args.samples), allow_nan=False) + "\n")

        t_first = next(e.stamp_ns for e in stream.events if e.kind == POSE)
        start_ns = t_first + round(args.start * 1e9)
        end_ns = None if args.duration is None else start_ns + round(args.duration * 1e9)
        run = plan_over_events(
            stream.events,
            planner_cfg,
            comms_cfg=comms_cfg,
            rate_hz=args.rate_hz,
            start_ns=start_ns,
            end_ns=end_ns,
            timer=time.perf_counter,
            on_step=write,
        )
    summary = summarise(run, counts, stream.rejected)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    ms, sc = summary["replan_ms"], summary["chosen_scores"]
    print(
        f"{summary['steps']} steps over {summary['span_s']:.1f} s, {summary['replans']} replans "
        f"({summary['failed_steps']} failed steps), triggers {summary['triggers']}"
    )
    if ms is not None:
        print(
            f"replan ms: median {ms['median']:.1f}, p90 {ms['p90']:.1f}, max {ms['max']:.1f}"
            f" (map prepare ms: {', '.join(f'{x:.0f}' for x in run.map_prepare_ms) or '-'})"
        )
    if sc is not None:
        print(
            f"chosen viewpoint scores: min {sc['min']:.3f}, median {sc['median']:.3f}, "
            f"mean {sc['mean']:.3f}, max {sc['max']:.3f} (lambda {summary['lambda']})"
        )
    print(f"wrote {plans_path} and {out / 'summary.json'}")
    return 0
