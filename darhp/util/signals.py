"""Stop-on-signal for the long-running subcommands (record, replay, sim vehicle, sim world)."""

from __future__ import annotations

import logging
import signal
import threading

log = logging.getLogger(__name__)


def stop_event_on_signals(action: str = "stopping") -> threading.Event:
    """An event set by SIGINT or SIGTERM (handlers installed on the main thread), so a
    subcommand's loop can end cleanly; each signal is logged with ``action``."""
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        log.info("signal %d: %s", signum, action)
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    return stop
