"""``darhp evaluate metric``: the command line of ``darhp.sim.eval.metric`` (arguments -> its functions)."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

from .options import (
    add_camera_attitude_argument,
    add_detector_model_argument,
    add_parallel_arguments,
)


def _seed_list(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part[1:]:
            a, b = part.split("-", 1)
            out += list(range(int(a), int(b) + 1))
        else:
            out.append(int(part))
    if not out:
        raise argparse.ArgumentTypeError(f"no seeds in {text!r}")
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``darhp evaluate metric``."""
    from ..sim.world.scene import ALL_SCENE_KINDS, HELD_OUT_SEEDS, TRAIN_SEEDS

    parser.add_argument(
        "--clips", type=int, default=2000, help="number of clips (default 2000; ~8 per view sphere)"
    )
    parser.add_argument(
        "--split",
        choices=("heldout", "train"),
        default="heldout",
        help=f"scene seeds: held-out {HELD_OUT_SEEDS.start}.. or training {TRAIN_SEEDS.start}..",
    )
    parser.add_argument(
        "--scenes", type=int, default=25, help="number of scenes (seeds from the split)"
    )
    parser.add_argument(
        "--seeds", type=_seed_list, default=None, help="explicit scene seeds, e.g. 0-9,20"
    )
    parser.add_argument(
        "--scene-kind", choices=ALL_SCENE_KINDS, default="mixed", help="scene generator"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the clip sampling and noise")
    parser.add_argument("--points", type=int, default=200_000, help="background points per scene")
    parser.add_argument("--frames", type=int, default=12, help="frames per clip (at --fps)")
    parser.add_argument("--fps", type=float, default=10.0, help="clip frame rate")
    add_camera_attitude_argument(parser)
    parser.add_argument("--trackers", default=None, help="comma-separated trackers (default all)")
    parser.add_argument(
        "--variants", default=None, help="comma-separated score variants (default all)"
    )
    parser.add_argument("--bootstrap", type=int, default=1000, help="bootstrap resamples")
    parser.add_argument(
        "--out", type=Path, default=None, help="report folder (default darhp-metric-<time>)"
    )
    parser.add_argument(
        "--analyse",
        type=Path,
        default=None,
        metavar="CLIPS_JSONL",
        help="no clips: recompute the tables from a run's clips.jsonl (e.g. a partial run)",
    )
    parser.add_argument(
        "--rescore",
        action="store_true",
        help="with --analyse: recompute the planner-render scores of --variants for the recorded "
        "clips (e.g. a new variant), keeping their footage and tracker results",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue a stopped run in --out with the same options: keep the clips in its "
        "clips.jsonl, run the missing ones",
    )
    parser.add_argument("--json", action="store_true", help="print the correlation table as JSON")
    add_detector_model_argument(parser)
    add_parallel_arguments(parser)


def main(args: argparse.Namespace) -> int:
    """Check the options, run ``measure_metric`` and print its table (or JSON)."""
    from ..sim.eval import report
    from ..sim.eval.detector import DetectorError
    from ..sim.eval.metric import MetricError, MetricSpec, markdown, measure_metric, variant_params
    from ..sim.eval.parallel import ParallelError
    from ..sim.eval.trackers import ALL_TRACKER_NAMES
    from ..sim.world.scene import HELD_OUT_SEEDS, TRAIN_SEEDS

    if getattr(args, "verbose", 0) < 1:
        logging.getLogger("darhp.sim.vehicle").setLevel(logging.WARNING)
    trackers = (
        list(ALL_TRACKER_NAMES)
        if args.trackers is None
        else [t.strip() for t in args.trackers.split(",") if t.strip()]
    )
    unknown = sorted(set(trackers) - set(ALL_TRACKER_NAMES))
    if unknown:
        print(
            f"darhp evaluate metric: unknown tracker(s) {unknown}; choose from {list(ALL_TRACKER_NAMES)}",
            file=sys.stderr,
        )
        return 2
    names = None if args.variants is None else tuple(v.strip() for v in args.variants.split(","))
    try:
        variant_params(None if names is None else list(names))
    except ValueError as exc:
        print(f"darhp evaluate metric: {exc}", file=sys.stderr)
        return 2
    if args.clips < 1 or args.scenes < 1 or args.frames < 2:
        print("darhp evaluate metric: --clips, --scenes >= 1 and --frames >= 2", file=sys.stderr)
        return 2
    base = HELD_OUT_SEEDS if args.split == "heldout" else TRAIN_SEEDS
    seeds = args.seeds if args.seeds is not None else [base.start + i for i in range(args.scenes)]
    if args.resume and (args.out is None or args.analyse is not None):
        print(
            "darhp evaluate metric: --resume needs the --out of the run, and no --analyse",
            file=sys.stderr,
        )
        return 2
    out = args.out or Path(f"darhp-metric-{time.strftime('%Y%m%d-%H%M%S')}")
    spec = MetricSpec(
        out=out,
        seeds=tuple(seeds),
        split=args.split if args.seeds is None else "explicit",
        clips=args.clips,
        scene_kind=args.scene_kind,
        points=args.points,
        frames=args.frames,
        fps=args.fps,
        camera_attitude=args.camera_attitude,
        seed=args.seed,
        trackers=tuple(trackers),
        variants=names,
        bootstrap=args.bootstrap,
        analyse=args.analyse,
        rescore=args.rescore,
        resume=args.resume,
        detector_model=getattr(args, "detector_model", None),
        workers=getattr(args, "workers", None),
        scheduler=getattr(args, "scheduler", None),
    )
    try:
        result = measure_metric(spec)
    except (ParallelError, DetectorError, MetricError) as exc:
        print(f"darhp evaluate metric: {exc}", file=sys.stderr)
        return 1
    setup, table = result["setup"], result["mean_iou"]
    if args.json:
        print(json.dumps(report.to_jsonable({"setup": setup, "mean_iou": table}), indent=2))
    else:
        print(markdown(table, setup["trackers"], setup))
        print(f"report: {out.resolve()} ({setup['wall_s']:.0f} s)")
    return 0
