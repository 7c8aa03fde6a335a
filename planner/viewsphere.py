"""Candidate viewpoints D_i around a predicted actor (paper section IV-A).

Every candidate lies exactly ``r_d_m`` from the actor's centre, on ``len(elevations_deg)``
rings of ``n_azimuth`` azimuths (ENU, counter-clockwise from east, starting at
``azimuth_offset_deg``; world-fixed, not relative to the actor's heading). The default is the
paper's 8 viewpoints: 8 azimuths on one ring at 25 degrees.

Minimum altitude: a candidate with z below ``min_altitude_m`` (ENU map z, the ground of the
map being near z = 0) is either moved up along the sphere, keeping its azimuth and the
distance r_d, to the elevation where z = min_altitude_m (``below_min_altitude = "lift"``,
the default), or dropped (``"drop"``). When even the top of the sphere is too low, or lifted
candidates coincide, they are dropped, so a sphere can hold fewer than
n_azimuth * len(elevations_deg) points (possibly none).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from .errors import InputError
from .geometry import Pose


@dataclass(frozen=True, slots=True)
class ViewSphereParams:
    """View-sphere settings (TOML table ``[planner.view_sphere]``).

    Attributes
    ----------
    r_d_m : observation distance r_d from the actor's centre (paper: 5 m).
    n_azimuth : azimuths per ring.
    elevations_deg : elevation of each ring above the actor centre's horizontal plane.
    azimuth_offset_deg : azimuth of the first candidate (ENU, CCW from east).
    min_altitude_m : lowest allowed candidate z (ENU map frame). Not a TOML key: a planner
        sets it from ``planner.min_altitude_m`` (``PlannerConfig``), the planner's one floor.
    below_min_altitude : "lift" or "drop" (see module docstring).
    target_height_m : the actor's centre (look-at point) is the body origin (at the feet)
        plus this much along world up.
    """

    r_d_m: float = 5.0
    n_azimuth: int = 8
    elevations_deg: tuple[float, ...] = (25.0,)
    azimuth_offset_deg: float = 0.0
    min_altitude_m: float = field(default=1.5, metadata={"derived_from": "planner.min_altitude_m"})
    below_min_altitude: str = "lift"
    target_height_m: float = 0.9

    def __post_init__(self) -> None:
        if not (self.r_d_m > 0 and math.isfinite(self.r_d_m)):
            raise InputError(f"r_d_m = {self.r_d_m}; expected a positive distance")
        if self.n_azimuth < 1:
            raise InputError(f"n_azimuth = {self.n_azimuth}; expected >= 1")
        if not self.elevations_deg or any(not (-90 <= e <= 90) for e in self.elevations_deg):
            raise InputError(
                f"elevations_deg = {self.elevations_deg}; expected values in [-90, 90]"
            )
        if self.below_min_altitude not in ("lift", "drop"):
            raise InputError(
                f"below_min_altitude = {self.below_min_altitude!r}; expected 'lift' or 'drop'"
            )
        if not (math.isfinite(self.min_altitude_m) and math.isfinite(self.target_height_m)):
            raise InputError("min_altitude_m and target_height_m must be finite")

    @property
    def size(self) -> int:
        """Candidates per sphere before the altitude rule."""
        return self.n_azimuth * len(self.elevations_deg)


def actor_center_enu_m(pose: Pose, params: ViewSphereParams) -> np.ndarray:
    """(3,) look-at point of an actor pose: its origin raised by ``target_height_m``."""
    return pose.p_enu_m + np.array([0.0, 0.0, params.target_height_m])


def view_sphere(center_enu_m: np.ndarray, params: ViewSphereParams) -> np.ndarray:
    """Candidate camera centres (M, 3) ENU metres around ``center_enu_m`` (3,), the
    actor's centre; M <= params.size (see the module docstring for the altitude rule)."""
    c = np.asarray(center_enu_m, dtype=np.float64)
    if c.shape != (3,) or not np.all(np.isfinite(c)):
        raise InputError(f"view sphere centre {c!r}; expected a finite (3,) ENU position")
    r = params.r_d_m
    az = (
        math.radians(params.azimuth_offset_deg)
        + 2.0 * np.pi * np.arange(params.n_azimuth) / params.n_azimuth
    )
    pts: list[np.ndarray] = []
    sin_min = (params.min_altitude_m - c[2]) / r  # sin(elevation) that reaches min altitude
    for el_deg in params.elevations_deg:
        el = math.radians(el_deg)
        if c[2] + r * math.sin(el) < params.min_altitude_m:
            if params.below_min_altitude == "drop" or sin_min > 1.0:
                continue
            el = math.asin(sin_min)
        ring = np.column_stack(
            [np.cos(az) * math.cos(el), np.sin(az) * math.cos(el), np.full(len(az), math.sin(el))]
        )
        pts.append(c + r * ring)
        ring_radius = r * math.cos(el)
    if not pts:
        return np.zeros((0, 3))
    out = np.concatenate(pts) if len(pts) > 1 else pts[0]
    # lifting can make rounding put z a hair under the limit; and rings can merge
    np.maximum(out[:, 2], params.min_altitude_m, out=out[:, 2])
    if len(pts) == 1 and ring_radius > 1e-6 * r:
        return out  # one ring of distinct azimuths: no two candidates coincide
    # greedy de-duplication in order: a point is kept unless within 1e-9 r of a kept one
    d = out[:, None, :] - out[None, :, :]
    close = np.sqrt(np.einsum("ijk,ijk->ij", d, d)) <= 1e-9 * r
    np.fill_diagonal(close, False)
    if not close.any():
        return out
    keep: list[int] = []
    for i in range(len(out)):
        if not close[i, keep].any():
            keep.append(i)
    return out[keep]


def view_spheres_at(centres_enu_m: np.ndarray, params: ViewSphereParams) -> list[np.ndarray]:
    """``view_sphere`` of each row of ``centres_enu_m`` (N, 3): N arrays (M_i, 3), equal to
    calling it per centre. When every ring of every sphere stays above ``min_altitude_m``
    (nothing to lift or drop) and the rings are distinct circles (nothing to merge), all
    spheres are one broadcast sum; otherwise each goes through :func:`view_sphere`."""
    c = np.asarray(centres_enu_m, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 3 or not np.isfinite(c).all():
        raise InputError(
            f"view sphere centres have shape {c.shape} (or NaN); expected finite (N, 3) ENU"
        )
    ring, lowest_dz, distinct = _rings(params)
    simple = len(c) > 0 and distinct and float(c[:, 2].min()) + lowest_dz >= params.min_altitude_m
    if not simple:
        return [view_sphere(ci, params) for ci in c]
    out = c[:, None, :] + ring[None, :, :]  # (N, M, 3), as view_sphere's c + r * ring
    return list(out)


@functools.lru_cache(maxsize=8)
def _rings(params: ViewSphereParams) -> tuple[np.ndarray, float, bool]:
    """For ``view_spheres_at``, made once per settings: the offsets r * ring (M, 3) of every
    candidate from the centre (read-only), the lowest ring's height r sin(el) relative to
    the centre, and whether the rings are distinct circles (no repeated elevation, none at
    the poles)."""
    r = params.r_d_m
    els = [math.radians(e) for e in params.elevations_deg]
    distinct = len(set(params.elevations_deg)) == len(els) and all(
        math.cos(el) > 1e-6 for el in els
    )
    az = (
        math.radians(params.azimuth_offset_deg)
        + 2.0 * np.pi * np.arange(params.n_azimuth) / params.n_azimuth
    )
    unit = np.concatenate(
        [
            np.column_stack(
                [
                    np.cos(az) * math.cos(el),
                    np.sin(az) * math.cos(el),
                    np.full(len(az), math.sin(el)),
                ]
            )
            for el in els
        ]
    )
    ring = r * unit
    ring.setflags(write=False)
    return ring, r * min(math.sin(el) for el in els), distinct


def view_spheres(poses: list[Pose], params: ViewSphereParams) -> list[np.ndarray]:
    """``view_sphere`` of each predicted pose's centre: N arrays (M_i, 3)."""
    return [view_sphere(actor_center_enu_m(p, params), params) for p in poses]
