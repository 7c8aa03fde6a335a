"""``darhp train detector``: the command line of ``darhp.sim.eval.detector`` (arguments -> its functions)."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from ..sim.eval.detector import (
    TEST_SEEDS,
    DetectorError,
    TrainingSpec,
    evaluate_detector,
    footage_images,
    load_or_train,
)
from .options import add_parallel_arguments


def add_arguments(parser: Any) -> None:
    """``darhp evaluate train-detector``."""
    d = TrainingSpec()
    parser.add_argument(
        "--images",
        type=int,
        default=d.images,
        help=f"training images (default {d.images}, as the paper)",
    )
    parser.add_argument(
        "--calibration-images",
        type=int,
        default=d.calibration_images,
        help="images of other training scenes that calibrate the confidence",
    )
    parser.add_argument(
        "--test-images",
        type=int,
        default=200,
        help="held-out images the accuracy is measured on (0 skips)",
    )
    parser.add_argument("--seed", type=int, default=0, help="viewpoint sampling seed")
    parser.add_argument("--width", type=int, default=d.width_px, help="footage width, px")
    parser.add_argument("--height", type=int, default=d.height_px, help="footage height, px")
    parser.add_argument("--hfov-deg", type=float, default=d.hfov_deg, help="footage FOV, degrees")
    parser.add_argument(
        "--retrain", action="store_true", help="train even if a cached model exists"
    )
    add_parallel_arguments(parser)
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON summary here")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def main(args: Any) -> int:
    import sys

    from ..sim.eval.parallel import ParallelError, TaskRunner

    if args.images < 1 or args.calibration_images < 1 or args.test_images < 0:
        print(
            "darhp evaluate train-detector: --images and --calibration-images must be >= 1",
            file=sys.stderr,
        )
        return 2
    spec = TrainingSpec(
        images=int(args.images),
        calibration_images=int(args.calibration_images),
        width_px=int(args.width),
        height_px=int(args.height),
        hfov_deg=float(args.hfov_deg),
        seed=int(args.seed),
    )

    def say(msg: str) -> None:
        print(f"[train-detector] {msg}", file=sys.stderr, flush=True)

    try:
        with TaskRunner(args.workers, args.scheduler) as runner:

            def map_fn(fn: Callable[[Any], Any], items: Sequence[Any]) -> list[Any]:
                return list(runner.map(fn, items))

            t0 = time.perf_counter()
            model, path, trained = load_or_train(
                spec, retrain=args.retrain, map_fn=map_fn, progress=say
            )
            wall = time.perf_counter() - t0
            say(f"{'trained' if trained else 'loaded'} {path} in {wall:.0f} s")
            summary: dict[str, Any] = {
                "model_path": str(path),
                "trained_now": trained,
                "wall_s": wall,
                "params": asdict(model.params),
                "training": model.info,
                "runner": runner.describe(),
            }
            if args.test_images > 0:
                say(
                    f"measuring on {args.test_images} held-out images (scenes {TEST_SEEDS[0]}-"
                    f"{TEST_SEEDS[-1]})"
                )
                test = footage_images(
                    args.test_images,
                    TEST_SEEDS,
                    kinds=spec.kinds,
                    sampling_seed=spec.seed + 1,
                    width_px=spec.width_px,
                    height_px=spec.height_px,
                    hfov_deg=spec.hfov_deg,
                    views=spec.views,
                    map_fn=map_fn,
                )
                summary["held_out"] = evaluate_detector(model, test, map_fn=map_fn)
                summary["held_out"]["scene_seeds"] = [TEST_SEEDS[0], TEST_SEEDS[-1]]
    except (ParallelError, DetectorError) as exc:
        print(f"darhp evaluate train-detector: {exc}", file=sys.stderr)
        return 1
    text = json.dumps(summary, indent=2, default=float)
    if args.out is not None:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    if args.json:
        print(text)
    else:
        h = summary.get("held_out")
        if h:
            print(
                f"held-out: precision {h['precision']:.3f} recall {h['recall']:.3f} at IOU "
                f"{h['iou_threshold']} and confidence >= {h['confidence']}, AP "
                f"{h['average_precision']:.3f}, mean best IOU {h['mean_best_iou']:.3f} "
                f"({h['actors']} actors in {h['images']} images)"
            )
        print(f"model: {path}")
    return 0
