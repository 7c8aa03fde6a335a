"""``darhp replay``: the command line of ``darhp.comms.replay`` (arguments -> its functions)."""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence
from pathlib import Path

from ..comms.bagcheck import check_bag
from ..comms.config import load_comms_config, with_namespace
from ..comms.errors import BagError, SessionError
from ..comms.replay import replay_bag
from ..comms.session import open_session
from ..util.signals import stop_event_on_signals

log = logging.getLogger(__name__)


def parse_remaps(items: Sequence[str]) -> dict[str, str]:
    """``["/a:=x/y", ...]`` -> ``{"/a": "x/y"}``; raises ValueError on a malformed item."""
    out: dict[str, str] = {}
    for item in items:
        topic, sep, key = item.partition(":=")
        if not sep or not topic or not key.strip("/"):
            raise ValueError(f"bad remap {item!r}; expected /topic:=key")
        out[topic] = key.strip("/")
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", type=Path, help="rosbag2 directory (MCAP or sqlite3)")
    parser.add_argument(
        "--rate", type=float, default=1.0, help="time scale; 0 = as fast as possible"
    )
    parser.add_argument(
        "--start", type=float, default=0.0, help="skip this many seconds from the bag start"
    )
    parser.add_argument("--loop", action="store_true", help="repeat until interrupted")
    parser.add_argument(
        "--remap",
        action="append",
        default=[],
        metavar="/TOPIC:=KEY",
        help="publish TOPIC on KEY (repeatable)",
    )
    parser.add_argument("--topics", nargs="+", default=None, help="only these topics")
    parser.add_argument("--restamp", action="store_true", help="shift header stamps to now")
    parser.add_argument("--config", type=Path, default=None, help="darhp TOML ([comms] table)")
    parser.add_argument("--namespace", default=None, help="key prefix (overrides the config)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--wait", type=float, default=5.0, help="wait up to N s for a subscriber before starting"
    )


def main(args: argparse.Namespace) -> int:
    try:
        remaps = parse_remaps(args.remap)
    except ValueError as exc:
        log.error("%s", exc)
        return 2
    cfg = with_namespace(load_comms_config(args.config), args.namespace)
    stop = stop_event_on_signals("stopping the replay")
    try:
        check_bag(args.bag)  # a damaged bag fails before any session opens
        with open_session(cfg) as session:
            stats = replay_bag(
                session,
                cfg,
                args.bag,
                rate=args.rate,
                start_s=args.start,
                loop=args.loop,
                remaps=remaps,
                topics=args.topics,
                do_restamp=args.restamp,
                stop=stop,
                progress=False if args.no_progress else None,
                wait_subscribers_s=args.wait,
            )
    except (BagError, SessionError, ValueError) as exc:
        log.error("%s", exc)
        return 1
    print(
        f"published {sum(stats.published.values())} messages in {stats.loops} pass(es): {stats.published}"
    )
    return 0
