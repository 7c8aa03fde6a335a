"""The actor: its figure (primitives and appearance cloud), its walk and its observations.

Body frame: origin at the feet on the ground, x forward (walking direction), y left, z up,
metres. The appearance cloud P_a is the figure standing; the footage camera can show it
mid-stride (legs and arms swinging with the walked distance, :func:`posed_parts`). The
pose is a yaw about z plus a position.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ...planner.cloud import RgbCloud
from ...planner.geometry import Pose, StampedPose
from .scene import Kind, Material, Primitive, SceneError, sample_surface

ACTOR_HEIGHT_M = 1.75


OUTFITS: tuple[str, ...] = ("white", "black", "red", "blue", "two_colour")
OUTFIT_MATERIALS = {  # outfit -> (jacket and sleeves, trousers)
    "white": (Material.CLOTH_WHITE, Material.CLOTH_WHITE),
    "black": (Material.CLOTH_BLACK, Material.CLOTH_BLACK),
    "red": (Material.CLOTH_RED, Material.CLOTH_RED),
    "blue": (Material.CLOTH_BLUE, Material.CLOTH_BLUE),
    "two_colour": (Material.CLOTH_RED, Material.CLOTH_BLUE),
}


def actor_parts(outfit: str = "white") -> tuple[Primitive, ...]:
    """The person-sized figure (1.75 m) in its body frame: jacket and trousers of the
    ``outfit`` (``OUTFITS``; default white, the paper's actor), dark hair and shoes,
    skin-tone face and hands."""
    if outfit not in OUTFIT_MATERIALS:
        raise SceneError(f"unknown outfit {outfit!r}; expected one of {OUTFITS}")
    top, bottom = OUTFIT_MATERIALS[outfit]
    P, M, K = Primitive, Material, Kind
    parts: list[Primitive] = []
    for side, y in (("l", 0.1), ("r", -0.1)):
        parts.append(
            P(
                K.BOX,
                M.SHOE,
                np.array([0.04, y, 0.045]),
                size_m=np.array([0.13, 0.055, 0.045]),
                name=f"shoe_{side}",
            )
        )
        parts.append(
            P(
                K.CYLINDER,
                bottom,
                np.array([0.0, y, 0.08]),
                size_m=np.array([0.075, 0.075, 0.82]),
                name=f"leg_{side}",
            )
        )
        ya = 0.29 if y > 0 else -0.29
        parts.append(
            P(
                K.CYLINDER,
                top,
                np.array([0.0, ya, 0.82]),
                size_m=np.array([0.055, 0.055, 0.6]),
                name=f"arm_{side}",
            )
        )
        parts.append(
            P(
                K.ELLIPSOID,
                M.SKIN,
                np.array([0.0, ya, 0.79]),
                size_m=np.array([0.045, 0.04, 0.06]),
                name=f"hand_{side}",
            )
        )
    parts.append(
        P(
            K.ELLIPSOID,
            top,
            np.array([0.0, 0.0, 1.15]),
            size_m=np.array([0.15, 0.23, 0.34]),
            name="torso",
        )
    )
    parts.append(
        P(
            K.CYLINDER,
            M.SKIN,
            np.array([0.0, 0.0, 1.42]),
            size_m=np.array([0.05, 0.05, 0.14]),
            name="neck",
        )
    )
    parts.append(
        P(
            K.ELLIPSOID,
            M.SKIN,
            np.array([0.015, 0.0, 1.63]),
            size_m=np.array([0.1, 0.085, 0.11]),
            name="head",
        )
    )
    parts.append(
        P(
            K.ELLIPSOID,
            M.HAIR,
            np.array([-0.025, 0.0, 1.665]),
            size_m=np.array([0.1, 0.092, 0.085]),
            name="hair",
        )
    )
    return tuple(parts)


STRIDE_M = 1.4  # walked distance per full gait cycle (two steps)
LEG_SWING_RAD = 0.32  # hip swing amplitude at full speed (about 18 degrees)
ARM_SWING_RAD = 0.25
HIP_Z_M = 0.9
SHOULDER_Z_M = 1.42
_LIMBS = {  # part name -> (pivot (x, y, z) in the body frame, swing sign, arm?)
    "leg_l": ((0.0, 0.1, HIP_Z_M), 1.0, False),
    "shoe_l": ((0.0, 0.1, HIP_Z_M), 1.0, False),
    "leg_r": ((0.0, -0.1, HIP_Z_M), -1.0, False),
    "shoe_r": ((0.0, -0.1, HIP_Z_M), -1.0, False),
    "arm_l": ((0.0, 0.29, SHOULDER_Z_M), -1.0, True),
    "hand_l": ((0.0, 0.29, SHOULDER_Z_M), -1.0, True),
    "arm_r": ((0.0, -0.29, SHOULDER_Z_M), 1.0, True),
    "hand_r": ((0.0, -0.29, SHOULDER_Z_M), 1.0, True),
}


def _rot_y(a_rad: float) -> np.ndarray:
    c, s = np.cos(a_rad), np.sin(a_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def posed_parts(
    parts: tuple[Primitive, ...], phase_rad: float, amount: float
) -> tuple[Primitive, ...]:
    """The figure mid-stride: legs swing about the hips and arms about the shoulders
    (opposite to the leg on their side) by ``amount`` (0 standing .. 1 full speed) times
    the swing amplitudes, ``sin(phase_rad)``; the body is then moved down so the lowest
    shoe corner touches the ground (z = 0). Parts without a limb name are unchanged. Body frame in and out."""
    amount = float(np.clip(amount, 0.0, 1.0))
    if amount == 0.0:
        return parts
    swing = np.sin(phase_rad)
    theta_leg = LEG_SWING_RAD * amount * swing
    out = []
    for p in parts:
        limb = _LIMBS.get(p.name)
        if limb is None:
            out.append(p)
            continue
        pivot, sign, arm = limb
        Ry = _rot_y(sign * (ARM_SWING_RAD * amount * swing if arm else theta_leg))
        piv = np.asarray(pivot)
        out.append(replace(p, center_m=piv + Ry @ (p.center_m - piv), R=Ry @ p.R))
    # lower the body until the lowest shoe corner touches the ground again
    unit = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    lows = [
        float(((unit * p.size_m) @ p.R.T + p.center_m)[:, 2].min())
        for p in out
        if p.name.startswith("shoe") and p.kind == Kind.BOX
    ]
    if not lows:
        return tuple(out)
    dz = np.array([0.0, 0.0, min(lows)])
    return tuple(replace(p, center_m=p.center_m - dz) for p in out)


def actor_cloud(
    n_points: int = 3000, seed: int = 0, parts: tuple[Primitive, ...] | None = None
) -> RgbCloud:
    """The appearance cloud P_a (n_points, body frame), uniform by visible area.

    Colours bake the sky light and the sun term's mean over headings (the actor turns,
    so its sunlit side is not fixed in its body frame)."""
    rng = np.random.default_rng([seed, 7])
    return sample_surface(
        parts if parts is not None else actor_parts(), n_points, rng, ground_z=None, shade_dir=None
    )


# ---- the walk --------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _Seg:
    kind: int  # 0 line, 1 arc
    s0: float  # arc length at the start
    length: float
    a: np.ndarray  # line: start xy; arc: centre xy
    b: np.ndarray  # line: unit direction; arc: (radius, start angle, turn sign)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


class ActorTrack:
    """An actor walking a route: straight legs joined by circular arcs (C1 path), at a
    smoothly varying speed that never exceeds ``max_speed_m_s``.

    Parameters
    ----------
    waypoints_enu_m : (K, 3) route corners in ENU, metres (K >= 2); z is the ground height
        under the feet (interpolated along the route).
    duration_s : walk duration; None walks the whole route. The actor starts at rest,
        eases in over 3 s, eases out over the last 2 s and holds its final pose afterwards
        (and its first pose before t = 0).
    max_speed_m_s : hard speed limit (paper: 1.3 m/s).
    mean_speed_m_s : cruise speed (default and upper bound ``max_speed_m_s / 1.16``, 1.12 m/s
        for the paper's 1.3); the speed swings by up to +-15 % around it and is lowered if
        the route is too short for the duration.
    turn_radius_m : fillet radius at the corners (shrunk where legs are short).
    seed : phases of the speed variation.
    """

    def __init__(
        self,
        waypoints_enu_m: np.ndarray,
        *,
        duration_s: float | None = 60.0,
        max_speed_m_s: float = 1.3,
        mean_speed_m_s: float | None = None,
        turn_radius_m: float = 2.5,
        seed: int = 0,
    ) -> None:
        w = np.asarray(waypoints_enu_m, dtype=np.float64)
        if w.ndim != 2 or w.shape[1] != 3 or w.shape[0] < 2:
            raise SceneError(f"actor route has shape {w.shape}; expected (K >= 2, 3) ENU waypoints")
        if not np.all(np.isfinite(w)):
            raise SceneError("actor route contains NaN or inf")
        keep = np.concatenate([[True], np.linalg.norm(np.diff(w[:, :2], axis=0), axis=1) > 1e-6])
        w = w[keep]
        if len(w) < 2:
            raise SceneError("actor route has fewer than two distinct waypoints")
        if mean_speed_m_s is None:
            mean_speed_m_s = max_speed_m_s / 1.16
        if not (max_speed_m_s > 0 and mean_speed_m_s > 0):
            raise SceneError("actor speeds must be positive")
        self.waypoints_enu_m = w
        self.max_speed_m_s = float(max_speed_m_s)
        self._segs = self._build(w[:, :2], turn_radius_m)
        self.length_m = self._segs[-1].s0 + self._segs[-1].length
        poly_cum = np.concatenate(
            [[0.0], np.cumsum(np.linalg.norm(np.diff(w[:, :2], axis=0), axis=1))]
        )
        self._z_knots_s = poly_cum * (self.length_m / poly_cum[-1])
        self._z_knots = w[:, 2]
        g = np.random.default_rng([seed, 3])
        self._ph = g.uniform(0, 2 * np.pi, 2)
        v_mean = min(mean_speed_m_s, self.max_speed_m_s / 1.16)
        self._amp = (0.10, 0.05)
        if duration_s is None:
            duration_s = self.length_m / v_mean + 2.5
        if not (duration_s > 0 and np.isfinite(duration_s)):
            raise SceneError(f"duration_s must be positive, got {duration_s}")
        self.duration_s = float(duration_s)
        self._v_mean = 1.0
        self._dt = 0.005
        n = int(np.ceil(self.duration_s / self._dt)) + 1
        self._tg = np.linspace(0.0, self.duration_s, n)
        vg = self._speed_shape(self._tg)
        sg = np.concatenate([[0.0], np.cumsum(0.5 * (vg[1:] + vg[:-1]) * np.diff(self._tg))])
        # scale: cruise at v_mean unless the route would run out before the end
        self._v_mean = min(v_mean, 0.999 * self.length_m / max(sg[-1], 1e-9))
        self._sg = sg * self._v_mean

    # -- path geometry --
    @staticmethod
    def _build(xy: np.ndarray, radius: float) -> list[_Seg]:
        segs: list[_Seg] = []
        n = len(xy)
        d = np.diff(xy, axis=0)
        L = np.linalg.norm(d, axis=1)
        u = d / L[:, None]
        # tangent distances at interior corners
        tan_d = np.zeros(n)
        rad = np.zeros(n)
        for i in range(1, n - 1):
            c = float(np.clip(u[i - 1] @ u[i], -1, 1))
            th = float(np.arccos(c))
            if th < 1e-4:
                continue
            td = radius * np.tan(th / 2)
            td = min(td, 0.45 * L[i - 1], 0.45 * L[i])
            tan_d[i] = td
            rad[i] = td / np.tan(th / 2)
        s = 0.0
        for i in range(n - 1):
            start = xy[i] + u[i] * tan_d[i]
            end = xy[i + 1] - u[i] * tan_d[i + 1]
            ln = float(np.linalg.norm(end - start))
            segs.append(_Seg(0, s, ln, start, u[i].copy()))
            s += ln
            if i + 1 < n - 1 and rad[i + 1] > 0:
                r = rad[i + 1]
                turn = np.sign(u[i][0] * u[i + 1][1] - u[i][1] * u[i + 1][0])
                normal = np.array([-u[i][1], u[i][0]]) * turn
                centre = end + normal * r
                a0 = float(np.arctan2(end[1] - centre[1], end[0] - centre[0]))
                th = float(np.arccos(np.clip(u[i] @ u[i + 1], -1, 1)))
                segs.append(_Seg(1, s, r * th, centre, np.array([r, a0, turn])))
                s += r * th
        return segs

    def _geom(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(positions xy (M, 2), unit tangents (M, 2)) at arc lengths s (M,)."""
        s = np.clip(s, 0.0, self.length_m)
        starts = np.array([g.s0 for g in self._segs])
        idx = np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(self._segs) - 1)
        p = np.empty((len(s), 2))
        t = np.empty((len(s), 2))
        for k in np.unique(idx):
            g = self._segs[k]
            m = idx == k
            ds = s[m] - g.s0
            if g.kind == 0:
                p[m] = g.a + ds[:, None] * g.b
                t[m] = g.b
            else:
                r, a0, turn = g.b
                ang = a0 + turn * ds / r
                p[m] = g.a + r * np.column_stack([np.cos(ang), np.sin(ang)])
                t[m] = turn * np.column_stack([-np.sin(ang), np.cos(ang)])
        return p, t

    def _speed_shape(self, t: np.ndarray) -> np.ndarray:
        """Unit-mean speed profile with smooth easing at both ends."""
        a1, a2 = self._amp
        v = (
            1.0
            + a1 * np.sin(2 * np.pi * t / 17.0 + self._ph[0])
            + a2 * np.sin(2 * np.pi * t / 7.3 + self._ph[1])
        )
        ease = _smoothstep(t / 3.0) * _smoothstep((self.duration_s - t) / 2.0)
        return v * ease

    # -- public API --
    def speed_at(self, t_s: float | np.ndarray) -> np.ndarray:
        """Walking speed (m/s) at time(s) t_s; 0 outside [0, duration_s]."""
        t = np.asarray(t_s, dtype=np.float64)
        v = self._speed_shape(t) * self._v_mean
        return np.where((t >= 0) & (t <= self.duration_s), v, 0.0)

    def arc_length_at(self, t_s: float | np.ndarray) -> np.ndarray:
        """Distance walked (m) by time(s) t_s, clamped to [0, duration_s]."""
        return np.interp(np.asarray(t_s, dtype=np.float64), self._tg, self._sg)

    def positions_at(self, t_s: np.ndarray) -> np.ndarray:
        """Feet positions (M, 3) in ENU at times (M,)."""
        s = np.atleast_1d(self.arc_length_at(t_s))
        p, _ = self._geom(s)
        z = np.interp(s, self._z_knots_s, self._z_knots)
        return np.column_stack([p, z])

    def yaws_at(self, t_s: np.ndarray) -> np.ndarray:
        """Headings (M,) rad, ENU (CCW from east), along the walking direction at times (M,)."""
        s = np.atleast_1d(self.arc_length_at(t_s))
        _, tg = self._geom(s)
        return np.arctan2(tg[:, 1], tg[:, 0])

    def pose_at(self, t_s: float) -> Pose:
        """True actor pose (body -> ENU) at time t_s; heading along the walking direction."""
        p = self.positions_at(np.array([float(t_s)]))[0]
        yaw = float(self.yaws_at(np.array([float(t_s)]))[0])
        return Pose.from_xyz_yaw(p, yaw)

    def gait_at(self, t_s: float) -> tuple[float, float]:
        """(gait phase rad = 2 pi x walked distance / STRIDE_M, swing amount = speed /
        max speed in [0, 1]) at t_s, for :func:`posed_parts`."""
        s = float(self.arc_length_at(float(t_s)))
        return 2 * np.pi * s / STRIDE_M, float(self.speed_at(float(t_s))) / self.max_speed_m_s

    def velocity_at(self, t_s: float) -> np.ndarray:
        """(3,) true ENU velocity (m/s) at t_s."""
        t = float(t_s)
        s = self.arc_length_at(np.array([t]))
        _, tg = self._geom(s)
        v = float(self.speed_at(t))
        dz = 0.0
        if v > 0:
            h = 1e-3
            z = np.interp(np.array([s[0] - h, s[0] + h]), self._z_knots_s, self._z_knots)
            dz = (z[1] - z[0]) / (2 * h) * v
        return np.array([tg[0, 0] * v, tg[0, 1] * v, dz])


# ---- observations ------------------------------------------------------------------------------


class ObservationModel:
    """Noisy, rate-limited, lossy and optionally delayed observations of the actor.

    Sample k is taken at stamp ``k / rate_hz`` from the true pose plus Gaussian noise
    (``noise_pos_m`` standard deviation per ENU axis, ``noise_yaw_rad`` on the heading),
    is lost with probability ``dropout_prob`` and becomes available ``latency_s`` after its
    stamp. Every sample's noise and loss come from ``np.random.default_rng([seed, k])``, so
    results do not depend on the order or frequency of the calls.
    """

    def __init__(
        self,
        noise_pos_m: float = 0.0,
        noise_yaw_rad: float = 0.0,
        rate_hz: float = 10.0,
        dropout_prob: float = 0.0,
        latency_s: float = 0.0,
        seed: int = 0,
    ) -> None:
        if not (noise_pos_m >= 0 and noise_yaw_rad >= 0 and latency_s >= 0):
            raise SceneError("observation noise and latency must be >= 0")
        if not rate_hz > 0:
            raise SceneError(f"rate_hz must be > 0, got {rate_hz}")
        if not 0 <= dropout_prob < 1:
            raise SceneError(f"dropout_prob must be in [0, 1), got {dropout_prob}")
        self.noise_pos_m = float(noise_pos_m)
        self.noise_yaw_rad = float(noise_yaw_rad)
        self.rate_hz = float(rate_hz)
        self.dropout_prob = float(dropout_prob)
        self.latency_s = float(latency_s)
        self.seed = int(seed)

    def sample(self, track: ActorTrack, k: int) -> StampedPose | None:
        """Sample number k (stamp k / rate_hz), or None if it was dropped."""
        g = np.random.default_rng([self.seed, int(k)])
        drop = g.uniform() < self.dropout_prob
        dp = g.normal(0.0, 1.0, 3) * self.noise_pos_m
        dyaw = g.normal() * self.noise_yaw_rad
        if drop:
            return None
        stamp = k / self.rate_hz
        truth = track.pose_at(stamp)
        return StampedPose(stamp, Pose.from_xyz_yaw(truth.p_enu_m + dp, truth.yaw_rad + dyaw))

    def latest_index(self, t_s: float) -> int:
        """Index of the newest sample available at time t_s (-1 if none yet)."""
        x = (float(t_s) - self.latency_s) * self.rate_hz
        return int(np.floor(x + 1e-9)) if x >= -1e-9 else -1

    def observe(self, track: ActorTrack, t_s: float) -> StampedPose | None:
        """The newest observation available at t_s, or None if it was dropped (or none
        exists yet). Repeated calls within one sample period return the same observation:
        de-duplicate by stamp."""
        k = self.latest_index(t_s)
        return None if k < 0 else self.sample(track, k)

    def between(
        self, track: ActorTrack, t0_s: float, t1_s: float
    ) -> list[tuple[float, StampedPose]]:
        """All delivered observations arriving in (t0_s, t1_s], as (arrival_s, observation)."""
        k0 = self.latest_index(t0_s) + 1
        k1 = self.latest_index(t1_s)
        out = []
        for k in range(max(k0, 0), k1 + 1):
            obs = self.sample(track, k)
            if obs is not None:
                out.append((obs.stamp_s + self.latency_s, obs))
        return out
