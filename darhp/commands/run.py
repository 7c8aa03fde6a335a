"""``darhp run``: the command line of ``darhp.service.run`` (arguments -> its functions)."""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import logging

from ..service.config import ConfigError, DarhpConfig, load_config
from ..service.run import EXIT_ERROR, serve

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", "-c", metavar="TOML", help="config file (deploy/darhp.toml documents every key)"
    )
    parser.add_argument(
        "--vehicle", metavar="URL", help="override vehicle.address (e.g. udpin://0.0.0.0:14540)"
    )
    parser.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="override service.mission_duration_s: stop after this long in OFFBOARD",
    )
    parser.add_argument(
        "--stop-action", choices=("hold", "land"), help="override safety.stop_action"
    )
    parser.add_argument(
        "--check-config", action="store_true", help="load and validate the config, print it, exit"
    )


def apply_overrides(cfg: DarhpConfig, args: argparse.Namespace) -> DarhpConfig:
    if getattr(args, "vehicle", None):
        cfg = dataclasses.replace(
            cfg, vehicle=dataclasses.replace(cfg.vehicle, address=args.vehicle)
        )
    if getattr(args, "duration", None) is not None:
        cfg = dataclasses.replace(
            cfg, service=dataclasses.replace(cfg.service, mission_duration_s=args.duration)
        )
    if getattr(args, "stop_action", None):
        cfg = dataclasses.replace(
            cfg, safety=dataclasses.replace(cfg.safety, stop_action=args.stop_action)
        )
    return cfg


def main(args: argparse.Namespace) -> int:
    try:
        cfg = apply_overrides(load_config(args.config), args)
    except (ConfigError, OSError) as e:
        log.error("config: %s", e)
        return 2
    from ..comms.session import check_session_files

    problems = check_session_files(cfg.comms)
    if problems:  # refuse now: systemd would otherwise restart a failing run in a loop
        for p in problems:
            log.error("config: %s", p)
        return 2
    if args.check_config:
        print(cfg)
        print(f"{args.config or 'defaults'}: config OK")
        return 0
    from ..comms.errors import CommsError

    try:
        return asyncio.run(serve(cfg))
    except CommsError as e:
        log.error("comms: %s", e)
        return EXIT_ERROR
