"""Multicopter rigid-body dynamics and a PX4-like cascaded position controller, in NED.

Frames and units
----------------
- World: local NED (x north, y east, z down), metres, origin at the EKF origin (home at boot).
- Body: FRD (x forward, y right, z down). ``R_ned_body`` (3, 3) rotates body vectors into NED;
  ``q_wxyz`` is the same rotation as a unit quaternion.
- Thrust is normalised to [0, 1] of the airframe's maximum thrust and acts along -z_body.

The controller follows the structure of PX4's ``PositionControl`` (mc_pos_control): a P loop on
position whose output, plus the velocity feed-forward, is limited in speed; a PID loop on velocity
whose output, plus the acceleration feed-forward, becomes a thrust vector through the hover thrust;
a tilt limit; vertical-priority thrust saturation with a horizontal margin; anti-windup. The inner
attitude and thrust loops are modelled as first-order responses with rate limits. See sim/README.md
for the PX4 sources this imitates. The code is ours.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ...planner.geometry import rot_to_quat
from .errors import VehicleConfigError
from .params import ParamStore

GRAVITY_M_S2 = 9.80665
_E3 = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True, slots=True)
class AirframeParams:
    """Physical airframe (not PX4 parameters: the truth the controller does not know exactly).

    Attributes
    ----------
    mass_kg : float
        Vehicle mass.
    hover_thrust : float
        Normalised thrust that balances gravity; sets the maximum thrust
        ``mass_kg * g / hover_thrust``. PX4's MPC_THR_HOVER is the controller's guess of it.
    drag_linear_kg_s : float
        Linear aerodynamic drag coefficient on air-relative velocity, per axis.
    drag_quadratic_kg_m : float
        Quadratic drag coefficient on air-relative velocity.
    tilt_tau_s, yaw_tau_s : float
        Time constants of the (first-order) attitude response about tilt and yaw.
    thrust_tau_s : float
        Time constant of the motor/thrust response.
    ground_z_ned_m : float
        Height of flat ground in local NED (0 = EKF origin, i.e. home at boot).
    """

    mass_kg: float = 1.5
    hover_thrust: float = 0.5
    drag_linear_kg_s: float = 0.25
    drag_quadratic_kg_m: float = 0.02
    tilt_tau_s: float = 0.06
    yaw_tau_s: float = 0.15
    thrust_tau_s: float = 0.03
    ground_z_ned_m: float = 0.0

    def __post_init__(self) -> None:
        if not self.mass_kg > 0:
            raise VehicleConfigError(f"mass_kg must be > 0, got {self.mass_kg}")
        if not 0.05 < self.hover_thrust < 0.95:
            raise VehicleConfigError(
                f"hover_thrust must be in (0.05, 0.95), got {self.hover_thrust}"
            )
        for name in ("tilt_tau_s", "yaw_tau_s", "thrust_tau_s"):
            if not getattr(self, name) > 0:
                raise VehicleConfigError(f"{name} must be > 0")

    @property
    def max_thrust_n(self) -> float:
        return self.mass_kg * GRAVITY_M_S2 / self.hover_thrust


@dataclass(frozen=True, slots=True)
class WindParams:
    """Wind: a mean plus Ornstein-Uhlenbeck gusts (seeded), NED, m/s."""

    mean_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_std_m_s: float = 0.0
    gust_tau_s: float = 2.0
    seed: int = 0


class WindModel:
    """Seeded gusty wind. ``step(dt_s)`` advances it and returns the wind velocity (3,) NED m/s."""

    def __init__(self, params: WindParams) -> None:
        self.params = params
        self._rng = np.random.default_rng(params.seed)
        self._mean = np.asarray(params.mean_ned_m_s, dtype=np.float64)
        if self._mean.shape != (3,):
            raise VehicleConfigError("wind mean_ned_m_s must have 3 components")
        self._gust = np.zeros(3)

    @property
    def velocity_ned_m_s(self) -> np.ndarray:
        return self._mean + self._gust

    def step(self, dt_s: float) -> np.ndarray:
        p = self.params
        if p.gust_std_m_s > 0:
            # Exact discretisation of the OU process with stationary std gust_std_m_s.
            a = math.exp(-dt_s / p.gust_tau_s)
            self._gust = a * self._gust + p.gust_std_m_s * math.sqrt(
                1 - a * a
            ) * self._rng.standard_normal(3)
            self._gust[2] *= 0.3  # vertical gusts are weaker near the ground
        return self.velocity_ned_m_s


@dataclass(slots=True)
class ControlSetpoint:
    """What the position controller tracks; NaN in a component means "not controlled".

    Attributes
    ----------
    p_ned_m : (3,) position setpoint
    v_ned_m_s : (3,) velocity setpoint (feed-forward when the position is also set)
    a_ned_m_s2 : (3,) acceleration feed-forward
    yaw_rad : heading setpoint (NED, clockwise from north); NaN holds the current heading
    yaw_rate_rad_s : yaw rate feed-forward; NaN = 0
    """

    p_ned_m: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    v_ned_m_s: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    a_ned_m_s2: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    yaw_rad: float = math.nan
    yaw_rate_rad_s: float = math.nan

    def is_valid(self) -> bool:
        """PX4's rule: every axis has some setpoint, and x/y come in pairs (position, velocity, acceleration)."""
        have = (
            np.isfinite(self.p_ned_m) | np.isfinite(self.v_ned_m_s) | np.isfinite(self.a_ned_m_s2)
        )
        if not have.all():
            return False
        for arr in (self.p_ned_m, self.v_ned_m_s, self.a_ned_m_s2):
            if bool(np.isfinite(arr[0])) != bool(np.isfinite(arr[1])):
                return False
        return True


@dataclass(frozen=True, slots=True)
class VelocityLimits:
    """Speed limits applied to the velocity setpoint (m/s)."""

    xy_m_s: float
    up_m_s: float
    down_m_s: float


@dataclass(frozen=True, slots=True)
class ControlOutput:
    """Output of :meth:`PositionController.update`.

    thrust_ned : (3,) normalised thrust vector in NED (points up, so z < 0 in flight)
    v_sp_ned_m_s, a_sp_ned_m_s2 : (3,) the internal velocity and acceleration setpoints
    """

    thrust_ned: np.ndarray
    v_sp_ned_m_s: np.ndarray
    a_sp_ned_m_s2: np.ndarray


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of two (3,) vectors (np.cross is slow for single vectors)."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def _norm(a: np.ndarray) -> float:
    return math.sqrt(float(np.dot(a, a)))


def _nan_to_zero(a: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(a), a, 0.0)


def _add_if_finite(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Element-wise sum where NaN means absent: NaN only if both are NaN."""
    out = np.where(np.isfinite(a), a, 0.0) + np.where(np.isfinite(b), b, 0.0)
    return np.where(np.isfinite(a) | np.isfinite(b), out, np.nan)


def constrain_xy(primary: np.ndarray, extra: np.ndarray, limit: float) -> np.ndarray:
    """``primary + s * extra`` (2,) with the largest s in [0, 1] whose norm is <= ``limit``.

    When ``primary`` alone exceeds the limit it is scaled down to it. This keeps the
    position-correction part of the velocity setpoint and sacrifices the feed-forward.
    """
    total = primary + extra
    if float(np.dot(total, total)) <= limit * limit:
        return total
    n_p = float(np.linalg.norm(primary))
    if n_p >= limit:
        return primary * (limit / n_p)
    # |primary + s extra|^2 = limit^2, solve for s in (0, 1).
    a = float(np.dot(extra, extra))
    b = 2.0 * float(np.dot(primary, extra))
    c = n_p * n_p - limit * limit
    s = (-b + math.sqrt(max(b * b - 4 * a * c, 0.0))) / (2 * a)
    return primary + min(max(s, 0.0), 1.0) * extra


def limit_tilt(body_z: np.ndarray, max_tilt_rad: float) -> np.ndarray:
    """Rotate unit vector ``body_z`` (3,) towards +z (NED down) so its angle to it is <= max_tilt_rad."""
    cos_t = float(np.clip(body_z[2], -1.0, 1.0))
    angle = math.acos(cos_t)
    if angle <= max_tilt_rad:
        return body_z
    horiz = body_z[:2]
    n = float(np.linalg.norm(horiz))
    direction = horiz / n if n > 1e-9 else np.array([1.0, 0.0])
    return np.array(
        [
            direction[0] * math.sin(max_tilt_rad),
            direction[1] * math.sin(max_tilt_rad),
            math.cos(max_tilt_rad),
        ]
    )


class PositionController:
    """PX4-like cascaded position -> velocity -> acceleration/thrust controller.

    Gains and limits are read from a :class:`~sim.vehicle.params.ParamStore` at every update,
    so PARAM_SET takes effect immediately.
    """

    def __init__(self, params: ParamStore) -> None:
        self.params = params
        self._v_int = np.zeros(3)

    def reset(self) -> None:
        """Clear the velocity integrator (PX4 does so while landed)."""
        self._v_int = np.zeros(3)

    @property
    def velocity_integral(self) -> np.ndarray:
        return self._v_int.copy()

    def default_limits(self) -> VelocityLimits:
        P = self.params
        return VelocityLimits(P["MPC_XY_VEL_MAX"], P["MPC_Z_VEL_MAX_UP"], P["MPC_Z_VEL_MAX_DN"])

    def update(
        self,
        dt_s: float,
        p_ned_m: np.ndarray,
        v_ned_m_s: np.ndarray,
        a_ned_m_s2: np.ndarray,
        sp: ControlSetpoint,
        limits: VelocityLimits | None = None,
    ) -> ControlOutput:
        """One control step.

        Parameters
        ----------
        dt_s : float
            Step length.
        p_ned_m, v_ned_m_s, a_ned_m_s2 : (3,)
            Estimated state (here: truth).
        sp : ControlSetpoint
            Must be valid (:meth:`ControlSetpoint.is_valid`).
        limits : VelocityLimits, optional
            Defaults to MPC_XY_VEL_MAX / MPC_Z_VEL_MAX_UP / MPC_Z_VEL_MAX_DN.
        """
        P = self.params.snapshot()
        lim = limits or self.default_limits()
        kp_pos = np.array([P["MPC_XY_P"], P["MPC_XY_P"], P["MPC_Z_P"]])
        kp_vel = np.array([P["MPC_XY_VEL_P_ACC"], P["MPC_XY_VEL_P_ACC"], P["MPC_Z_VEL_P_ACC"]])
        ki_vel = np.array([P["MPC_XY_VEL_I_ACC"], P["MPC_XY_VEL_I_ACC"], P["MPC_Z_VEL_I_ACC"]])
        kd_vel = np.array([P["MPC_XY_VEL_D_ACC"], P["MPC_XY_VEL_D_ACC"], P["MPC_Z_VEL_D_ACC"]])
        hover = P["MPC_THR_HOVER"]
        thr_min, thr_max = P["MPC_THR_MIN"], P["MPC_THR_MAX"]
        tilt_max = math.radians(P["MPC_TILTMAX_AIR"])

        # Position loop: P on the error plus velocity feed-forward, speed-limited.
        v_from_pos = (sp.p_ned_m - p_ned_m) * kp_pos  # NaN where the position is not controlled
        v_sp = _add_if_finite(sp.v_ned_m_s, v_from_pos)
        v_pos0 = _nan_to_zero(v_from_pos)
        if np.isfinite(v_sp[0]):
            v_sp[:2] = constrain_xy(v_pos0[:2], v_sp[:2] - v_pos0[:2], lim.xy_m_s)
        if np.isfinite(v_sp[2]):
            v_sp[2] = min(max(v_sp[2], -lim.up_m_s), lim.down_m_s)

        # Velocity loop: PID (D on the measured acceleration) plus acceleration feed-forward.
        v_err = v_sp - v_ned_m_s
        a_from_vel = kp_vel * v_err + self._v_int - kd_vel * a_ned_m_s2
        a_sp = _add_if_finite(sp.a_ned_m_s2, a_from_vel)
        a_sp = _nan_to_zero(a_sp)

        # Acceleration -> thrust vector through the hover thrust, with the tilt limit.
        body_z = np.array([-a_sp[0], -a_sp[1], GRAVITY_M_S2])
        body_z /= _norm(body_z)
        body_z = limit_tilt(body_z, tilt_max)
        collective = (a_sp[2] * hover / GRAVITY_M_S2 - hover) / body_z[2]
        collective = min(collective, -thr_min)
        thr = body_z * collective

        # Vertical anti-windup: stop integrating into a saturated direction.
        v_err = _nan_to_zero(v_err)
        if (thr[2] >= -thr_min and v_err[2] >= 0.0) or (thr[2] <= -thr_max and v_err[2] <= 0.0):
            v_err[2] = 0.0

        # Saturation: vertical priority, keeping a horizontal margin.
        xy_norm = _norm(thr[:2])
        margin = min(xy_norm, P["MPC_THR_XY_MARG"])
        thr[2] = max(thr[2], -math.sqrt(max(thr_max * thr_max - margin * margin, 0.0)))
        xy_max = math.sqrt(max(thr_max * thr_max - thr[2] * thr[2], 0.0))
        if xy_norm > xy_max:
            thr[:2] *= xy_max / xy_norm

        # Horizontal tracking anti-windup: feed back the part of a_sp that saturation removed.
        a_xy_produced = thr[:2] * (GRAVITY_M_S2 / hover)
        a_xy = a_sp[:2]
        a_xy_limited = (
            a_xy_produced if np.dot(a_xy, a_xy) > np.dot(a_xy_produced, a_xy_produced) else a_xy
        )
        v_err[:2] -= (2.0 / kp_vel[0]) * (a_xy - a_xy_limited)
        # Axes without a velocity setpoint do not integrate.
        v_err = np.where(np.isfinite(v_sp), v_err, 0.0)
        self._v_int += v_err * ki_vel * dt_s
        self._v_int[2] = min(max(float(self._v_int[2]), -GRAVITY_M_S2), GRAVITY_M_S2)

        return ControlOutput(thrust_ned=thr, v_sp_ned_m_s=v_sp, a_sp_ned_m_s2=a_sp)


def attitude_from_thrust(thrust_ned: np.ndarray, yaw_rad: float) -> np.ndarray:
    """Body->NED rotation (3, 3) whose -z_body is along ``thrust_ned`` (3,) with heading ``yaw_rad``."""
    n = _norm(thrust_ned)
    z_b = -thrust_ned / n if n > 1e-9 else _E3.copy()
    x_c = np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0])
    y_b = _cross(z_b, x_c)
    ny = _norm(y_b)
    if ny < 1e-6:  # thrust horizontal along the heading: pick any consistent frame
        y_b = np.array([-math.sin(yaw_rad), math.cos(yaw_rad), 0.0])
    else:
        y_b /= ny
    x_b = _cross(y_b, z_b)
    return np.array([x_b, y_b, z_b]).T


def _so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) of a rotation matrix (3, 3)."""
    cos_a = (float(np.trace(R)) - 1.0) / 2.0
    cos_a = min(max(cos_a, -1.0), 1.0)
    angle = math.acos(cos_a)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-7:
        return 0.5 * w
    s = math.sin(angle)
    if s < 1e-6:  # ~180 degrees: axis from the symmetric part
        axis = np.sqrt(np.maximum((np.diag(R) + 1.0) / 2.0, 0.0))
        k = int(np.argmax(axis))
        signs = np.sign(R[k] + R[:, k])
        signs[k] = 1.0
        return angle * axis * signs
    return w * (angle / (2.0 * s))


def _so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a rotation vector (3,) (Rodrigues)."""
    angle = _norm(w)
    if angle < 1e-12:
        return np.eye(3)
    k = w / angle
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


def yaw_of(R_ned_body: np.ndarray) -> float:
    """NED heading (rad, clockwise from north) of the body x axis."""
    return math.atan2(R_ned_body[1, 0], R_ned_body[0, 0])


def tilt_of(R_ned_body: np.ndarray) -> float:
    """Angle (rad) between the body z axis and NED down."""
    return math.acos(min(max(float(R_ned_body[2, 2]), -1.0), 1.0))


class Multicopter:
    """Rigid-body state of the quadrotor and its integration (semi-implicit Euler).

    The attitude follows the commanded attitude through a first-order response on SO(3)
    (separate tilt and yaw time constants, body-rate limits); the normalised thrust follows
    the commanded thrust through a first-order lag. Forces: thrust, gravity, linear + quadratic
    drag on the air-relative velocity, ground contact (flat ground, no penetration, static
    friction when resting).
    """

    def __init__(
        self, airframe: AirframeParams, p_ned_m: np.ndarray | None = None, yaw_rad: float = 0.0
    ) -> None:
        self.airframe = airframe
        self.p_ned_m = (
            np.zeros(3) if p_ned_m is None else np.asarray(p_ned_m, dtype=np.float64).copy()
        )
        self.p_ned_m[2] = min(self.p_ned_m[2], airframe.ground_z_ned_m)
        self.v_ned_m_s = np.zeros(3)
        self.a_ned_m_s2 = np.zeros(3)
        self.R_ned_body = attitude_from_thrust(np.array([0.0, 0.0, -1.0]), yaw_rad)
        self.omega_body_rad_s = np.zeros(3)
        self.thrust = 0.0
        self._steps = 0
        self.on_ground = self.p_ned_m[2] >= airframe.ground_z_ned_m - 1e-6

    @property
    def q_wxyz(self) -> np.ndarray:
        return rot_to_quat(self.R_ned_body)

    @property
    def yaw_rad(self) -> float:
        return yaw_of(self.R_ned_body)

    def step(
        self,
        dt_s: float,
        R_sp: np.ndarray,
        thrust_sp: float,
        wind_ned_m_s: np.ndarray,
        max_tilt_rate_rad_s: float,
        max_yaw_rate_rad_s: float,
    ) -> None:
        """Advance by ``dt_s`` towards attitude ``R_sp`` (3, 3) and normalised ``thrust_sp``."""
        af = self.airframe
        # Attitude: first-order on the rotation error, expressed in the body frame.
        err = _so3_log(self.R_ned_body.T @ R_sp)
        omega = np.array([err[0] / af.tilt_tau_s, err[1] / af.tilt_tau_s, err[2] / af.yaw_tau_s])
        tilt_rate = math.hypot(omega[0], omega[1])
        if tilt_rate > max_tilt_rate_rad_s:
            omega[:2] *= max_tilt_rate_rad_s / tilt_rate
        omega[2] = min(max(omega[2], -max_yaw_rate_rad_s), max_yaw_rate_rad_s)
        self.omega_body_rad_s = omega
        R = self.R_ned_body @ _so3_exp(omega * dt_s)
        self._steps += 1
        if self._steps % 64 == 0:  # keep it orthonormal against round-off
            u, _, vt = np.linalg.svd(R)
            R = u @ vt
        self.R_ned_body = R

        # Thrust: first-order lag, clipped to [0, 1].
        alpha = 1.0 - math.exp(-dt_s / af.thrust_tau_s)
        self.thrust += (min(max(thrust_sp, 0.0), 1.0) - self.thrust) * alpha

        # Forces.
        v_air = self.v_ned_m_s - wind_ned_m_s
        f = self.R_ned_body[:, 2] * (-self.thrust * af.max_thrust_n)
        f = f + af.mass_kg * GRAVITY_M_S2 * _E3
        f = f - af.drag_linear_kg_s * v_air - af.drag_quadratic_kg_m * _norm(v_air) * v_air
        a = f / af.mass_kg

        v_new = self.v_ned_m_s + a * dt_s
        p_new = self.p_ned_m + v_new * dt_s
        ground = af.ground_z_ned_m
        if p_new[2] >= ground:
            # Contact: no penetration; resting on the ground holds it in place (static friction).
            p_new[2] = ground
            v_new[2] = min(v_new[2], 0.0)
            pressing = a[2] >= 0.0
            if pressing:
                v_new[:2] = 0.0
                p_new[:2] = self.p_ned_m[:2]
            self.on_ground = True
        else:
            self.on_ground = False
        self.a_ned_m_s2 = (v_new - self.v_ned_m_s) / dt_s
        self.v_ned_m_s = v_new
        self.p_ned_m = p_new
