"""``darhp record``: the command line of ``darhp.comms.record`` (arguments -> its functions)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from ..comms.config import load_comms_config, with_namespace
from ..comms.errors import BagError, SessionError
from ..comms.record import record_bag
from ..comms.session import open_session
from ..util.signals import stop_event_on_signals

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", type=Path, help="bag directory to create (must not exist)")
    parser.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    parser.add_argument("--config", type=Path, default=None, help="darhp TOML ([comms] table)")
    parser.add_argument("--namespace", default=None, help="key prefix (overrides the config)")
    parser.add_argument("--outputs", action="store_true", help="also record plan/setpoint/status")
    parser.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")


def main(args: argparse.Namespace) -> int:
    cfg = with_namespace(load_comms_config(args.config), args.namespace)
    if args.out.exists():
        log.error("%s exists already; not overwriting", args.out)
        return 1
    stop = stop_event_on_signals("closing the bag")
    try:
        with open_session(cfg) as session:
            stats = record_bag(
                session,
                cfg,
                args.out,
                duration_s=args.duration,
                stop=stop,
                include_outputs=args.outputs,
                storage=args.storage,
                on_ready=lambda: print(f"recording into {args.out}", flush=True),
            )
    except (BagError, SessionError) as exc:
        log.error("%s", exc)
        return 1
    total = sum(stats.messages.values())
    print(
        f"wrote {total} messages ({stats.bytes / 1e6:.1f} MB, {stats.duration_s:.1f} s) to {args.out}: {stats.messages}"
    )
    return 0
