"""Link fault injection for the MAVLink server, and the text control protocol.

Link faults act on whole UDP datagrams, per direction (``rx`` = towards the vehicle,
``tx`` = from the vehicle): drop with a probability, delay by a fixed time, or kill the link
(both directions silent) for some seconds. Vehicle faults (deny OFFBOARD, reject arming, no GPS
fix, pilot mode change) live on :class:`~sim.vehicle.px4.SimVehicle`; the server exposes both.

Control protocol (``darhp sim vehicle --control-port N``): one UDP datagram per command, ASCII,
sent to 127.0.0.1:N; the reply datagram starts with ``ok`` or ``error``::

    drop rx|tx|both PROB        delay rx|tx|both SECONDS      kill SECONDS
    deny-offboard N|all|off     reject-arm N|all|off          gps on|off
    mode NAME (pilot switch, e.g. POSCTL)                     param NAME VALUE
    clear                       status
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np

from .errors import VehicleConfigError

DIRECTIONS = ("rx", "tx")


@dataclass(slots=True)
class DirectionFaults:
    """Faults of one direction: drop probability in [0, 1] and a fixed delay (s)."""

    drop_probability: float = 0.0
    delay_s: float = 0.0


class LinkFaults:
    """Thread-safe link fault state. Times are monotonic wall-clock seconds.

    Parameters
    ----------
    seed : int
        Seed of the drop decisions (so a test's drops are reproducible).
    """

    def __init__(self, seed: int = 0) -> None:
        self._lock = threading.Lock()
        self._rng = np.random.default_rng(seed)
        self._dir = {d: DirectionFaults() for d in DIRECTIONS}
        self._down_until = -math.inf
        self.dropped = {d: 0 for d in DIRECTIONS}
        self.delayed = {d: 0 for d in DIRECTIONS}

    @staticmethod
    def _directions(direction: str) -> tuple[str, ...]:
        if direction == "both":
            return DIRECTIONS
        if direction not in DIRECTIONS:
            raise VehicleConfigError(f"direction must be rx, tx or both, got {direction!r}")
        return (direction,)

    def set_drop(self, direction: str, probability: float) -> None:
        """Drop datagrams of ``direction`` ('rx', 'tx', 'both') with ``probability``."""
        if not 0.0 <= probability <= 1.0:
            raise VehicleConfigError(f"drop probability must be in [0, 1], got {probability}")
        with self._lock:
            for d in self._directions(direction):
                self._dir[d].drop_probability = float(probability)

    def set_delay(self, direction: str, delay_s: float) -> None:
        """Delay datagrams of ``direction`` by ``delay_s`` seconds (0 = none)."""
        if not (math.isfinite(delay_s) and delay_s >= 0.0):
            raise VehicleConfigError(f"delay must be >= 0 s, got {delay_s}")
        with self._lock:
            for d in self._directions(direction):
                self._dir[d].delay_s = float(delay_s)

    def kill_link(self, duration_s: float, now_s: float) -> None:
        """Both directions silent from ``now_s`` for ``duration_s`` seconds."""
        with self._lock:
            self._down_until = now_s + float(duration_s)

    def link_down(self, now_s: float) -> bool:
        with self._lock:
            return now_s < self._down_until

    def clear(self) -> None:
        with self._lock:
            self._dir = {d: DirectionFaults() for d in DIRECTIONS}
            self._down_until = -math.inf

    def decide(self, direction: str, now_s: float) -> float | None:
        """When a datagram of ``direction`` arriving at ``now_s`` should pass: the release time
        (``now_s`` if undelayed), or None if it is lost."""
        with self._lock:
            if now_s < self._down_until:
                self.dropped[direction] += 1
                return None
            f = self._dir[direction]
            if f.drop_probability > 0.0 and self._rng.random() < f.drop_probability:
                self.dropped[direction] += 1
                return None
            if f.delay_s > 0.0:
                self.delayed[direction] += 1
                return now_s + f.delay_s
            return now_s

    def describe(self) -> dict:
        with self._lock:
            return {
                d: {"drop_probability": f.drop_probability, "delay_s": f.delay_s}
                for d, f in self._dir.items()
            } | {
                "link_down_until_s": self._down_until,
                "dropped": dict(self.dropped),
                "delayed": dict(self.delayed),
            }


def parse_count(word: str) -> int:
    """'all' -> -1, 'off' -> 0, else a non-negative integer."""
    w = word.lower()
    if w == "all":
        return -1
    if w == "off":
        return 0
    n = int(w)
    if n < 0:
        raise VehicleConfigError(f"count must be >= 0, 'all' or 'off', got {word!r}")
    return n
