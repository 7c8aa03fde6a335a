"""The setpoint pipeline: sampling, geofence, limits, ENU -> NED, and the stream loop.

The vehicle link is a recording stand-in here (the closed-loop tests use real MAVSDK).
"""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from darhp.planner.frames import MapFrame
from darhp.service.config import OffboardConfig, SafetyConfig
from darhp.service.geofence import Geofence
from darhp.service.setpoints import EnuSetpoint, HoldCommand, SetpointStreamer


class _Line:
    """A straight-line 'plan' at constant velocity v from p0, in ENU."""

    def __init__(self, p0: np.ndarray, v: np.ndarray, yaw: float = 0.0) -> None:
        self.p0, self.v, self.yaw = p0, v, yaw

    def sample(self, t: float) -> EnuSetpoint:
        return EnuSetpoint(self.p0 + self.v * t, self.v.copy(), np.zeros(3), self.yaw)


class _Link:
    def __init__(self, n: int) -> None:
        self.sent: list = []
        self.done = asyncio.Event()
        self.n = n

    def send_setpoint(self, sp) -> bool:
        self.sent.append(sp)
        if len(self.sent) >= self.n:
            self.done.set()
        return True


def _streamer(link, t, frame=None, safety=None) -> SetpointStreamer:
    s = SetpointStreamer(
        link, frame or MapFrame(), OffboardConfig(), safety or SafetyConfig(), lambda: t[0]
    )
    s.set_fence(Geofence(np.zeros(3), 20.0, 1.0, 10.0))
    return s


def test_tick_converts_enu_to_ned_through_the_map_frame() -> None:
    t = [0.0]
    frame = MapFrame(offset_enu_m=np.array([1.0, 2.0, 0.0]), yaw_rad=math.pi / 2)
    s = _streamer(None, t, frame=frame)
    s.set_command(_Line(np.array([3.0, 0.0, 5.0]), np.array([1.0, 0.0, 0.0]), yaw=0.0))
    sp = s.tick(0.02)
    # map (3, 0, 5) rotated +90 deg -> local ENU (0, 3, 5) + (1, 2, 0) = (1, 5, 5) -> NED (5, 1, -5)
    np.testing.assert_allclose(sp.p_ned_m, [5.0, 1.0, -5.0], atol=1e-12)
    # velocity east in the map -> north in local ENU -> NED (1, 0, 0)
    np.testing.assert_allclose(sp.v_ned_m_s, [1.0, 0.0, 0.0], atol=1e-12)
    # map yaw 0 (east) -> local ENU yaw 90 deg (north) -> NED yaw 0
    assert sp.yaw_ned_rad == pytest.approx(0.0, abs=1e-12)


def test_geofence_clips_and_drops_feed_forward() -> None:
    t = [0.0]
    s = _streamer(None, t)
    s.set_command(_Line(np.array([0.0, 0.0, 30.0]), np.array([2.0, 0.0, 0.0])))
    sp = s.tick(0.02)
    assert sp.p_ned_m[2] == pytest.approx(-10.0)  # max altitude 10 m
    np.testing.assert_array_equal(sp.v_ned_m_s, np.zeros(3))
    assert s.stats.geofence_clips == 1


def test_speed_clamp_and_jump_limit() -> None:
    t = [0.0]
    safety = SafetyConfig(max_speed_m_s=3.0)
    s = _streamer(None, t, safety=safety)
    s.filter.reset(np.array([0.0, 0.0, 5.0]))
    s.set_command(_Line(np.array([10.0, 0.0, 5.0]), np.array([0.0, 12.0, 0.0])))
    sp = s.tick(0.02)
    # the position may move at most 3 m/s * 0.02 s from the previous setpoint (the vehicle)
    assert sp.p_ned_m[1] == pytest.approx(0.06)  # east = ENU x
    assert s.stats.speed_clamps == 1 and s.stats.jump_limits == 1
    # slewing: the velocity feed-forward is the slew itself (3 m/s east), no acceleration
    np.testing.assert_allclose(sp.v_ned_m_s, [0.0, 3.0, 0.0], atol=1e-9)
    np.testing.assert_array_equal(sp.a_ned_m_s2, np.zeros(3))


def test_velocity_clamp_drops_the_acceleration_feed_forward() -> None:
    t = [0.0]
    s = _streamer(None, t, safety=SafetyConfig(max_speed_m_s=3.0))

    class _Accel(_Line):
        def sample(self, t):
            sp = super().sample(t)
            return EnuSetpoint(sp.p_enu_m, sp.v_enu_m_s, np.array([0.0, 2.0, 0.0]), 0.0)

    s.set_command(_Accel(np.array([0.0, 0.0, 5.0]), np.array([0.0, 4.0, 0.0])))
    sp = s.tick(0.02)
    assert np.linalg.norm(sp.v_ned_m_s) == pytest.approx(3.0)
    np.testing.assert_array_equal(sp.a_ned_m_s2, np.zeros(3))
    s.set_command(_Accel(np.array([0.0, 0.0, 5.0]), np.array([0.0, 1.0, 0.0])))
    sp = s.tick(0.02)
    np.testing.assert_allclose(sp.a_ned_m_s2, [2.0, 0.0, 0.0])  # north acceleration passes


def test_hold_command_faces_the_look_at_point() -> None:
    t = [0.0]
    s = _streamer(None, t)
    s.set_command(HoldCommand(np.array([0.0, 0.0, 4.0]), 0.0, np.array([0.0, -5.0, 0.0])))
    sp = s.tick(0.02)
    # ENU heading -90 deg (south) = NED heading 180 deg
    assert abs(abs(sp.yaw_ned_rad) - math.pi) < 1e-9
    np.testing.assert_allclose(sp.p_ned_m, [0.0, 0.0, -4.0])


def test_non_finite_samples_are_not_sent() -> None:
    t = [0.0]
    s = _streamer(None, t)
    s.set_command(_Line(np.array([np.nan, 0.0, 5.0]), np.zeros(3)))
    assert s.tick(0.02) is None
    assert s.stats.sample_errors == 1


def test_stream_loop_sends_until_stopped() -> None:
    async def go() -> tuple[_Link, SetpointStreamer]:
        t = [0.0]
        link = _Link(25)
        s = _streamer(link, t)
        task = asyncio.create_task(s.run())
        s.start(HoldCommand(np.array([1.0, 1.0, 3.0]), 0.0), np.array([1.0, 1.0, 3.0]))
        await asyncio.wait_for(link.done.wait(), 10.0)
        s.stop()
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        return link, s

    link, s = asyncio.run(go())
    assert len(link.sent) >= 25
    assert s.stats.sent == len(link.sent)
    assert len(s.stats.intervals_s) == s.stats.sent - 1
    for sp in link.sent:
        np.testing.assert_allclose(sp.p_ned_m, [1.0, 1.0, -3.0])
