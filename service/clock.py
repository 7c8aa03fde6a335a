"""Relating the inputs' clock (observation stamps) to this computer's monotonic clock.

Actor observations carry stamps from their producer's clock (ROS header time over zenoh,
simulation time in the simulator). The planner and its plans use that clock. The
service's loops run on ``time.monotonic()``. ``InputClock`` estimates the offset
``stamp - receipt`` from observations; the largest offset over a recent window is the one
with the least transport latency, so ``now()`` is "the latest stamp we could have seen".
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable


class InputClock:
    """Maps monotonic time to the inputs' clock.

    Parameters
    ----------
    window : number of recent (stamp, receipt) pairs the offset is the max of.
    mono : the monotonic clock (injected for tests).
    restart_count : this many consecutive observations older than the newest one mean the
        source restarted (e.g. a simulator with stamps from zero): the estimate starts over.
    """

    def __init__(
        self, window: int = 50, mono: Callable[[], float] = time.monotonic, restart_count: int = 20
    ) -> None:
        self._mono = mono
        self._restart_count = restart_count
        self._old_in_a_row = 0
        self._offsets: deque[float] = deque(maxlen=window)
        self._offset_s: float | None = None
        self._last_stamp_s: float | None = None
        self._lock = threading.Lock()

    @property
    def synced(self) -> bool:
        """True once at least one observation has been seen."""
        return self._offset_s is not None

    def observe(self, stamp_s: float, received_mono_s: float) -> None:
        """Record an observation stamped ``stamp_s`` that arrived at monotonic ``received_mono_s``."""
        with self._lock:
            if self._last_stamp_s is not None and stamp_s <= self._last_stamp_s:
                if stamp_s == self._last_stamp_s:
                    return  # the same observation seen again
                self._old_in_a_row += 1
                if self._old_in_a_row < self._restart_count:
                    return  # out of order
                # this many older stamps in a row: the source restarted with another origin
                self._offsets.clear()
            self._old_in_a_row = 0
            self._last_stamp_s = stamp_s
            self._offsets.append(stamp_s - received_mono_s)
            self._offset_s = max(self._offsets)

    def to_input(self, mono_s: float) -> float:
        """Input-clock time of monotonic time ``mono_s`` (identity before the first observation)."""
        off = self._offset_s
        return mono_s + (0.0 if off is None else off)

    def to_mono(self, input_s: float) -> float:
        off = self._offset_s
        return input_s - (0.0 if off is None else off)

    def now(self) -> float:
        """Current time in the inputs' clock."""
        return self.to_input(self._mono())
