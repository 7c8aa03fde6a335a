"""``darhp evaluate``: the command line of ``darhp.sim.eval.evaluate`` (arguments -> its functions)."""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

from .options import (
    add_camera_attitude_argument,
    add_detector_model_argument,
    add_footage_arguments,
    add_parallel_arguments,
)


def _float_list(text: str) -> list[float]:
    try:
        vals = [float(v) for v in text.replace(" ", "").split(",") if v]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, got {text!r}"
        ) from None
    if not vals or any(not math.isfinite(v) or v < 0 for v in vals):
        raise argparse.ArgumentTypeError(f"lambdas must be finite and >= 0, got {text!r}")
    return vals


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``darhp evaluate``."""
    from ..sim.eval.trackers import ALL_TRACKER_NAMES
    from ..sim.world.scene import ALL_SCENE_KINDS

    parser.add_argument(
        "--lambdas",
        type=_float_list,
        default=None,
        help="comma-separated lambda values to fly (default 0 and the planner config's lambda_detect)",
    )
    parser.add_argument("--duration", type=float, default=60.0, help="mission length, sim seconds")
    parser.add_argument("--scenes", type=int, default=1, help="number of random scenes (seeds)")
    parser.add_argument("--seed", type=int, default=0, help="first scene seed")
    parser.add_argument(
        "--scene", type=Path, default=None, help="evaluate on a scene file (PLY/NPZ)"
    )
    parser.add_argument(
        "--points", type=int, default=200_000, help="background points of generated scenes"
    )
    parser.add_argument(
        "--scene-kind",
        choices=ALL_SCENE_KINDS,
        default="snow",
        help="generated scenes: the paper's snowy one, the mixed grounds/walls/outfits, or "
        "camouflage (the actor on a path of its own colour, a contrasting wall beside it) "
        "(held-out seeds start at 1000)",
    )
    parser.add_argument(
        "--observations",
        choices=("truth", "noisy"),
        default="truth",
        help="planner input: the actor's true pose (paper) or noisy observations",
    )
    add_footage_arguments(parser)
    parser.add_argument(
        "--camera-pitch-deg",
        type=float,
        default=None,
        help="camera mount pitch, negative down (default: down by the view sphere's elevation)",
    )
    add_camera_attitude_argument(parser)
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        help="TOML file whose [planner] table overrides the planner defaults",
    )
    parser.add_argument(
        "--trackers", default=",".join(ALL_TRACKER_NAMES), help="comma-separated trackers to run"
    )
    add_detector_model_argument(parser)
    add_parallel_arguments(parser)
    parser.add_argument("--no-video", action="store_true", help="skip the MP4 footage")
    parser.add_argument(
        "--out", type=Path, default=None, help="report folder (default darhp-eval-<timestamp>)"
    )
    parser.add_argument("--json", action="store_true", help="print the results as JSON to stdout")


def main(args: argparse.Namespace) -> int:
    """Check the options, run ``evaluate`` and print its tables (or JSON)."""
    from ..sim.eval import report
    from ..sim.eval.detector import DetectorError
    from ..sim.eval.evaluate import (
        NOT_REPRODUCED,
        EvaluationSpec,
        evaluate,
        load_planner_config,
        tables,
    )
    from ..sim.eval.mission import MissionConfig
    from ..sim.eval.parallel import ParallelError
    from ..sim.eval.trackers import ALL_TRACKER_NAMES
    from ..sim.world.world import load_world

    if getattr(args, "verbose", 0) < 1:
        # the simulated vehicle logs every mode change at INFO: quiet it unless -v
        logging.getLogger("darhp.sim.vehicle").setLevel(logging.WARNING)
    lambdas = None if args.lambdas is None else list(dict.fromkeys(args.lambdas))
    tracker_names = [n.strip() for n in args.trackers.split(",") if n.strip()]
    unknown = sorted(set(tracker_names) - set(ALL_TRACKER_NAMES))
    if unknown:
        print(
            f"darhp evaluate: unknown tracker(s) {unknown}; choose from {list(ALL_TRACKER_NAMES)}",
            file=sys.stderr,
        )
        return 2
    if args.duration <= 0 or args.scenes < 1:
        print("darhp evaluate: --duration must be > 0 and --scenes >= 1", file=sys.stderr)
        return 2
    if args.workers is not None and args.workers < 1:
        print("darhp evaluate: --workers must be >= 1", file=sys.stderr)
        return 2
    try:
        pcfg = load_planner_config(args.config)
    except (OSError, ValueError, tomllib.TOMLDecodeError) as exc:
        print(f"darhp evaluate: cannot load planner config {args.config}: {exc}", file=sys.stderr)
        return 2
    if lambdas is None:
        lambdas = list(dict.fromkeys([0.0, float(pcfg.lambda_detect)]))
    mcfg = MissionConfig(
        duration_s=float(args.duration),
        observations=args.observations,
        footage_fps=float(args.fps),
        camera_pitch_deg=args.camera_pitch_deg,
        camera_attitude=args.camera_attitude,
        seed=int(args.seed),
    )
    if args.scene is not None:
        scenes: list[tuple[str, int | None]] = [(str(args.scene), None)]
        try:
            load_world(args.scene)  # a clear error here rather than in a worker
        except (OSError, ValueError) as exc:
            print(f"darhp evaluate: cannot build scene {args.scene}: {exc}", file=sys.stderr)
            return 2
    else:
        scenes = [(f"seed{args.seed + i}", args.seed + i) for i in range(args.scenes)]
    out = args.out or Path(f"darhp-eval-{time.strftime('%Y%m%d-%H%M%S')}")
    spec = EvaluationSpec(
        out=out,
        planner=pcfg,
        mission=mcfg,
        lambdas=tuple(lambdas),
        scenes=tuple(scenes),
        scene_file=args.scene,
        scene_kind=str(args.scene_kind),
        points=int(args.points),
        footage_px=(int(args.width), int(args.height), float(args.hfov_deg)),
        trackers=tuple(tracker_names),
        video=not args.no_video,
        detector_model=args.detector_model,
        workers=args.workers,
        scheduler=args.scheduler,
    )
    try:
        result = evaluate(spec)
    except (ParallelError, DetectorError) as exc:
        print(f"darhp evaluate: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(report.to_jsonable(result), indent=2))
        return 0
    summaries, wins, setup = result["runs"], result["win_rate"], result["setup"]
    h1, r1, h2, r2 = tables(summaries, lambdas, tracker_names)
    print(report.text_table(h1, r1))
    print()
    print(report.text_table(h2, r2))
    print()
    if wins:
        rows = [[n, v] for n, v in wins["mean_iou"].items()]
        rows += [
            ["mean over trackers", wins["all_trackers_mean_iou"]],
            ["footage detectability", wins["detectability_mean"]],
            ["travel ratio (DA / plain)", wins["travel_ratio_mean"]],
        ]
        print(
            f"win rate of lambda={wins['lambda_da']:g} over lambda={wins['lambda_plain']:g} "
            f"({wins['scenes']} scenes):"
        )
        print(report.text_table(["", "win rate"], rows))
        print()
    print(NOT_REPRODUCED)
    print(f"report: {out.resolve()} ({setup['wall_s']:.0f} s)")
    return 0
