"""``darhp demo``: the command line of ``darhp.sim.eval.demo`` (arguments -> its functions)."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from ..sim.eval.demo import Demo, DemoError, DemoOptions
from .options import add_footage_arguments


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--duration", type=float, default=60.0, help="mission length, seconds (real time)"
    )
    parser.add_argument(
        "--plain", action="store_true", help="fly plain RHP (lambda = 0) for comparison"
    )
    parser.add_argument(
        "--lambda",
        dest="lambda_detect",
        type=float,
        default=None,
        help="detectability weight lambda (default: the planner config's, planner.lambda_detect)",
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="report folder (default ./darhp-report-<timestamp>)"
    )
    parser.add_argument("--seed", type=int, default=0, help="scene seed")
    parser.add_argument("--points", type=int, default=200_000, help="background points")
    add_footage_arguments(parser)
    parser.add_argument(
        "--takeoff-timeout",
        type=float,
        default=90.0,
        help="seconds to wait for the service to reach OFFBOARD",
    )
    parser.add_argument(
        "--stop-timeout",
        type=float,
        default=15.0,
        help="seconds darhp run may take to exit after SIGTERM",
    )


def main(args: argparse.Namespace) -> int:
    if getattr(args, "verbose", 0) < 1:
        logging.getLogger("darhp.sim.vehicle").setLevel(logging.WARNING)
    if not (args.duration > 0 and args.fps > 0 and args.points >= 1):
        print("darhp demo: --duration and --fps must be > 0, --points >= 1", file=sys.stderr)
        return 2
    demo = Demo(
        DemoOptions(
            duration_s=args.duration,
            plain=args.plain,
            lambda_detect=args.lambda_detect,
            out=args.out,
            seed=args.seed,
            points=args.points,
            fps=args.fps,
            width_px=args.width,
            height_px=args.height,
            hfov_deg=args.hfov_deg,
            takeoff_timeout_s=args.takeoff_timeout,
            stop_timeout_s=args.stop_timeout,
        )
    )
    try:
        return demo.run()
    except DemoError as exc:
        print(f"darhp demo: {exc}", file=sys.stderr)
        return 1
