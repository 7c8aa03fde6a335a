"""A rate-limited logger for lines that outside input can trigger.

Anything a remote publisher can cause (a rejected message, a history reset, a failing
decode) must never flood the log: each *topic* (a short key such as ``"target/pose:cdr"``)
is written at most once per ``interval_s``; the lines held back in between are counted
and reported with the next line of the same topic. Counting is separate: callers keep
their own counters for every event, this only decides what reaches the log.

>>> rl = RateLimitedLog(logging.getLogger(__name__), interval_s=5.0)
>>> rl.warning("pose:cdr", "rejected %s input: %s", key, err)   # doctest: +SKIP
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

__all__ = ["RateLimitedLog"]


class RateLimitedLog:
    """Per-topic rate limit in front of a ``logging.Logger``.

    Parameters
    ----------
    logger : where the lines go.
    interval_s : at most one line per topic per this many seconds (> 0).
    clock : monotonic seconds (injectable for tests).
    max_topics : topics remembered at once; beyond it the oldest is forgotten (so a stream
        of distinct topics cannot grow memory without bound).

    Thread-safe: zenoh callbacks, worker threads and the asyncio loop may share one.
    """

    def __init__(
        self,
        logger: logging.Logger,
        interval_s: float = 5.0,
        *,
        clock: Callable[[], float] = time.monotonic,
        max_topics: int = 256,
    ) -> None:
        if not interval_s > 0:
            raise ValueError(f"interval_s must be > 0, got {interval_s}")
        self.logger = logger
        self.interval_s = float(interval_s)
        self._clock = clock
        self._max_topics = int(max_topics)
        self._lock = threading.Lock()
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}
        self.written = 0  # lines that reached the logger
        self.suppressed = 0  # lines held back (all topics, ever)

    def log(self, level: int, topic: str, msg: str, *args: object, exc_info: bool = False) -> bool:
        """Write ``msg % args`` at ``level`` unless ``topic`` was written within the interval;
        True if it was written. A written line ends with the number held back since."""
        now = self._clock()
        with self._lock:
            last = self._last.get(topic)
            if last is not None and now - last < self.interval_s:
                self._held[topic] = self._held.get(topic, 0) + 1
                self.suppressed += 1
                return False
            held = self._held.pop(topic, 0)
            self._last.pop(topic, None)
            self._last[topic] = now  # re-inserted: the dict stays ordered by last write
            while len(self._last) > self._max_topics:
                old = next(iter(self._last))
                del self._last[old]
                self._held.pop(old, None)
            self.written += 1
        if held:
            msg = (
                f"{msg} ({held} more like this in the last {now - last:.0f} s)"
                if last is not None
                else msg
            )
        self.logger.log(level, msg, *args, exc_info=exc_info)
        return True

    def warning(self, topic: str, msg: str, *args: object) -> bool:
        return self.log(logging.WARNING, topic, msg, *args)

    def info(self, topic: str, msg: str, *args: object) -> bool:
        return self.log(logging.INFO, topic, msg, *args)

    def error(self, topic: str, msg: str, *args: object) -> bool:
        return self.log(logging.ERROR, topic, msg, *args)

    def exception(self, topic: str, msg: str, *args: object) -> bool:
        """``logger.exception`` (ERROR with the traceback), rate-limited."""
        return self.log(logging.ERROR, topic, msg, *args, exc_info=True)
