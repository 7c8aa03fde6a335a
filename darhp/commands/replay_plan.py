"""``darhp replay plan``: the command line of ``darhp.service.plan_replay`` (arguments -> its functions)."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

from ..comms.bag import read_bag_events
from ..comms.config import load_comms_config, with_namespace
from ..comms.errors import BagError
from ..comms.inputs import ACTOR_CLOUD, INPUT_KINDS, MAP_CLOUD, POSE
from ..service.offline import StepRecord, plan_over_events, step_to_json
from ..service.plan_replay import load_planner_config, summarise
from ..util.config import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

log = logging.getLogger(__name__)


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
