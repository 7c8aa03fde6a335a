"""The setpoint streamer: samples the current command at a fixed rate and sends it to PX4.

The command is a reference swapped atomically by the supervisor: a ``PlanCommand`` (the
planner thread's latest ``Plan``) or a ``HoldCommand`` (a fixed point, yawing towards a
look-at point). Each tick, on deadlines ``next_t += period``:

1. sample the command at now (inputs' clock) -> ENU position, velocity, acceleration, yaw;
2. clip the position to the geofence (and drop the feed-forward when clipped);
3. clamp the velocity to ``max_speed_m_s`` and the acceleration to ``max_accel_m_s2``;
4. limit the jump from the previous position setpoint to ``max_speed_m_s * dt``;
5. convert to PX4 local NED through ``MapFrame`` and send (degrees only inside VehicleLink).

The stream never waits for the planner: the planner thread only replaces a reference.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from ..planner.frames import MapFrame
from .aio import wait_event
from .config import OffboardConfig, SafetyConfig
from .failsafe import yaw_towards
from .geofence import Geofence, clamp_norm, limit_step
from .vehicle_link import NedSetpoint

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class EnuSetpoint:
    """A setpoint in the ENU map frame (metres, m/s, m/s^2, rad CCW from east)."""

    p_enu_m: np.ndarray
    v_enu_m_s: np.ndarray
    a_enu_m_s2: np.ndarray
    yaw_rad: float
    yaw_rate_rad_s: float = 0.0


class Command(Protocol):
    """What the streamer flies: a plan or a hold, sampled at input-clock times."""

    def sample(self, t_input_s: float) -> EnuSetpoint: ...


class PlanCommand:
    """Fly a planner ``Plan``: ``plan.sample(t)`` gives p, v, a, yaw in the ENU map frame."""

    def __init__(self, plan: Any) -> None:
        self.plan = plan

    def sample(self, t_input_s: float) -> EnuSetpoint:
        s = self.plan.sample(t_input_s)
        return EnuSetpoint(
            np.asarray(s.p_enu_m, dtype=np.float64),
            np.asarray(s.v_enu_m_s, dtype=np.float64),
            np.asarray(s.a_enu_m_s2, dtype=np.float64),
            float(s.yaw_rad),
            float(s.yaw_rate_rad_s),
        )

    def __repr__(self) -> str:
        return f"PlanCommand(t0_s={getattr(self.plan, 't0_s', '?')})"


class HoldCommand:
    """Hold ``p_enu_m`` (3,) with zero feed-forward, facing ``look_at_enu_m`` if given.

    ``look_at`` may be a callable returning the point (or None), so the yaw follows a
    point that moves (e.g. the actor while it is still observed).
    """

    def __init__(
        self,
        p_enu_m: np.ndarray,
        yaw_rad: float,
        look_at_enu_m: np.ndarray | Callable[[], np.ndarray | None] | None = None,
    ) -> None:
        self.p_enu_m = np.asarray(p_enu_m, dtype=np.float64).reshape(3).copy()
        self.yaw_rad = float(yaw_rad)
        self._look_at = look_at_enu_m

    def sample(self, t_input_s: float) -> EnuSetpoint:
        target = self._look_at() if callable(self._look_at) else self._look_at
        yaw = yaw_towards(self.p_enu_m, target, self.yaw_rad)
        self.yaw_rad = yaw
        z = np.zeros(3)
        return EnuSetpoint(self.p_enu_m, z, z, yaw)

    def __repr__(self) -> str:
        return f"HoldCommand(p_enu_m={np.round(self.p_enu_m, 2).tolist()})"


@dataclass
class StreamStats:
    """Counters of the stream; intervals are the wall time between consecutive sends."""

    sent: int = 0
    send_failures: int = 0
    overruns: int = 0  # ticks skipped because the loop fell more than a period behind
    geofence_clips: int = 0
    speed_clamps: int = 0
    accel_clamps: int = 0
    jump_limits: int = 0
    sample_errors: int = 0
    first_sent_mono_s: float | None = None
    last_sent_perf_s: float | None = None

    def __post_init__(self) -> None:
        self.intervals_s: deque[float] = deque(maxlen=20_000)

    def interval_summary(self) -> dict[str, float]:
        if not self.intervals_s:
            return {}
        a = np.fromiter(self.intervals_s, dtype=np.float64)
        return {
            "n": float(a.size),
            "mean_ms": float(a.mean() * 1e3),
            "p50_ms": float(np.percentile(a, 50) * 1e3),
            "p99_ms": float(np.percentile(a, 99) * 1e3),
            "max_ms": float(a.max() * 1e3),
            "rate_hz": float(1.0 / a.mean()),
        }


class SafetyFilter:
    """Steps 2-4 above: geofence, max speed/acceleration, jump limit. ENU throughout."""

    def __init__(self, safety: SafetyConfig, fence: Geofence | None, stats: StreamStats) -> None:
        self.safety = safety
        self.fence = fence
        self.stats = stats
        self.prev_p_enu_m: np.ndarray | None = None

    def reset(self, p_enu_m: np.ndarray | None) -> None:
        """Restart the jump limiter from ``p_enu_m`` (e.g. the vehicle's position)."""
        self.prev_p_enu_m = (
            None if p_enu_m is None else np.asarray(p_enu_m, dtype=np.float64).copy()
        )

    def apply(self, sp: EnuSetpoint, dt_s: float) -> EnuSetpoint:
        """Filter one setpoint; ``dt_s`` is the time since the previous one.

        Feed-forward stays consistent with the commanded motion: clipped at the fence ->
        no feed-forward; velocity clamped -> no acceleration feed-forward; position slewing
        (jump limited) -> velocity = the slew, no acceleration.
        """
        p, v, a = sp.p_enu_m, sp.v_enu_m_s, sp.a_enu_m_s2
        if self.fence is not None:
            p, clipped = self.fence.clip(p)
            if clipped:
                self.stats.geofence_clips += 1
                v, a = np.zeros(3), np.zeros(3)
        v, c = clamp_norm(v, self.safety.max_speed_m_s)
        if c:
            self.stats.speed_clamps += 1
            a = np.zeros(3)
        a, c = clamp_norm(a, self.safety.max_accel_m_s2)
        self.stats.accel_clamps += c
        prev = self.prev_p_enu_m
        p, c = limit_step(prev, p, self.safety.max_speed_m_s * dt_s)
        if c and prev is not None:
            self.stats.jump_limits += 1
            v, a = (p - prev) / dt_s, np.zeros(3)
        self.prev_p_enu_m = p
        return EnuSetpoint(p, v, a, sp.yaw_rad, sp.yaw_rate_rad_s)


class SetpointStreamer:
    """Streams the current command to the vehicle while ``active`` is set.

    Parameters
    ----------
    link : VehicleLink (only ``send_setpoint`` is used).
    frame : MapFrame, map ENU -> PX4 local NED.
    offboard : OffboardConfig (rate).
    safety : SafetyConfig (limits).
    input_now : callable giving now in the inputs' clock (plans are timed in it).
    """

    def __init__(
        self,
        link: Any,
        frame: MapFrame,
        offboard: OffboardConfig,
        safety: SafetyConfig,
        input_now: Callable[[], float],
        *,
        on_sent: Callable[[EnuSetpoint, float], None] | None = None,
    ) -> None:
        self.link = link
        self.frame = frame
        self.cfg = offboard
        self.stats = StreamStats()
        self.filter = SafetyFilter(safety, None, self.stats)
        self.input_now = input_now
        self.on_sent = on_sent
        self._last_sample_input_s = 0.0
        self.command: Command | None = None
        self.active = asyncio.Event()
        self.last_setpoint_enu: EnuSetpoint | None = None
        self.heartbeat_mono_s = -math.inf  # last loop iteration, for the watchdog

    def set_fence(self, fence: Geofence) -> None:
        self.filter.fence = fence

    def set_command(self, command: Command) -> None:
        """Swap what is flown (atomic: the next tick samples the new command)."""
        if repr(command) != repr(self.command):
            log.debug("setpoint command: %r", command)
        self.command = command

    def start(self, command: Command, p_vehicle_enu_m: np.ndarray | None) -> None:
        """Begin streaming ``command``; the jump limiter starts from the vehicle position."""
        self.set_command(command)
        if not self.active.is_set():
            self.filter.reset(p_vehicle_enu_m)
            self.active.set()

    def stop(self) -> None:
        """Stop sending (MAVSDK may keep re-sending its last setpoint until offboard stops)."""
        self.active.clear()

    def tick(self, dt_s: float) -> NedSetpoint | None:
        """Compute this tick's NED setpoint (None if there is no command or sampling failed)."""
        cmd = self.command
        if cmd is None:
            return None
        try:
            t_in = self.input_now()
            raw = cmd.sample(t_in)
        except (ValueError, ArithmeticError) as e:
            self.stats.sample_errors += 1
            log.warning("could not sample %r: %s", cmd, e)
            return None
        if not (
            np.all(np.isfinite(raw.p_enu_m))
            and np.all(np.isfinite(raw.v_enu_m_s))
            and np.all(np.isfinite(raw.a_enu_m_s2))
            and math.isfinite(raw.yaw_rad)
        ):
            self.stats.sample_errors += 1
            log.warning("%r gave a non-finite setpoint; not sent", cmd)
            return None
        sp = self.filter.apply(raw, dt_s)
        self.last_setpoint_enu = sp
        self._last_sample_input_s = t_in
        f = self.frame
        return NedSetpoint(
            f.point_to_ned(sp.p_enu_m),
            f.vector_to_ned(sp.v_enu_m_s),
            f.vector_to_ned(sp.a_enu_m_s2),
            f.yaw_to_ned(sp.yaw_rad),
        )

    async def run(self) -> None:
        """The stream loop; runs until cancelled."""
        loop = asyncio.get_running_loop()
        period = self.cfg.period_s
        next_t = loop.time()
        last_send: float | None = None
        while True:
            if not self.active.is_set():
                self.heartbeat_mono_s = time.monotonic()
                if not await wait_event(self.active, 0.5):
                    continue
                next_t = loop.time()
                last_send = None
            now = loop.time()
            dt = period if last_send is None else max(period, now - last_send)
            sp = self.tick(dt)
            if sp is not None and self.active.is_set():
                t_send = time.perf_counter()
                ok = self.link.send_setpoint(sp)
                if ok:
                    st = self.stats
                    if st.last_sent_perf_s is not None and last_send is not None:
                        st.intervals_s.append(t_send - st.last_sent_perf_s)
                    st.sent += 1
                    st.last_sent_perf_s = t_send
                    if st.first_sent_mono_s is None:
                        st.first_sent_mono_s = time.monotonic()
                    if self.on_sent is not None and self.last_setpoint_enu is not None:
                        self.on_sent(self.last_setpoint_enu, self._last_sample_input_s)
                else:
                    self.stats.send_failures += 1
                last_send = now
            self.heartbeat_mono_s = time.monotonic()
            next_t += period
            delay = next_t - loop.time()
            if delay < -period:
                self.stats.overruns += 1
                next_t = loop.time()
                delay = 0.0
            await asyncio.sleep(max(0.0, delay))
