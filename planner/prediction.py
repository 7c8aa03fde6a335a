"""Constant-velocity actor prediction and the accumulated prediction error (paper Alg. 1).

Frames and units: ENU map frame, metres, seconds, radians.

Prediction
----------
``fit_constant_velocity`` fits p(t) = p_ref + v (t - t_ref) by least squares to the
observations of the last ``window_s`` seconds (at most ``max_observations``), where
t_ref is the newest observation's stamp. Irregular stamps need nothing special (the fit
uses the real stamps). After one fit, observations whose residual exceeds
``max(outlier_min_m, outlier_mad_factor * 1.4826 * median residual)`` are dropped and the
line is fitted again (at least two observations are always kept). Stamps are sorted;
of several observations with the same stamp only the last one received is kept; both are
counted in the fit's report. One observation gives zero velocity. When the newest
observation is older than ``stale_after_s`` at ``now_s`` the history is *stale*: the
velocity is set to zero (hold the last fitted position) rather than extrapolating an old
velocity for seconds, and ``MotionFit.stale`` says so.

Orientation: while the fitted horizontal speed is at least ``min_speed_m_s`` the predicted
yaw is the heading of the horizontal velocity (an actor walks forward); below that the
last observed orientation is kept.

Accumulated error
-----------------
``AccumulatedError`` is the paper's ``accumErr``: after a replan it holds the motion model
used for that plan; every later call of ``update(history)`` adds, for each observation
newer than any already counted (and newer than the newest observation the fit used),
``|| p_observed - p_predicted(stamp) ||`` in metres, where ``p_predicted`` is the fitted
constant-velocity model evaluated at the observation's own stamp. The total is a sum of
distances, in metres; it therefore grows with the observation rate (at 10 Hz an actor
whose velocity changed by dv m/s accumulates about 5 dv t^2 metres after t seconds, plus
about 10 * 1.6 sigma metres per second from isotropic position noise of sigma metres).
Observations that arrive late with a stamp older than the newest counted one are skipped.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import _stage_kernels as _sk
from .errors import InputError
from .geometry import Pose, StampedPose, yaw_to_quat

MAD_TO_SIGMA = 1.4826


@dataclass(frozen=True, slots=True)
class PredictionParams:
    """Constant-velocity prediction settings (``[planner.prediction]``).

    Attributes
    ----------
    window_s : fit over observations no older than this before the newest one, seconds.
    max_observations : at most this many newest observations enter the fit.
    min_speed_m_s : below this fitted horizontal speed the yaw is the last observed one.
    outlier_min_m : residuals up to this are never outliers, metres.
    outlier_mad_factor : residuals above this many robust sigmas (1.4826 MAD) are outliers.
    stale_after_s : newest observation older than this at ``now_s`` -> stale, zero velocity.
    max_speed_m_s : fitted speed is clipped to this (a noise spike must not fling the plan).
    fit_vertical : fit the vertical velocity too; False keeps z at the newest fitted value.
    """

    window_s: float = 1.0
    max_observations: int = 30
    min_speed_m_s: float = 0.2
    outlier_min_m: float = 0.3
    outlier_mad_factor: float = 4.0
    stale_after_s: float = 1.0
    max_speed_m_s: float = 5.0
    fit_vertical: bool = True

    def __post_init__(self) -> None:
        for name in (
            "window_s",
            "min_speed_m_s",
            "outlier_min_m",
            "outlier_mad_factor",
            "stale_after_s",
            "max_speed_m_s",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise InputError(f"prediction {name} must be finite and >= 0, got {v}")
        if self.max_observations < 1:
            raise InputError(
                f"prediction max_observations must be >= 1, got {self.max_observations}"
            )


@dataclass(frozen=True, slots=True)
class MotionFit:
    """A fitted constant-velocity actor model: p(t) = p_ref_enu_m + v_enu_m_s (t - t_ref_s).

    Attributes
    ----------
    t_ref_s : stamp of the newest observation used, seconds.
    p_ref_enu_m : (3,) fitted position at ``t_ref_s``, metres.
    v_enu_m_s : (3,) fitted velocity (zero if one observation or stale), m/s.
    q_wxyz : (4,) orientation of predicted poses (yaw of velocity, or last observed).
    n_used : observations in the final fit.
    n_outliers : observations dropped as outliers.
    n_duplicates : observations dropped because another had the same stamp.
    n_out_of_order : observations that arrived with a stamp older than their predecessor.
    stale : the newest observation was older than ``stale_after_s`` at ``now_s``.
    age_s : ``now_s - t_ref_s`` (0 if ``now_s`` was not given).
    """

    t_ref_s: float
    p_ref_enu_m: np.ndarray
    v_enu_m_s: np.ndarray
    q_wxyz: np.ndarray
    n_used: int
    n_outliers: int
    n_duplicates: int
    n_out_of_order: int
    stale: bool
    age_s: float

    def position_at(self, t_s: np.ndarray | float) -> np.ndarray:
        """Predicted actor position, (3,) for a scalar stamp or (M, 3) for stamps (M,)."""
        t = np.asarray(t_s, dtype=np.float64)
        dt = t - self.t_ref_s
        if t.ndim == 0:
            return self.p_ref_enu_m + self.v_enu_m_s * float(dt)
        return self.p_ref_enu_m[None, :] + dt.reshape(-1, 1) * self.v_enu_m_s[None, :]

    def poses_at(self, times_s: np.ndarray) -> list[Pose]:
        """Predicted actor poses (body -> ENU) at stamps (M,)."""
        t = np.asarray(times_s, dtype=np.float64).reshape(-1)
        if not np.isfinite(t).all():
            raise InputError("prediction times contain NaN or inf")
        p = self.position_at(t)
        # finite rows and the fit's unit quaternion: valid poses, built without re-checking
        return [Pose._trusted(p[i], self.q_wxyz) for i in range(p.shape[0])]


def _check_history(history: Sequence[StampedPose]) -> None:
    if isinstance(history, str | bytes) or not isinstance(history, Sequence):
        raise TypeError(f"history must be a sequence of StampedPose, got {type(history).__name__}")
    for i, obs in enumerate(history):
        if not isinstance(obs, StampedPose):
            raise TypeError(f"history[{i}] is {type(obs).__name__}; expected StampedPose")


def _clean(history: Sequence[StampedPose]) -> tuple[list[StampedPose], list[float], int, int]:
    """Sorted by stamp, one observation per stamp (the last received); their stamps; counts
    of (duplicates dropped, out-of-order arrivals)."""
    stamps = [float(o.stamp_s) for o in history]
    if all(map(operator.lt, stamps, stamps[1:])):  # the usual case: nothing to do
        return history if isinstance(history, list) else list(history), stamps, 0, 0
    out_of_order = sum(1 for a, b in zip(stamps[:-1], stamps[1:]) if b < a)
    by_stamp: dict[float, StampedPose] = {}
    for obs in history:
        by_stamp[float(obs.stamp_s)] = obs  # later arrival wins
    duplicates = len(history) - len(by_stamp)
    ordered_stamps = sorted(by_stamp)
    ordered = [by_stamp[s] for s in ordered_stamps]
    return ordered, ordered_stamps, duplicates, out_of_order


def fit_constant_velocity(
    history: Sequence[StampedPose], params: PredictionParams, now_s: float | None = None
) -> MotionFit:
    """Fit the constant-velocity model to the recent history.

    Parameters
    ----------
    history : observed actor poses (ENU), any order; duplicates and disorder are handled.
    params : prediction settings.
    now_s : current time on the observations' clock, for the staleness check (optional).

    Returns
    -------
    MotionFit

    Raises
    ------
    InputError : empty history or non-finite ``now_s``.
    TypeError : history is not a sequence of ``StampedPose``.
    """
    _check_history(history)
    return _fit(history, params, now_s)


def _fit(
    history: Sequence[StampedPose], params: PredictionParams, now_s: float | None
) -> MotionFit:
    """``fit_constant_velocity`` of a history whose types were checked already (the planner
    checks it once per step, in ``AccumulatedError.update``)."""
    obs = _observations(history, params, now_s)
    p_ref, v, n_out = _sk.fit_motion(*obs.kernel_args(params))
    return obs.motion_fit(params, p_ref, v, n_out)


class _Observations:
    """The window of a history a fit uses (``_observations``) and the fit's bookkeeping."""

    __slots__ = ("t", "p", "t_ref", "newest", "n_recent", "n_dup", "n_ooo", "age", "stale")

    def __init__(
        self,
        t: np.ndarray,
        p: np.ndarray,
        t_ref: float,
        n_recent: int,
        newest: StampedPose,
        n_dup: int,
        n_ooo: int,
        age: float,
        stale: bool,
    ) -> None:
        self.t, self.p, self.newest = t, p, newest
        self.t_ref = t_ref
        self.n_recent = n_recent
        self.n_dup, self.n_ooo, self.age, self.stale = n_dup, n_ooo, age, stale

    def kernel_args(self, params: PredictionParams) -> tuple[Any, ...]:
        """``_sk.fit_motion``'s arguments: the line, outliers, refit, speed clip, staleness."""
        return (
            self.t,
            self.p,
            self.t_ref,
            float(params.outlier_min_m),
            float(params.outlier_mad_factor) * MAD_TO_SIGMA,
            bool(params.fit_vertical),
            float(params.max_speed_m_s),
            bool(self.stale),
        )

    def motion_fit(
        self,
        params: PredictionParams,
        p_ref: np.ndarray,
        v: np.ndarray,
        n_out: int,
        q: np.ndarray | None = None,
    ) -> MotionFit:
        """The fit of ``fit_motion``'s (p_ref, v, outliers); ``q`` the orientation when the
        caller's kernel worked it out already (``_sk.replan_start``), else worked out here."""
        if q is None:
            vx, vy = float(v[0]), float(v[1])
            hspeed = math.hypot(vx, vy)
            if hspeed >= params.min_speed_m_s and hspeed > 0.0:
                q = yaw_to_quat(math.atan2(vy, vx))
            else:
                q = self.newest.pose.q_wxyz.copy()
        return MotionFit(
            t_ref_s=self.t_ref,
            p_ref_enu_m=p_ref,
            v_enu_m_s=v,
            q_wxyz=q,
            n_used=self.n_recent - int(n_out),
            n_outliers=int(n_out),
            n_duplicates=self.n_dup,
            n_out_of_order=self.n_ooo,
            stale=self.stale,
            age_s=self.age,
        )


def _observations(
    history: Sequence[StampedPose], params: PredictionParams, now_s: float | None
) -> _Observations:
    """The sorted, de-duplicated observations of the last ``window_s`` (at most
    ``max_observations``) as the fit's arrays, and the staleness at ``now_s``."""
    if len(history) == 0:
        raise InputError("no actor observations; cannot predict")
    if now_s is not None and not math.isfinite(now_s):
        raise InputError(f"now_s {now_s} is not finite")
    ordered, stamps, n_dup, n_ooo = _clean(history)
    t_ref = stamps[-1]
    first = max(0, len(ordered) - params.max_observations)
    while stamps[first] < t_ref - params.window_s:  # sorted: the window is a suffix
        first += 1
    recent = ordered[first:] if first else ordered
    t = np.array(stamps[first:] if first else stamps, dtype=np.float64)
    p = np.array([o.pose.p_enu_m for o in recent], dtype=np.float64)
    age = 0.0 if now_s is None else float(now_s) - t_ref
    return _Observations(
        t, p, t_ref, len(recent), ordered[-1], n_dup, n_ooo, age, age > params.stale_after_s
    )


def predict_constant_velocity(
    history: Sequence[StampedPose],
    times: np.ndarray,
    params: PredictionParams,
    now_s: float | None = None,
) -> list[Pose]:
    """Predicted actor poses (body -> ENU) at ``times`` (N,) seconds.

    See ``fit_constant_velocity`` for the model; this is ``fit(...).poses_at(times)``.
    """
    tt = np.asarray(times, dtype=np.float64)
    if tt.ndim != 1 or not np.all(np.isfinite(tt)):
        raise InputError(
            f"prediction times have shape {tt.shape} or non-finite values; expected (N,)"
        )
    return fit_constant_velocity(history, params, now_s).poses_at(tt)


class AccumulatedError:
    """The paper's accumulated prediction error ``accumErr``, in metres (see module doc).

    ``reset(fit)`` at each replan; ``update(history)`` before each replan decision. The
    history may be the whole recent window every call: only observations with a stamp
    newer than the newest already counted (or used by the fit) are added, in stamp order,
    one per stamp. An observation that arrives late with an older stamp is never counted.
    """

    __slots__ = ("_fit", "_cursor_s", "total_m", "n_counted")

    def __init__(self) -> None:
        self._fit: MotionFit | None = None
        self._cursor_s = -math.inf
        self.total_m = 0.0
        self.n_counted = 0

    @property
    def active(self) -> bool:
        """True once ``reset`` gave a motion model to compare against."""
        return self._fit is not None

    def reset(self, fit: MotionFit) -> None:
        """Start accumulating against ``fit`` (the model of the new plan); total -> 0."""
        self._fit = fit
        self._cursor_s = fit.t_ref_s
        self.total_m = 0.0
        self.n_counted = 0

    def update(self, history: Sequence[StampedPose]) -> float:
        """Add the errors of observations newer than any counted; return the total (m)."""
        _check_history(history)
        if self._fit is None:
            return self.total_m
        new: dict[float, StampedPose] = {}
        for obs in history:
            s = float(obs.stamp_s)
            if s > self._cursor_s:
                new[s] = obs  # the last received of equal stamps wins
        if not new:
            return self.total_m
        fit = self._fit
        px, py, pz = fit.p_ref_enu_m.tolist()
        vx, vy, vz = fit.v_enu_m_s.tolist()
        t_ref = fit.t_ref_s
        for s in sorted(new):  # plain floats: a few observations, ~1 us each
            dt = s - t_ref
            x, y, z = new[s].pose.p_enu_m.tolist()
            dx, dy, dz = x - (px + vx * dt), y - (py + vy * dt), z - (pz + vz * dt)
            self.total_m += math.sqrt(dx * dx + dy * dy + dz * dz)
            self.n_counted += 1
            self._cursor_s = s
        return self.total_m
