"""Outputs over zenoh: the plan as nav_msgs/Path, the setpoint, and a JSON status.

Each publish call is rate-limited (``[comms.outputs] *_max_rate_hz``): calls within one
period of the previous accepted call are dropped and return False.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping
from typing import Any, Protocol

import numpy as np
import zenoh

from . import codec
from .config import CommsConfig
from .session import Closing, undeclare_all

log = logging.getLogger(__name__)


class _TrajectoryLike(Protocol):
    t_start: float
    t_end: float

    def position(self, t: Any) -> np.ndarray: ...


class _YawLike(Protocol):
    def yaw(self, t: Any) -> Any: ...


class PlanLike(Protocol):
    """What ``publish_plan`` reads (planner.rhp.Plan satisfies it)."""

    t0_s: float
    trajectory: Any
    yaw: Any
    viewpoints_enu_m: np.ndarray
    times_s: np.ndarray


class _RateLimiter:
    def __init__(self, max_rate_hz: float, clock: Callable[[], float]) -> None:
        self._period_s = 1.0 / max_rate_hz if max_rate_hz > 0 else 0.0
        self._clock = clock
        self._last: float | None = None

    def allow(self, *, force: bool = False) -> bool:
        now = self._clock()
        if not force and self._last is not None and now - self._last < self._period_s:
            return False
        self._last = now
        return True


class OutputPublisher(Closing):
    """Publishes plan, viewpoints, setpoint and status on the output keys.

    Parameters
    ----------
    session : zenoh.Session
    cfg : CommsConfig
    clock : seconds source for rate limiting (default ``time.monotonic``).
    """

    def __init__(
        self,
        session: zenoh.Session,
        cfg: CommsConfig,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._cfg = cfg
        cdr = zenoh.Encoding.APPLICATION_CDR
        drop = zenoh.CongestionControl.DROP
        self._pubs = {
            name: session.declare_publisher(cfg.key(name), encoding=cdr, congestion_control=drop)
            for name in ("plan_path", "plan_viewpoints", "plan_setpoint", "status")
        }
        out = cfg.outputs
        self._limits = {
            "plan_path": _RateLimiter(out.path_max_rate_hz, clock),
            "plan_setpoint": _RateLimiter(out.setpoint_max_rate_hz, clock),
            "status": _RateLimiter(out.status_max_rate_hz, clock),
        }
        self.published = {name: 0 for name in self._pubs}

    def _put(self, name: str, payload: bytes) -> None:
        self._pubs[name].put(payload)
        self.published[name] += 1

    def publish_path(
        self,
        stamp_s: float,
        times_s: np.ndarray,
        p_enu_m: np.ndarray,
        yaw_rad: np.ndarray | None = None,
        viewpoints_enu_m: np.ndarray | None = None,
        viewpoint_times_s: np.ndarray | None = None,
    ) -> bool:
        """Publish a sampled trajectory (``plan/path``) and optionally its viewpoints
        (``plan/viewpoints``), both nav_msgs/Path in the map frame.

        Parameters
        ----------
        stamp_s : when the plan was made (header stamp), s.
        times_s : (M,) sample times, s.
        p_enu_m : (M, 3) sampled positions, ENU metres.
        yaw_rad : (M,) sampled ENU headings, or None.
        viewpoints_enu_m : (N, 3) chosen viewpoints, or None.
        viewpoint_times_s : (N,) their times (default: all ``stamp_s``).
        """
        if not self._limits["plan_path"].allow():
            return False
        frame = self._cfg.frames.map_frame_id
        self._put("plan_path", codec.encode_path(stamp_s, times_s, p_enu_m, yaw_rad, frame))
        if viewpoints_enu_m is not None:
            vp = np.asarray(viewpoints_enu_m, dtype=np.float64).reshape(-1, 3)
            vt = (
                np.full(vp.shape[0], stamp_s)
                if viewpoint_times_s is None
                else np.asarray(viewpoint_times_s)
            )
            self._put("plan_viewpoints", codec.encode_path(stamp_s, vt, vp, None, frame))
        return True

    def publish_plan(self, plan: PlanLike, n_samples: int | None = None) -> bool:
        """Sample ``plan.trajectory`` / ``plan.yaw`` at ``n_samples`` times and publish it
        with its viewpoints (``plan.viewpoints_enu_m`` at ``plan.times_s[1:]``)."""
        n = n_samples or self._cfg.outputs.path_samples
        traj = plan.trajectory
        t = np.linspace(float(traj.t_start), float(traj.t_end), max(n, 2))
        pos = np.asarray(traj.position(t), dtype=np.float64)
        yaw = np.asarray(plan.yaw.yaw(t), dtype=np.float64)
        vp = np.asarray(plan.viewpoints_enu_m, dtype=np.float64).reshape(-1, 3)
        times = np.asarray(plan.times_s, dtype=np.float64).reshape(-1)
        vt = times[1 : 1 + vp.shape[0]] if times.shape[0] == vp.shape[0] + 1 else None
        return self.publish_path(float(plan.t0_s), t, pos, yaw, vp, vt)

    def publish_setpoint(self, setpoint: codec.SetpointLike, stamp_s: float) -> bool:
        """Publish the current setpoint as nav_msgs/Odometry (map frame, ENU velocity)."""
        if not self._limits["plan_setpoint"].allow():
            return False
        self._put(
            "plan_setpoint", codec.encode_setpoint(setpoint, stamp_s, self._cfg.frames.map_frame_id)
        )
        return True

    def publish_status(self, status: Mapping[str, Any], *, force: bool = False) -> bool:
        """Publish a status dict as JSON in a std_msgs/String. ``force`` bypasses the rate
        limit (state transitions must never be dropped) and restarts its period."""
        if not self._limits["status"].allow(force=force):
            return False
        self._put("status", codec.encode_status(status))
        return True

    def close(self) -> None:
        undeclare_all(self._pubs.values())
