r"""Flight states of the service and the transitions allowed between them.

The state machine is bookkeeping, not a scheduler: the flight supervisor
(``service.run``) decides when to move, and ``FlightStateMachine.transition`` checks the
move is allowed, logs it and tells listeners (the status publisher, sd_notify).

Life of a flight::

    STARTING -> CONNECTING -> WAITING_HEALTH -> ARMING -> TAKING_OFF -> ENTERING_OFFBOARD
                                            \-> (already airborne) ----/
    ENTERING_OFFBOARD -> CHASING <-> TARGET_LOST / NO_PLAN
    any airborne state -> LINK_LOST -> ENTERING_OFFBOARD (resume, no re-arm)
    any offboard state -> PILOT_OVERRIDE (passive) -> ENTERING_OFFBOARD (on request)
    any state -> STOPPING -> HOLDING | LANDING -> STOPPED ;  any state -> FAILED
"""

from __future__ import annotations

import enum
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

from .errors import TransitionError

log = logging.getLogger(__name__)


class FlightState(enum.Enum):
    """The service's flight states (see the module docstring for the life of a flight)."""

    STARTING = "starting"
    CONNECTING = "connecting"
    WAITING_HEALTH = "waiting_health"
    ARMING = "arming"
    TAKING_OFF = "taking_off"
    ENTERING_OFFBOARD = "entering_offboard"
    CHASING = "chasing"
    TARGET_LOST = "target_lost"  # no observation for T_lost: hold at a safe distance
    NO_PLAN = "no_plan"  # planner failed and the last trajectory ran out: hold
    LINK_LOST = "link_lost"
    PILOT_OVERRIDE = "pilot_override"
    STOPPING = "stopping"
    HOLDING = "holding"
    LANDING = "landing"
    STOPPED = "stopped"
    FAILED = "failed"


S = FlightState
OFFBOARD_STATES = frozenset({S.CHASING, S.TARGET_LOST, S.NO_PLAN})
"""States in which the service commands the vehicle in OFFBOARD mode."""
AIRBORNE_STATES = frozenset({S.TAKING_OFF, S.ENTERING_OFFBOARD, *OFFBOARD_STATES})
FINAL_STATES = frozenset({S.STOPPED, S.FAILED})

_ALLOWED: dict[FlightState, frozenset[FlightState]] = {
    S.STARTING: frozenset({S.CONNECTING}),
    S.CONNECTING: frozenset({S.WAITING_HEALTH}),
    S.WAITING_HEALTH: frozenset({S.ARMING, S.ENTERING_OFFBOARD}),
    S.ARMING: frozenset({S.TAKING_OFF}),
    S.TAKING_OFF: frozenset({S.ENTERING_OFFBOARD, S.LINK_LOST, S.PILOT_OVERRIDE}),
    S.ENTERING_OFFBOARD: frozenset({*OFFBOARD_STATES, S.LINK_LOST, S.PILOT_OVERRIDE}),
    S.CHASING: frozenset({S.TARGET_LOST, S.NO_PLAN, S.LINK_LOST, S.PILOT_OVERRIDE}),
    S.TARGET_LOST: frozenset({S.CHASING, S.NO_PLAN, S.LINK_LOST, S.PILOT_OVERRIDE}),
    S.NO_PLAN: frozenset({S.CHASING, S.TARGET_LOST, S.LINK_LOST, S.PILOT_OVERRIDE}),
    S.LINK_LOST: frozenset({S.ENTERING_OFFBOARD, S.PILOT_OVERRIDE, S.WAITING_HEALTH}),
    S.PILOT_OVERRIDE: frozenset({S.ENTERING_OFFBOARD, S.LINK_LOST}),
    S.STOPPING: frozenset({S.HOLDING, S.LANDING, S.STOPPED}),
    S.HOLDING: frozenset({S.STOPPED}),
    S.LANDING: frozenset({S.STOPPED}),
    S.STOPPED: frozenset(),
    S.FAILED: frozenset(),
}
# A stop request or a fatal error may come at any time before the end.
for _s in FlightState:
    if _s not in FINAL_STATES and _s is not S.STOPPING:
        _ALLOWED[_s] = _ALLOWED[_s] | {S.STOPPING, S.FAILED}
_ALLOWED[S.STOPPING] = _ALLOWED[S.STOPPING] | {S.FAILED}


def allowed(src: FlightState, dst: FlightState) -> bool:
    """True if the machine may move from ``src`` to ``dst``."""
    return dst in _ALLOWED[src]


@dataclass(frozen=True, slots=True)
class Transition:
    """One state change: from, to, why and when (monotonic seconds)."""

    src: FlightState
    dst: FlightState
    reason: str
    stamp_s: float  # monotonic seconds


Listener = Callable[[Transition], None]


class FlightStateMachine:
    """The current flight state, with checked, logged transitions.

    Parameters
    ----------
    clock : monotonic clock in seconds (injected for tests).
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._state = S.STARTING
        self._since_s = clock()
        self.history: list[Transition] = []
        self._listeners: list[Listener] = []

    @property
    def state(self) -> FlightState:
        return self._state

    @property
    def since_s(self) -> float:
        """Monotonic time the current state was entered."""
        return self._since_s

    def add_listener(self, listener: Listener) -> None:
        self._listeners.append(listener)

    def transition(self, dst: FlightState, reason: str) -> Transition | None:
        """Move to ``dst``; a move to the current state is a no-op (returns None).

        Raises
        ------
        TransitionError
            If the move is not allowed.
        """
        if dst is self._state:
            return None
        if not allowed(self._state, dst):
            raise TransitionError(
                f"flight state {self._state.value} -> {dst.value} is not allowed ({reason})"
            )
        tr = Transition(self._state, dst, reason, self._clock())
        self._state = dst
        self._since_s = tr.stamp_s
        self.history.append(tr)
        log.info("state %s -> %s: %s", tr.src.value, tr.dst.value, reason)
        for listener in self._listeners:
            listener(tr)
        return tr

    def try_transition(self, dst: FlightState, reason: str) -> bool:
        """Like ``transition`` but returns False instead of raising when not allowed."""
        if dst is not self._state and not allowed(self._state, dst):
            return False
        self.transition(dst, reason)
        return True
