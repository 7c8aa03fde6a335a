"""``darhp warmup``: the command line of ``darhp.service.warmup`` (arguments -> its functions)."""

from __future__ import annotations

import argparse
import json
import logging

from ..service.warmup import warm_up

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", "-c", metavar="TOML", help="the service's config (its [planner] table is used)"
    )
    parser.add_argument("--json", action="store_true", help="print the report as JSON")


def main(args: argparse.Namespace) -> int:
    from ..service.config import ConfigError, load_config

    try:
        cfg = load_config(args.config)
    except (ConfigError, OSError) as e:
        log.error("config: %s", e)
        return 2
    report = warm_up(cfg.planner)
    if args.json:
        print(json.dumps(report.as_dict(), indent=2))
    else:
        print(report.summary())
    return 1 if report.cold else 0
