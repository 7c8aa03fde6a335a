"""Flight-state transitions: the allowed paths, refusals, listeners and history."""

from __future__ import annotations

import pytest

from darhp.service.errors import TransitionError
from darhp.service.state_machine import FINAL_STATES, FlightState, FlightStateMachine, allowed

S = FlightState


def _machine() -> tuple[FlightStateMachine, list[float]]:
    t = [0.0]

    def clock() -> float:
        t[0] += 1.0
        return t[0]

    return FlightStateMachine(clock=clock), t


def test_nominal_flight_path() -> None:
    sm, _ = _machine()
    seen = []
    sm.add_listener(lambda tr: seen.append((tr.src, tr.dst)))
    path = [
        S.CONNECTING,
        S.WAITING_HEALTH,
        S.ARMING,
        S.TAKING_OFF,
        S.ENTERING_OFFBOARD,
        S.CHASING,
        S.TARGET_LOST,
        S.CHASING,
        S.NO_PLAN,
        S.CHASING,
        S.STOPPING,
        S.HOLDING,
        S.STOPPED,
    ]
    for dst in path:
        sm.transition(dst, "test")
    assert sm.state is S.STOPPED
    assert [d for _, d in seen] == path
    assert [tr.dst for tr in sm.history] == path
    assert sm.since_s == sm.history[-1].stamp_s


def test_restart_while_airborne_skips_arming() -> None:
    sm, _ = _machine()
    for dst in (S.CONNECTING, S.WAITING_HEALTH, S.ENTERING_OFFBOARD, S.CHASING):
        sm.transition(dst, "airborne restart")
    assert sm.state is S.CHASING


def test_link_loss_and_pilot_override_paths() -> None:
    sm, _ = _machine()
    for dst in (
        S.CONNECTING,
        S.WAITING_HEALTH,
        S.ARMING,
        S.TAKING_OFF,
        S.ENTERING_OFFBOARD,
        S.CHASING,
        S.LINK_LOST,
        S.ENTERING_OFFBOARD,
        S.CHASING,
        S.PILOT_OVERRIDE,
        S.ENTERING_OFFBOARD,
        S.TARGET_LOST,
        S.PILOT_OVERRIDE,
        S.STOPPING,
        S.STOPPED,
    ):
        sm.transition(dst, "test")
    assert sm.state is S.STOPPED


@pytest.mark.parametrize(
    ("src_path", "dst"),
    [
        ((), S.CHASING),  # STARTING -> CHASING
        ((S.CONNECTING, S.WAITING_HEALTH), S.CHASING),  # must enter offboard first
        ((S.CONNECTING, S.WAITING_HEALTH, S.ARMING), S.CHASING),
        (
            (S.CONNECTING, S.WAITING_HEALTH, S.ENTERING_OFFBOARD, S.PILOT_OVERRIDE),
            S.CHASING,
        ),  # no fighting the pilot
        ((S.CONNECTING, S.STOPPING, S.STOPPED), S.CONNECTING),  # final
    ],
)
def test_refused_transitions(src_path: tuple[FlightState, ...], dst: FlightState) -> None:
    sm, _ = _machine()
    for s in src_path:
        sm.transition(s, "setup")
    before = sm.state
    with pytest.raises(TransitionError, match=f"{before.value} -> {dst.value} is not allowed"):
        sm.transition(dst, "bad")
    assert sm.state is before
    assert not sm.try_transition(dst, "bad")


def test_self_transition_is_a_noop() -> None:
    sm, _ = _machine()
    sm.transition(S.CONNECTING, "x")
    assert sm.transition(S.CONNECTING, "again") is None
    assert len(sm.history) == 1


def test_every_live_state_can_stop_or_fail() -> None:
    for s in FlightState:
        if s in FINAL_STATES:
            assert not any(allowed(s, d) for d in FlightState)
        else:
            assert allowed(s, S.FAILED)
            assert s is S.STOPPING or allowed(s, S.STOPPING)
