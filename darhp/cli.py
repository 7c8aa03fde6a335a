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
    (("run",), "darhp.service.run", "fly the DA-RHP offboard service against PX4 (MAVSDK)"),
    (("demo",), "darhp.sim.demo", "simulated vehicle + world + service in one command, with a report"),
    (("evaluate",), "darhp.sim.evaluate", "plain RHP vs DA-RHP footage, trackers and IOU (paper table)"),
    (("evaluate", "train-detector"), "darhp.sim.detector", "train (or load) the actor detector and measure it on held-out images"),
    (("record",), "darhp.comms.record", "record the zenoh input keys to a rosbag2 (MCAP) bag"),
    (("replay",), "darhp.comms.replay", "replay a rosbag2 bag onto zenoh at the recorded timing"),
    (("replay-plan",), "darhp.comms.plan_replay", "run the planner offline over a recorded bag and write the plans"),
    (("sim", "vehicle"), "darhp.sim.vehicle_main", "PX4-compatible simulated quadrotor over MAVLink/UDP"),
    (("sim", "world"), "darhp.sim.world_main", "publish the simulated actor and clouds over zenoh"),
    (("bench", "replan"), "darhp.bench_replan", "time a full DA-RHP replan (JSON)"),
    (("bench", "dag"), "darhp.bench_dag", "layered DAG search vs networkx / scipy (JSON)"),
    (("bench", "comms"), "darhp.comms.bench", "decode/validate and zenoh latency (JSON)"),
    (("bench", "service"), "darhp.service.bench", "setpoint jitter while replanning (JSON)"),
]


def _find_command(argv: list[str]) -> tuple[tuple[str, ...], str] | None:
    """The (path, module) whose command words lead the positional arguments (the longest
    such path: ``evaluate train-detector`` before ``evaluate``)."""
    words = [a for a in argv if not a.startswith("-")][:2]
    for path, module, _ in sorted(COMMANDS, key=lambda c: -len(c[0])):
        if tuple(words[: len(path)]) == path:
            return path, module
    return None


def _build_parser(selected: tuple[str, ...] | None) -> tuple[argparse.ArgumentParser, argparse.ArgumentParser | None]:
    parser = argparse.ArgumentParser(prog="darhp", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv debug)")
    parser.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    top = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    parsers: dict[tuple[str, ...], argparse.ArgumentParser] = {}
    groups: dict[str, Any] = {}
    chosen = None
    # one-word commands first: a word can be a command and a group (``evaluate`` and
    # ``evaluate train-detector``); its subcommands are then optional
    for path, module, help_text in sorted(COMMANDS, key=lambda c: len(c[0])):
        sub = top
        if len(path) == 2:
            if path[0] not in groups:
                own = parsers.get(path[:1])
                gp = own if own is not None else top.add_parser(path[0], help=f"{path[0]} subcommands")
                groups[path[0]] = gp.add_subparsers(
                    dest="subcommand", metavar="SUBCOMMAND", required=own is None
                )
            sub = groups[path[0]]
        p = sub.add_parser(path[-1], help=help_text, description=help_text)
        p.set_defaults(_module=module)
        parsers[path] = p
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
