"""Options shared by several commands: the footage camera, the Detector's model and where tasks run."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_footage_arguments(parser: argparse.ArgumentParser) -> None:
    """The footage options shared by ``darhp demo`` and ``darhp evaluate``."""
    parser.add_argument("--fps", type=float, default=10.0, help="footage frame rate")
    parser.add_argument("--width", type=int, default=320, help="footage width, px")
    parser.add_argument("--height", type=int, default=240, help="footage height, px")
    parser.add_argument(
        "--hfov-deg", type=float, default=120.0, help="footage horizontal FOV, degrees"
    )


def add_camera_attitude_argument(parser: argparse.ArgumentParser) -> None:
    """``--camera-attitude body|level`` (``darhp evaluate`` and ``darhp evaluate metric``)."""
    parser.add_argument(
        "--camera-attitude",
        choices=("body", "level"),
        default="body",
        help="camera tilts with the body (fixed mount) or stays level (gimbal)",
    )


def add_detector_model_argument(parser: argparse.ArgumentParser) -> None:
    """``--detector-model FILE`` (``darhp evaluate`` and ``darhp evaluate metric``)."""
    parser.add_argument(
        "--detector-model",
        type=Path,
        default=None,
        help="the Detector's model file (default: the cached model of the paper's recipe, "
        "trained first if missing; see 'darhp evaluate train-detector')",
    )


def add_parallel_arguments(parser: argparse.ArgumentParser) -> None:
    """``--workers`` and ``--scheduler`` (shared by the evaluation commands)."""
    from ..sim.eval.parallel import available_cores

    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help=f"worker processes (default: every core, {available_cores()} here; 1 = in process)",
    )
    parser.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDR",
        help="run the tasks on a Dask distributed cluster, e.g. tcp://host:8786 "
        "(pip install 'darhp[cluster]')",
    )
