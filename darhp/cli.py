"""``darhp`` command-line dispatcher.

Every subcommand lives in its own module exposing ``add_arguments(parser)`` and
``main(args) -> int``; the module is imported only when that subcommand runs, so the
product (``run``) never loads the simulator, and ``--help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from typing import Any

# (command path, module, one-line help)
COMMANDS: list[tuple[tuple[str, ...], str, str]] = [
    (("run",), "darhp.commands.run", "fly the DA-RHP offboard service against PX4 (MAVSDK)"),
    (
        ("warmup",),
        "darhp.commands.warmup",
        "compile or load every planner kernel into the numba cache (before flying)",
    ),
    (
        ("demo",),
        "darhp.commands.demo",
        "simulated vehicle + world + service in one command, with a report",
    ),
    (
        ("evaluate", "metric"),
        "darhp.commands.evaluate_metric",
        "detectability score variants vs tracker success on short clips",
    ),
    (
        ("evaluate", "train-detector"),
        "darhp.commands.train_detector",
        "train (or load) the actor detector and measure it on held-out images",
    ),
    (
        ("evaluate",),
        "darhp.commands.evaluate",
        "plain RHP vs DA-RHP footage, trackers and IOU (paper table)",
    ),
    (("record",), "darhp.commands.record", "record the zenoh input keys to a rosbag2 (MCAP) bag"),
    (
        ("replay",),
        "darhp.commands.replay",
        "replay a rosbag2 bag onto zenoh at the recorded timing",
    ),
    (
        ("replay-plan",),
        "darhp.commands.replay_plan",
        "run the planner offline over a recorded bag and write the plans",
    ),
    (
        ("sim", "vehicle"),
        "darhp.commands.sim_vehicle",
        "PX4-compatible simulated quadrotor over MAVLink/UDP",
    ),
    (
        ("sim", "world"),
        "darhp.commands.sim_world",
        "publish the simulated actor and clouds over zenoh",
    ),
    (("bench", "replan"), "darhp.bench.replan", "time a full DA-RHP replan (JSON)"),
    (("bench", "ab"), "darhp.bench.ab", "two checkouts' replans paired on one core (JSON)"),
    (("bench", "dag"), "darhp.bench.dag", "layered DAG search vs networkx / scipy (JSON)"),
    (("bench", "comms"), "darhp.bench.comms", "decode/validate and zenoh latency (JSON)"),
    (
        ("bench", "inputs"),
        "darhp.bench.inputs",
        "2M-point actor clouds at 5 Hz beside 20 Hz poses: pose age, RSS, map preparation (JSON)",
    ),
    (("bench", "service"), "darhp.bench.service", "setpoint jitter while replanning (JSON)"),
    (
        ("bench", "warmup"),
        "darhp.bench.warmup",
        "planner warm-up from an empty and a filled numba cache (JSON)",
    ),
    (
        ("bench", "qp"),
        "darhp.bench.qp",
        "the planner's spline QPs: ProxSuite vs OSQP, PIQP, DAQP, quadprog, Clarabel (JSON)",
    ),
    (
        ("bench", "footage"),
        "darhp.bench.footage",
        "the evaluation's footage camera: ray cast and splatted frames (JSON)",
    ),
    (("bench", "page"), "darhp.bench.page", "write docs/benchmarks.md from the saved bench JSON"),
]


def _find_command(argv: list[str]) -> tuple[tuple[str, ...], str] | None:
    """The (path, module) whose command words lead the positional arguments."""
    words = [a for a in argv if not a.startswith("-")][:2]
    for path, module, _ in COMMANDS:
        if tuple(words[: len(path)]) == path:
            return path, module
    return None


def _build_parser(
    selected: tuple[str, ...] | None,
) -> tuple[argparse.ArgumentParser, argparse.ArgumentParser | None]:
    parser = argparse.ArgumentParser(prog="darhp", description=__doc__.splitlines()[0])
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, help="more logging (-vv debug)"
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    top = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    groups: dict[str, Any] = {}
    chosen = None
    singles = {path[0] for path, _, _ in COMMANDS if len(path) == 1}
    for path, module, help_text in COMMANDS:
        sub = top
        # a word that is a command itself and leads a longer one ("evaluate", "evaluate
        # metric"): the longer one is a group only when it is the command being run
        if len(path) == 2 and path[0] in singles and selected != path:
            continue
        if (
            len(path) == 1
            and selected is not None
            and len(selected) == 2
            and selected[0] == path[0]
        ):
            continue
        if len(path) == 2:
            if path[0] not in groups:
                gp = top.add_parser(path[0], help=f"{path[0]} subcommands")
                groups[path[0]] = gp.add_subparsers(
                    dest="subcommand", metavar="SUBCOMMAND", required=True
                )
            sub = groups[path[0]]
        p = sub.add_parser(path[-1], help=help_text, description=help_text)
        p.set_defaults(_module=module)
        if path == selected:
            chosen = p
    return parser, chosen


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    found = _find_command(argv)
    parser, chosen = _build_parser(found[0] if found else None)
    module = None
    if found is not None and chosen is not None:
        module = importlib.import_module(found[1])
        module.add_arguments(chosen)
    args = parser.parse_args(argv)
    if module is None:  # unreachable: argparse exits on an unknown command
        parser.print_help()
        return 2
    level = logging.WARNING if args.quiet else (logging.INFO if args.verbose < 2 else logging.DEBUG)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname).1s %(name)s: %(message)s")
    return int(module.main(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
