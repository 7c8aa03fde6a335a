"""Analytic scene primitives, procedural materials and the paper's snowy scene.

Everything is in metres. A primitive lives in its own *local* frame, placed in a *parent*
frame (the ENU map for scene objects, the actor body frame for the actor's parts) by
``center_m`` (local origin in the parent) and ``R`` (local -> parent rotation). The canonical
local shapes are:

- ``PLANE``: the plane z = 0 (infinite), normal +z.
- ``ELLIPSOID``: (x/a)^2 + (y/b)^2 + (z/c)^2 = 1 with ``size_m = (a, b, c)``.
- ``BOX``: |x| <= hx, |y| <= hy, |z| <= hz with ``size_m = (hx, hy, hz)`` (half extents).
- ``CYLINDER``: x^2 + y^2 <= r^2, 0 <= z <= h with ``size_m = (r, r, h)``.
- ``CONE``: base disk of radius r at z = 0, apex at z = h, ``size_m = (r, r, h)``.

The same primitives serve two users: :func:`sample_surface` draws a coloured point cloud
(uniform by area) and ``sim.eval.footage`` ray-casts them (:func:`intersect`, :func:`normal_local`).
Colours come from :func:`albedo`, a procedural function of the surface point (noise, brick
pattern), shared by both so the cloud and the footage show the same world.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from enum import IntEnum

import numpy as np

from ...planner.cloud import RgbCloud
from ...planner.geometry import Pose


class SceneError(ValueError):
    """A scene or primitive description is malformed."""


class Kind(IntEnum):
    """The analytic shape of a primitive (see the module docstring for each one's parameters)."""

    PLANE = 0
    ELLIPSOID = 1
    BOX = 2
    CYLINDER = 3
    CONE = 4


class Material(IntEnum):
    """The procedural colour function of a primitive's surface."""

    SNOW_GROUND = 0
    SNOW_PILE = 1
    BRICK = 2
    ROOF = 3
    BARK = 4
    FOLIAGE = 5
    ROCK = 6
    CLOTH_WHITE = 7
    HAIR = 8
    SKIN = 9
    SHOE = 10
    SOIL = 11
    GRASS = 12
    ASPHALT = 13
    GRAVEL = 14
    CONCRETE = 15
    ICE = 16  # frozen water
    WOOD = 17  # board fences
    CLOTH_BLACK = 18
    CLOTH_RED = 19
    CLOTH_BLUE = 20
    TARMAC = 21  # fresh, dark road surface
    TARTAN = 22  # a red running track
    COURT = 23  # a blue sports court


# Lighting shared by the cloud colours and the footage camera: a bright overcast winter day.
# shade = AMBIENT + SKY * n_z + DIFFUSE * max(0, n . sun): mostly sky light, so that what
# the actor looks like depends little on which side the camera sees (the planner's actor
# cloud cannot know the sun), and detectability is decided by the background.
SUN_DIR_ENU = np.array([-0.45, -0.55, 0.70]) / np.linalg.norm([-0.45, -0.55, 0.70])
AMBIENT = 0.80
SKY = 0.08
DIFFUSE = 0.10
MEAN_SUN_TERM = 0.25  # about the mean of max(0, n . sun) over headings, baked into P_a

_EPS_T = 1e-4  # metres: nearest accepted ray parameter (avoids self hits at the eye)


def _side_hit(
    a: np.ndarray, b: np.ndarray, c: np.ndarray | np.floating, oz: float, dz: np.ndarray, h: float
) -> np.ndarray:
    """Nearest ray parameter t > eps of the quadric a t^2 + 2 b t + c = 0 whose hit lies at
    0 <= z <= h (the side of a cylinder or cone along z); inf where none."""
    disc = b * b - a * c
    sq = np.sqrt(np.maximum(disc, 0))
    best = np.full(np.shape(a), np.inf, np.float32)
    for sign in (-1.0, 1.0):
        ts = (-b + np.float32(sign) * sq) / a
        zs = oz + ts * dz
        ok = (disc >= 0) & (ts > _EPS_T) & (zs >= 0) & (zs <= h)
        best = np.where(ok & (ts < best), ts, best)
    return best


def rmul(a: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``a @ m`` for row vectors a (..., k) and a small matrix m (k, j) in a's dtype.

    Both operands are made contiguous first: numpy's matmul falls back to a slow loop
    (hundreds of times slower) for transposed or strided operands with tiny dimensions."""
    a = np.asarray(a)
    m = np.ascontiguousarray(m, dtype=a.dtype)
    lead = a.shape[:-1]
    out = np.ascontiguousarray(a).reshape(-1, a.shape[-1]) @ m
    return out.reshape(*lead, m.shape[-1]) if m.ndim == 2 else out.reshape(lead)


def _rot_z(yaw_rad: float) -> np.ndarray:
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_x(a_rad: float) -> np.ndarray:
    c, s = np.cos(a_rad), np.sin(a_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


@dataclass(frozen=True, slots=True)
class Primitive:
    """One analytic surface with a material.

    Attributes
    ----------
    kind : Kind, canonical shape (see module docstring).
    material : Material, the procedural colour function.
    center_m : (3,) local origin in the parent frame, metres.
    R : (3, 3) rotation local -> parent.
    size_m : (3,) shape parameters, metres (radii, half extents or (r, r, h)).
    tint : float in [-1, 1], per-object colour variation.
    name : str, for debugging and tests.
    """

    kind: Kind
    material: Material
    center_m: np.ndarray
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    size_m: np.ndarray = field(default_factory=lambda: np.ones(3))
    tint: float = 0.0
    name: str = ""

    def __post_init__(self) -> None:
        c = np.asarray(self.center_m, dtype=np.float64)
        R = np.asarray(self.R, dtype=np.float64)
        s = np.asarray(self.size_m, dtype=np.float64)
        if c.shape != (3,) or R.shape != (3, 3) or s.shape != (3,):
            raise SceneError(
                f"primitive {self.name!r}: shapes center {c.shape}, R {R.shape}, size {s.shape};"
                " expected (3,), (3, 3), (3,)"
            )
        if not np.isfinite(c.sum() + R.sum() + s.sum()):
            raise SceneError(f"primitive {self.name!r} has NaN or inf parameters")
        if self.kind != Kind.PLANE and not s.min() > 0:
            raise SceneError(f"primitive {self.name!r} has non-positive size {s}")
        if not float(np.abs(R @ R.T - np.eye(3)).max()) < 1e-6:
            raise SceneError(f"primitive {self.name!r}: R is not a rotation")
        object.__setattr__(self, "center_m", c)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "size_m", s)

    # ---- placement -------------------------------------------------------------------
    def transformed(self, pose: Pose) -> Primitive:
        """The primitive with its parent frame mapped by ``pose`` (parent -> world)."""
        Rp = pose.rotation
        return replace(self, center_m=Rp @ self.center_m + pose.p_enu_m, R=Rp @ self.R)

    def to_local(self, p_parent: np.ndarray) -> np.ndarray:
        """Local coordinates (N, 3) of parent-frame points (N, 3)."""
        p = np.asarray(p_parent)
        return rmul(p - self.center_m.astype(p.dtype), self.R)

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        """(centre (3,) in the parent frame, radius m); radius inf for a plane."""
        s = self.size_m
        if self.kind == Kind.PLANE:
            return self.center_m.copy(), float("inf")
        if self.kind == Kind.ELLIPSOID:
            return self.center_m.copy(), float(s.max())
        if self.kind == Kind.BOX:
            return self.center_m.copy(), float(np.linalg.norm(s))
        mid = self.center_m + self.R @ np.array([0.0, 0.0, 0.5 * s[2]])
        return mid, float(np.hypot(s[0], 0.5 * s[2]))

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        """Conservative axis-aligned bounds (lo (3,), hi (3,)) in the parent frame."""
        c, r = self.bounding_sphere()
        return c - r, c + r

    # ---- geometry ---------------------------------------------------------------------
    def inside(self, p_parent: np.ndarray, margin_m: float = 1e-3) -> np.ndarray:
        """(N,) bool: points strictly inside the solid (by more than ``margin_m``)."""
        pl = self.to_local(np.asarray(p_parent, dtype=np.float64))
        s = self.size_m
        x, y, z = pl[:, 0], pl[:, 1], pl[:, 2]
        if self.kind == Kind.PLANE:
            return z < -margin_m
        if self.kind == Kind.ELLIPSOID:
            sm = s - margin_m
            return (x / sm[0]) ** 2 + (y / sm[1]) ** 2 + (z / sm[2]) ** 2 < 1.0
        if self.kind == Kind.BOX:
            return np.all(np.abs(pl) < s - margin_m, axis=1)
        r, h = s[0], s[2]
        inz = (z > margin_m) & (z < h - margin_m)
        if self.kind == Kind.CYLINDER:
            return inz & (x * x + y * y < (r - margin_m) ** 2)
        rz = r * (h - z) / h - margin_m
        return inz & (rz > 0) & (x * x + y * y < rz * rz)

    def area_m2(self) -> float:
        """Surface area (the plane: 0, it is sampled over the scene extent instead)."""
        s = self.size_m
        if self.kind == Kind.PLANE:
            return 0.0
        if self.kind == Kind.ELLIPSOID:
            p = 1.6075  # Knud Thomsen's approximation, within 1.1 %
            a, b, c = s**p
            return float(4 * np.pi * ((a * b + a * c + b * c) / 3.0) ** (1 / p))
        if self.kind == Kind.BOX:
            hx, hy, hz = s
            return float(8 * (hx * hy + hx * hz + hy * hz))
        r, h = s[0], s[2]
        if self.kind == Kind.CYLINDER:
            return float(2 * np.pi * r * h + 2 * np.pi * r * r)
        return float(np.pi * r * np.hypot(r, h) + np.pi * r * r)


# ---- ray intersection (local frame, vectorised) ----------------------------------------


def intersect(prim: Primitive, o_local: np.ndarray, d_local: np.ndarray) -> np.ndarray:
    """Nearest ray parameter of each ray with a primitive.

    Parameters
    ----------
    prim : Primitive.
    o_local : (3,) float32, the common ray origin in the primitive's local frame.
    d_local : (..., 3) float32, ray directions in the local frame (any length; the
        returned t is in units of |d|).

    Returns
    -------
    (...) float32, the smallest t > 1e-4 with o + t d on the surface; inf on a miss.
    """
    o = o_local.astype(np.float32)
    dx, dy, dz = d_local[..., 0], d_local[..., 1], d_local[..., 2]
    s = prim.size_m.astype(np.float32)
    inf = np.float32(np.inf)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        if prim.kind == Kind.PLANE:
            t = -o[2] / dz
            return np.where(t > _EPS_T, t, inf).astype(np.float32)
        if prim.kind == Kind.ELLIPSOID:
            ox, oy, oz = o / s
            ex, ey, ez = dx / s[0], dy / s[1], dz / s[2]
            a = ex * ex + ey * ey + ez * ez
            b = ox * ex + oy * ey + oz * ez
            c = ox * ox + oy * oy + oz * oz - 1.0
            return _quadratic_nearest(a, b, np.float32(c), inf)
        if prim.kind == Kind.BOX:
            tmin = np.full(dx.shape, -inf, np.float32)
            tmax = np.full(dx.shape, inf, np.float32)
            for k, dk in enumerate((dx, dy, dz)):
                dk = np.where(dk == 0, np.float32(1e-20), dk)
                inv = np.float32(1.0) / dk
                t1 = (-s[k] - o[k]) * inv
                t2 = (s[k] - o[k]) * inv
                np.maximum(tmin, np.minimum(t1, t2), out=tmin)
                np.minimum(tmax, np.maximum(t1, t2), out=tmax)
            hit = (tmax >= tmin) & (tmax > _EPS_T)
            t = np.where(tmin > _EPS_T, tmin, tmax)
            return np.where(hit, t, inf).astype(np.float32)
        r, h = s[0], s[2]
        if prim.kind == Kind.CYLINDER:
            a = dx * dx + dy * dy
            b = o[0] * dx + o[1] * dy
            c = np.float32(o[0] * o[0] + o[1] * o[1] - r * r)
            best = _side_hit(a, b, c, o[2], dz, h)
            for zc in (0.0, h):
                tc = (np.float32(zc) - o[2]) / dz
                xc, yc = o[0] + tc * dx, o[1] + tc * dy
                ok = (tc > _EPS_T) & (xc * xc + yc * yc <= r * r)
                best = np.where(ok & (tc < best), tc, best)
            return best.astype(np.float32)
        # cone
        k2 = np.float32((r / h) ** 2)
        hz = np.float32(h - o[2])
        a = dx * dx + dy * dy - k2 * dz * dz
        b = o[0] * dx + o[1] * dy + k2 * hz * dz
        c = np.float32(o[0] * o[0] + o[1] * o[1] - k2 * hz * hz)
        best = _side_hit(a, b, c, o[2], dz, h)
        tc = -o[2] / dz
        xc, yc = o[0] + tc * dx, o[1] + tc * dy
        ok = (tc > _EPS_T) & (xc * xc + yc * yc <= r * r)
        best = np.where(ok & (tc < best), tc, best)
        return best.astype(np.float32)


def _quadratic_nearest(a: np.ndarray, b: np.ndarray, c: np.float32, inf: np.float32) -> np.ndarray:
    """Smallest root t > eps of a t^2 + 2 b t + c = 0, inf when none."""
    disc = b * b - a * c
    sq = np.sqrt(np.maximum(disc, 0))
    t0 = (-b - sq) / a
    t1 = (-b + sq) / a
    t = np.where(t0 > _EPS_T, t0, t1)
    return np.where((disc >= 0) & (t > _EPS_T), t, inf).astype(np.float32)


def normal_local(prim: Primitive, p_local: np.ndarray) -> np.ndarray:
    """Outward unit normals (N, 3) in the local frame at surface points (N, 3)."""
    p = np.asarray(p_local, dtype=np.float32)
    s = prim.size_m.astype(np.float32)
    n = np.zeros_like(p)
    if prim.kind == Kind.PLANE:
        n[:, 2] = 1.0
        return n
    if prim.kind == Kind.ELLIPSOID:
        n = p / (s * s)
    elif prim.kind == Kind.BOX:
        q = np.abs(p) / s
        k = np.argmax(q, axis=1)
        n[np.arange(len(p)), k] = np.sign(p[np.arange(len(p)), k])
        return n
    else:
        r, h = s[0], s[2]
        if prim.kind == Kind.CYLINDER:
            n[:, 0], n[:, 1] = p[:, 0], p[:, 1]
            rad = np.hypot(p[:, 0], p[:, 1])
            # caps: points on z = 0 or z = h well inside the rim
            cap_top = (np.abs(p[:, 2] - h) < 1e-3 * max(h, 1.0)) & (rad < r * 0.999)
            cap_bot = (np.abs(p[:, 2]) < 1e-3 * max(h, 1.0)) & (rad < r * 0.999)
        else:
            k2 = (r / h) ** 2
            n[:, 0], n[:, 1] = p[:, 0], p[:, 1]
            n[:, 2] = k2 * (h - p[:, 2])
            cap_top = np.zeros(len(p), bool)
            cap_bot = (np.abs(p[:, 2]) < 1e-3 * max(h, 1.0)) & (
                np.hypot(p[:, 0], p[:, 1]) < r * 0.999
            )
        n[cap_top] = (0.0, 0.0, 1.0)
        n[cap_bot] = (0.0, 0.0, -1.0)
    nn = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.maximum(nn, 1e-12)


# ---- procedural materials ---------------------------------------------------------------


def _hash01(*ints: np.ndarray) -> np.ndarray:
    """Deterministic hash of integer lattice coordinates to floats in [0, 1)."""
    h = np.full(np.shape(ints[0]), 0x9E3779B9, dtype=np.uint32)
    for k, a in zip((0x85EBCA6B, 0xC2B2AE35, 0x27D4EB2F), ints):
        h ^= (np.asarray(a).astype(np.int64) & 0xFFFFFFFF).astype(np.uint32) * np.uint32(k)
        h ^= h >> np.uint32(15)
        h *= np.uint32(0x2C1B3C6D)
        h ^= h >> np.uint32(12)
    return (h >> np.uint32(8)).astype(np.float32) / np.float32(1 << 24)


_TILE_N = 256


def _make_tile(seed: int) -> np.ndarray:
    """(256, 256) float32 periodic fractal value noise in [-1, 1] (five octaves of
    smoothstep-interpolated random lattices), generated once."""
    g = np.random.default_rng(seed)
    n = _TILE_N
    out = np.zeros((n, n))
    for cells, w in ((8, 1.0), (16, 0.6), (32, 0.4), (64, 0.25), (128, 0.15)):
        grid = g.uniform(-1.0, 1.0, (cells, cells))
        x = np.arange(n) * cells / n
        i0 = np.floor(x).astype(np.int64)
        f = x - i0
        f = f * f * (3 - 2 * f)
        i1 = (i0 + 1) % cells
        rows = grid[i0] * (1 - f)[:, None] + grid[i1] * f[:, None]  # (n, cells)
        out += w * (rows[:, i0] * (1 - f)[None, :] + rows[:, i1] * f[None, :])
    out /= 2.5 * out.std()
    tile = np.clip(out, -1.0, 1.0).astype(np.float32)
    tile.flags.writeable = False
    return tile


_TILE = _make_tile(11)
_TILE_FLAT = _TILE.reshape(-1)


def _noise(
    p: np.ndarray,
    period_m: float,
    footprint_m: np.ndarray | None = None,
    offset_m: float = 0.0,
    slant: tuple[float, float] = (0.37, 0.61),
) -> np.ndarray:
    """Fractal noise (N,) in [-1, 1] at points p (N, 3): a bilinear lookup of the fixed
    tile repeated every ``period_m`` metres, projected along a slanted axis so vertical
    surfaces vary too. Detail finer than ``footprint_m`` (a few texels) fades out."""
    k = np.float32(_TILE_N / period_m)
    u = (p[:, 0] + np.float32(slant[0]) * p[:, 2] + np.float32(offset_m)) * k
    v = (p[:, 1] + np.float32(slant[1]) * p[:, 2] - np.float32(offset_m)) * k
    # rays that hit nothing reach here as inf/NaN points (their colour is discarded): look
    # them up at texel 0 instead of casting NaN to int (undefined, and a RuntimeWarning)
    u = np.where(np.isfinite(u), u, np.float32(0.0))
    v = np.where(np.isfinite(v), v, np.float32(0.0))
    fu = np.floor(u)
    fv = np.floor(v)
    au, av = u - fu, v - fv
    m = _TILE_N - 1  # the tile size is a power of two: & wraps negatives too
    i0 = fu.astype(np.int32) & m
    j0 = fv.astype(np.int32) & m
    i1 = (i0 + 1) & m
    r0 = j0 * _TILE_N
    r1 = ((j0 + 1) & m) * _TILE_N
    t = _TILE_FLAT
    top = t[r0 + i0] * (1 - au) + t[r0 + i1] * au
    bot = t[r1 + i0] * (1 - au) + t[r1 + i1] * au
    val = top * (1 - av) + bot * av
    if footprint_m is not None:
        x = footprint_m * (k / np.float32(4.0))  # footprint in units of 4 texels
        val = val / (1.0 + x * x)
    return val


def _stripe_coverage(
    x: np.ndarray, period: float, width: float, footprint: np.ndarray
) -> np.ndarray:
    """Fraction of [x - f/2, x + f/2] covered by stripes [k P, k P + w): a box-filtered
    (anti-aliased) periodic pulse."""

    def cum(u: np.ndarray) -> np.ndarray:
        k = np.floor(u / period)
        return k * width + np.minimum(u - k * period, width)

    f = np.maximum(footprint, 1e-4)
    return (cum(x + 0.5 * f) - cum(x - 0.5 * f)) / f


BRICK_LEN_M = 0.25
BRICK_COURSE_M = 0.09
MORTAR_M = 0.015

_BASE = {
    Material.SNOW_GROUND: (0.88, 0.90, 0.94),
    Material.SNOW_PILE: (0.93, 0.945, 0.98),
    Material.BRICK: (0.56, 0.25, 0.18),
    Material.ROOF: (0.30, 0.23, 0.21),
    Material.BARK: (0.30, 0.21, 0.15),
    Material.FOLIAGE: (0.11, 0.26, 0.13),
    Material.ROCK: (0.43, 0.43, 0.45),
    Material.CLOTH_WHITE: (0.97, 0.97, 0.96),
    Material.HAIR: (0.22, 0.15, 0.10),
    Material.SKIN: (0.87, 0.67, 0.55),
    Material.SHOE: (0.14, 0.14, 0.16),
    Material.SOIL: (0.33, 0.24, 0.16),
    Material.GRASS: (0.28, 0.45, 0.17),
    Material.ASPHALT: (0.22, 0.22, 0.24),
    Material.GRAVEL: (0.55, 0.52, 0.48),
    Material.CONCRETE: (0.66, 0.65, 0.62),
    Material.ICE: (0.62, 0.74, 0.84),
    Material.WOOD: (0.50, 0.35, 0.20),
    Material.CLOTH_BLACK: (0.07, 0.07, 0.08),
    Material.CLOTH_RED: (0.72, 0.09, 0.09),
    Material.CLOTH_BLUE: (0.10, 0.20, 0.62),
    Material.TARMAC: (0.09, 0.09, 0.10),
    Material.TARTAN: (0.66, 0.13, 0.10),
    Material.COURT: (0.13, 0.23, 0.60),
}
_MORTAR = np.array([0.74, 0.72, 0.68], np.float32)
# relative texture amplitude of the generic materials (noise of the albedo)
_NOISE_AMP = {
    Material.ROCK: 0.3,
    Material.FOLIAGE: 0.4,
    Material.BARK: 0.3,
    Material.SOIL: 0.3,
    Material.GRASS: 0.3,
    Material.ASPHALT: 0.12,
    Material.GRAVEL: 0.35,
    Material.CONCRETE: 0.08,
    Material.ICE: 0.1,
    Material.WOOD: 0.25,
    Material.TARMAC: 0.10,
    Material.TARTAN: 0.08,
    Material.COURT: 0.06,
}


def _brick(p_world: np.ndarray, n_world: np.ndarray, fp: np.ndarray, tint: float) -> np.ndarray:
    tx, ty = -n_world[:, 1], n_world[:, 0]
    tn = np.maximum(np.hypot(tx, ty), 1e-6)
    u = (p_world[:, 0] * tx + p_world[:, 1] * ty) / tn
    v = p_world[:, 2]
    row = np.floor(v / BRICK_COURSE_M)
    u = u + (row % 2) * (0.5 * BRICK_LEN_M)
    col = np.floor(u / BRICK_LEN_M)
    cov_v = _stripe_coverage(v, BRICK_COURSE_M, MORTAR_M, fp)
    cov_u = _stripe_coverage(u, BRICK_LEN_M, MORTAR_M, fp)
    mortar = 1.0 - (1.0 - cov_v) * (1.0 - cov_u)
    var = (_hash01(row, col, np.round(n_world[:, 0] * 3 + n_world[:, 1] * 7)) - 0.5) * 0.3
    var *= np.clip(1.0 - fp / BRICK_LEN_M, 0.0, 1.0)  # individual bricks blur out far away
    base = np.array(_BASE[Material.BRICK], np.float32) * (1.0 + 0.08 * tint)
    col_b = base[None, :] * (1.0 + var)[:, None]
    col_b[:, 0] += 0.04 * var
    out = col_b * (1.0 - mortar)[:, None] + _MORTAR[None, :] * mortar[:, None]
    snow_top = n_world[:, 2] > 0.7  # snow lies on top of walls
    if np.any(snow_top):
        out[snow_top] = _snow(p_world[snow_top], fp[snow_top], Material.SNOW_PILE, tint)
    return out


def _snow(p: np.ndarray, fp: np.ndarray, mat: Material, tint: float) -> np.ndarray:
    base = np.array(_BASE[mat], np.float32)
    coarse = _noise(p, 64.0)
    tone = _noise(p, 40.0, offset_m=17.3)
    fine = _noise(p, 6.0, fp)
    if mat == Material.SNOW_PILE:  # steep surfaces: a second projection hides streaks
        fine = 0.5 * fine + 0.5 * _noise(p, 6.0, fp, 5.1, (-0.58, 0.27))
    out = np.empty((len(p), 3), np.float32)
    bright = 1.0 + 0.06 * coarse + 0.05 * fine + 0.01 * tint
    out[:] = base[None, :] * bright[:, None]
    out[:, 2] += 0.03 * tone  # slight blue / grey shifts
    out[:, 0] -= 0.02 * fine
    return out


def albedo(
    material: Material,
    p_world: np.ndarray,
    n_world: np.ndarray,
    footprint_m: np.ndarray,
    tint: float = 0.0,
    p_local: np.ndarray | None = None,
) -> np.ndarray:
    """Procedural surface colour (N, 3) float32 in about [0, 1].

    Parameters
    ----------
    material : Material.
    p_world : (N, 3) float32 surface points in the world (ENU) frame, metres; textures
        that must stay fixed to a moving body (the actor) use ``p_local`` instead.
    n_world : (N, 3) unit outward normals in the world frame.
    footprint_m : (N,) size of the area one sample stands for (pixel footprint or point
        spacing); texture detail finer than it is filtered out (anti-aliasing).
    tint : per-object variation in [-1, 1].
    p_local : (N, 3) points in the primitive's local frame (optional).
    """
    p = np.asarray(p_world, dtype=np.float32)
    fp = np.asarray(footprint_m, dtype=np.float32).reshape(-1)
    if fp.shape[0] == 1 and len(p) != 1:
        fp = np.full(len(p), fp[0], np.float32)
    if material in (Material.SNOW_GROUND, Material.SNOW_PILE):
        return _snow(p, fp, material, tint)
    if material == Material.BRICK:
        return _brick(p, n_world, fp, tint)
    if material == Material.ROOF:
        gable = np.abs(n_world[:, 2]) < 0.2  # vertical faces of the roof prism: brick gable
        out = np.empty((len(p), 3), np.float32)
        if np.any(gable):
            out[gable] = _brick(p[gable], n_world[gable], fp[gable], tint)
        tiles = ~gable
        if np.any(tiles):
            pt = p[tiles]
            line = _stripe_coverage(pt[:, 2], 0.2, 0.03, fp[tiles] * 0.7)
            base = np.array(_BASE[Material.ROOF], np.float32)
            shade = 1.0 - 0.35 * line + 0.05 * _noise(pt, 4.0, fp[tiles])
            out[tiles] = base[None, :] * shade[:, None]
        return out
    base = np.array(_BASE[material], np.float32) * (1.0 + 0.1 * tint)
    q = p if p_local is None else np.asarray(p_local, dtype=np.float32)
    amp = _NOISE_AMP.get(material, 0.04)
    nz = _noise(q, 2.0, fp) + 0.5 * _noise(q, 16.0)
    return base[None, :] * (1.0 + amp * nz)[:, None]


def lambert(n_world: np.ndarray, sun_dir: np.ndarray | None = SUN_DIR_ENU) -> np.ndarray:
    """(N,) shading factor AMBIENT + SKY * n_z + DIFFUSE * max(0, n . sun); with
    ``sun_dir`` None the sun term is its mean over headings (for a body that turns)."""
    n = np.asarray(n_world, np.float32)
    base = np.float32(AMBIENT) + np.float32(SKY) * n[:, 2]
    if sun_dir is None:
        return base + np.float32(DIFFUSE * MEAN_SUN_TERM)
    d = np.asarray(sun_dir, dtype=np.float32)
    return base + np.float32(DIFFUSE) * np.maximum(rmul(n, d), 0.0)


def to_rgb8(c: np.ndarray) -> np.ndarray:
    """Float colours in [0, 1] -> uint8, clipped and rounded."""
    return np.clip(np.rint(np.asarray(c) * 255.0), 0, 255).astype(np.uint8)


# ---- the scene ----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Scene:
    """A renderable world.

    Attributes
    ----------
    primitives : tuple of Primitive in the ENU map frame (may be empty for a point scene).
    actor_parts : tuple of Primitive in the actor body frame (x forward, z up, feet at 0).
    extent_lo_m, extent_hi_m : (2,) xy corners of the mapped area (the ground cloud covers
        it; the rendered ground plane extends beyond).
    route_enu_m : (K, 3) waypoints of the default actor route (corners are rounded by the
        track).
    points : RgbCloud | None, a point-only scene (from a file); rendered by splatting.
    seed : int the scene was generated with (-1 for a file).
    """

    primitives: tuple[Primitive, ...]
    actor_parts: tuple[Primitive, ...]
    extent_lo_m: np.ndarray
    extent_hi_m: np.ndarray
    route_enu_m: np.ndarray
    points: RgbCloud | None = None
    seed: int = -1


# Default route (paper: a 60 s walk past snow piles and brick walls). xy waypoints, metres.
DEFAULT_ROUTE_XY = np.array(
    [[-24.0, -12.0], [-6.0, -12.0], [6.0, -4.0], [6.0, 10.0], [-8.0, 14.0], [-20.0, 6.0]]
)
DEFAULT_EXTENT_LO = np.array([-32.0, -24.0])
DEFAULT_EXTENT_HI = np.array([20.0, 26.0])


def _dist_to_polyline(p_xy: np.ndarray, poly: np.ndarray) -> float:
    a, b = poly[:-1], poly[1:]
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p_xy - a, ab) / np.einsum("ij,ij->i", ab, ab), 0, 1)
    return float(np.min(np.linalg.norm(a + t[:, None] * ab - p_xy, axis=1)))


def _push_clear(p_xy: np.ndarray, radius: float, poly: np.ndarray, clearance: float) -> np.ndarray:
    """Move a footprint centre away from the route until its edge clears it."""
    p = p_xy.astype(np.float64).copy()
    for _ in range(40):
        d = _dist_to_polyline(p, poly)
        if d >= radius + clearance:
            break
        # step away along the gradient of the distance (numerical)
        ex, ey = np.array([1e-3, 0.0]), np.array([0.0, 1e-3])
        g = np.array(
            [
                _dist_to_polyline(p + ex, poly) - _dist_to_polyline(p - ex, poly),
                _dist_to_polyline(p + ey, poly) - _dist_to_polyline(p - ey, poly),
            ]
        )
        g = g / max(np.linalg.norm(g), 1e-9)
        p += g * (radius + clearance - d + 0.05)
    return p


SCENE_KINDS: tuple[str, ...] = ("snow", "mixed")
# Stress tests for the detection-aware planner, made by ``generate_scene`` too but kept out
# of the detector's training (``sim.eval.detector.default_kinds`` uses ``SCENE_KINDS``):
# "camouflage" puts the actor on ground of its own colour (``generate_camouflage_scene``).
STRESS_SCENE_KINDS: tuple[str, ...] = ("camouflage",)
ALL_SCENE_KINDS: tuple[str, ...] = SCENE_KINDS + STRESS_SCENE_KINDS
# Seeds for choosing anything (score variants, parameters) and seeds held out from every
# choice: results on HELD_OUT_SEEDS are reported, never tuned on.
TRAIN_SEEDS = range(0, 1000)
HELD_OUT_SEEDS = range(1000, 2000)

GROUND_MATERIALS: tuple[Material, ...] = (
    Material.SNOW_GROUND,
    Material.SOIL,
    Material.GRASS,
    Material.ASPHALT,
    Material.GRAVEL,
    Material.CONCRETE,
    Material.ICE,
)
WALL_MATERIALS: tuple[Material, ...] = (Material.BRICK, Material.CONCRETE)


def generate_scene(seed: int = 0, kind: str = "snow") -> Scene:
    """The scene of ``kind`` (``SCENE_KINDS``), deterministic from ``seed``: ``"snow"`` is
    the paper's snowy setting (below), ``"mixed"`` the varied grounds, walls, hedges,
    fences and outfits of ``generate_mixed_scene``, ``"camouflage"`` the stress test of
    ``generate_camouflage_scene``."""
    if kind == "mixed":
        return generate_mixed_scene(seed)
    if kind == "camouflage":
        return generate_camouflage_scene(seed)
    if kind != "snow":
        raise SceneError(f"unknown scene kind {kind!r}; expected one of {ALL_SCENE_KINDS}")
    return _generate_snow_scene(seed)


def _generate_snow_scene(seed: int = 0) -> Scene:
    """The paper's snowy setting, deterministic from ``seed``.

    Layout (ENU metres; jittered by the seed, objects pushed clear of the route):
    the route runs east along y = -12, north-east, north along x = 6, west-north-west and
    south-west. Along each leg a brick wall or the brick house stands on one side (white
    actor on red brick: easy) and snow piles on the other and ahead of the turns (white on
    white: hard), with dark spruce trees near the last leg and grey rocks scattered.
    """
    rng = np.random.default_rng(seed)
    route = DEFAULT_ROUTE_XY
    prims: list[Primitive] = [
        Primitive(Kind.PLANE, Material.SNOW_GROUND, np.zeros(3), size_m=np.zeros(3), name="ground")
    ]

    def jit(s: float) -> np.ndarray:
        return rng.uniform(-s, s, 2)

    # Brick walls: (start xy, end xy, height); kept parallel to their leg, ~3.5 m from it.
    walls = [
        ((-22.0, -8.5), (-11.0, -8.5), 2.7),  # north of the first (eastward) leg
        ((-12.0, 17.8), (3.0, 17.8), 2.8),  # north of the west-north-west leg
        ((-27.5, -2.0), (-27.5, 9.0), 2.6),  # west of the last leg's end
        ((10.0, -13.0), (14.0, -7.0), 2.5),  # beyond the snow piles south-east of leg 2
    ]
    for i, (a, b, h) in enumerate(walls):
        a = np.asarray(a) + jit(0.3)
        b = np.asarray(b) + jit(0.3)
        h = h * rng.uniform(0.92, 1.08)
        mid = 0.5 * (a + b)
        d = b - a
        length = float(np.linalg.norm(d))
        prims.append(
            Primitive(
                Kind.BOX,
                Material.BRICK,
                np.array([mid[0], mid[1], h / 2]),
                _rot_z(float(np.arctan2(d[1], d[0]))),
                np.array([length / 2, 0.2, h / 2]),
                tint=float(rng.uniform(-1, 1)),
                name=f"wall{i}",
            )
        )
    # The brick house in the centre (body + gable roof as a 45-degree rolled box).
    hc = np.array([-2.0, 1.0]) + jit(0.3)
    hl, hw, hh = 8.0 * rng.uniform(0.95, 1.05), 6.0, 3.2 * rng.uniform(0.95, 1.05)
    yaw_h = float(rng.uniform(-0.05, 0.05))
    Rh = _rot_z(yaw_h)
    prims.append(
        Primitive(
            Kind.BOX,
            Material.BRICK,
            np.array([hc[0], hc[1], hh / 2]),
            Rh,
            np.array([hl / 2, hw / 2, hh / 2]),
            tint=float(rng.uniform(-1, 1)),
            name="house",
        )
    )
    eave = 0.35
    half_side = (hw / 2 + eave) / np.sqrt(2.0)
    prims.append(
        Primitive(
            Kind.BOX,
            Material.ROOF,
            np.array([hc[0], hc[1], hh]),
            Rh @ _rot_x(np.pi / 4),
            np.array([hl / 2 - 0.01, half_side, half_side]),
            name="roof",
        )
    )
    # Snow piles: (centre xy, radii a, b, height above ground); buried ellipsoids.
    piles = [
        ((-18.0, -16.5), 3.2, 2.6, 2.0),
        ((-10.5, -16.0), 3.0, 2.4, 1.8),
        ((0.5, -14.5), 3.6, 3.0, 2.4),  # ahead of the first turn
        ((7.5, -11.0), 2.6, 2.4, 1.9),
        ((11.0, -4.5), 3.0, 2.6, 2.2),
        ((11.0, 2.5), 3.0, 2.8, 2.1),
        ((10.5, 9.0), 2.8, 2.6, 2.0),
        ((7.0, 18.0), 3.4, 2.8, 2.3),  # ahead of the third turn
        ((-3.0, 8.5), 2.6, 2.0, 1.7),
        ((-13.0, 6.5), 2.8, 2.4, 1.9),
        ((-17.0, 1.5), 3.0, 2.6, 2.0),
        ((-25.0, 1.0), 2.4, 2.2, 1.8),
    ]
    for i, (c, ra, rb, hgt) in enumerate(piles):
        ra *= rng.uniform(0.85, 1.15)
        rb *= rng.uniform(0.85, 1.15)
        hgt *= rng.uniform(0.85, 1.15)
        bury = rng.uniform(0.3, 0.7)
        cz = -bury
        cc = hgt + bury
        # ground footprint radius of the buried ellipsoid
        foot = max(ra, rb) * np.sqrt(max(1 - (bury / cc) ** 2, 0.0))
        cxy = _push_clear(np.asarray(c) + jit(0.8), foot, route, 1.3)
        prims.append(
            Primitive(
                Kind.ELLIPSOID,
                Material.SNOW_PILE,
                np.array([cxy[0], cxy[1], cz]),
                _rot_z(float(rng.uniform(0, np.pi))),
                np.array([ra, rb, cc]),
                tint=float(rng.uniform(-1, 1)),
                name=f"pile{i}",
            )
        )
    # Spruce trees: trunk cylinder + dark green cone.
    trees = [
        (-19.0, 14.5),
        (-22.5, 11.5),
        (-15.0, 18.0),
        (-26.0, 14.0),
        (15.5, 12.5),
        (-28.0, -14.0),
        (16.0, -16.0),
    ]
    n_extra = int(rng.integers(0, 3))
    for _ in range(n_extra):
        trees.append(tuple(rng.uniform(DEFAULT_EXTENT_LO + 3, DEFAULT_EXTENT_HI - 3)))
    for i, t in enumerate(trees):
        crown_r = rng.uniform(1.3, 1.9)
        cxy = _push_clear(np.asarray(t, float) + jit(0.7), crown_r, route, 1.5)
        trunk_h = rng.uniform(1.6, 2.2)
        crown_h = rng.uniform(3.5, 5.0)
        tint = float(rng.uniform(-1, 1))
        prims.append(
            Primitive(
                Kind.CYLINDER,
                Material.BARK,
                np.array([cxy[0], cxy[1], 0.0]),
                size_m=np.array([0.22, 0.22, trunk_h]),
                tint=tint,
                name=f"trunk{i}",
            )
        )
        prims.append(
            Primitive(
                Kind.CONE,
                Material.FOLIAGE,
                np.array([cxy[0], cxy[1], trunk_h * 0.6]),
                size_m=np.array([crown_r, crown_r, crown_h]),
                tint=tint,
                name=f"crown{i}",
            )
        )
    # Rocks: grey ellipsoids, half buried.
    n_rocks = 6 + int(rng.integers(0, 4))
    for i in range(n_rocks):
        r = rng.uniform(0.35, 0.9, 3) * np.array([1.0, 0.8, 0.6])
        cxy = _push_clear(
            rng.uniform(DEFAULT_EXTENT_LO + 2, DEFAULT_EXTENT_HI - 2), r[0], route, 1.0
        )
        prims.append(
            Primitive(
                Kind.ELLIPSOID,
                Material.ROCK,
                np.array([cxy[0], cxy[1], -0.3 * r[2]]),
                _rot_z(float(rng.uniform(0, np.pi))),
                r,
                tint=float(rng.uniform(-1, 1)),
                name=f"rock{i}",
            )
        )
    from .actor import actor_parts  # local import: actor builds on the primitives above

    route3 = np.column_stack([route, np.zeros(len(route))])
    return Scene(
        tuple(prims),
        actor_parts(),
        DEFAULT_EXTENT_LO.copy(),
        DEFAULT_EXTENT_HI.copy(),
        route3,
        None,
        int(seed),
    )


def _leg_frame(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """(mid (2,), unit direction (2,), length, left normal (2,)) of a route leg."""
    d = b - a
    length = float(np.linalg.norm(d))
    u = d / length
    return 0.5 * (a + b), u, length, np.array([-u[1], u[0]])


def _trees(
    rng: np.random.Generator,
    n: int,
    lo: np.ndarray,
    hi: np.ndarray,
    route: np.ndarray,
    clearance_m: float,
) -> list[Primitive]:
    """``n`` trees (a bark trunk under a foliage cone) at random in the extent, each crown
    pushed ``clearance_m`` clear of the route."""
    out: list[Primitive] = []
    for i in range(n):
        crown_r = rng.uniform(1.3, 1.9)
        cxy = _push_clear(rng.uniform(lo + 3, hi - 3), crown_r, route, clearance_m)
        trunk_h = rng.uniform(1.6, 2.2)
        tint = float(rng.uniform(-1, 1))
        out.append(
            Primitive(
                Kind.CYLINDER,
                Material.BARK,
                np.array([cxy[0], cxy[1], 0.0]),
                size_m=np.array([0.22, 0.22, trunk_h]),
                tint=tint,
                name=f"trunk{i}",
            )
        )
        out.append(
            Primitive(
                Kind.CONE,
                Material.FOLIAGE,
                np.array([cxy[0], cxy[1], trunk_h * 0.6]),
                size_m=np.array([crown_r, crown_r, rng.uniform(3.5, 5.0)]),
                tint=tint,
                name=f"crown{i}",
            )
        )
    return out


def _rocks(
    rng: np.random.Generator,
    n: int,
    lo: np.ndarray,
    hi: np.ndarray,
    route: np.ndarray,
    clearance_m: float,
) -> list[Primitive]:
    """``n`` half-buried rock ellipsoids at random in the extent, ``clearance_m`` clear of
    the route."""
    out: list[Primitive] = []
    for i in range(n):
        r = rng.uniform(0.35, 0.9, 3) * np.array([1.0, 0.8, 0.6])
        cxy = _push_clear(rng.uniform(lo + 2, hi - 2), r[0], route, clearance_m)
        out.append(
            Primitive(
                Kind.ELLIPSOID,
                Material.ROCK,
                np.array([cxy[0], cxy[1], -0.3 * r[2]]),
                _rot_z(float(rng.uniform(0, np.pi))),
                r,
                tint=float(rng.uniform(-1, 1)),
                name=f"rock{i}",
            )
        )
    return out


def generate_mixed_scene(seed: int) -> Scene:
    """A scene where the background right behind the actor decides: the default route
    over ground patches of different materials whose boundaries run along the legs
    (the actor walks along, or close to, a border between two ground types), walls,
    hedges and board fences beside the legs, the brick or concrete house, a few trees and
    rocks, snow piles on snowy ground, and an outfit for the actor (``sim.actor.OUTFITS``).

    Deterministic from ``seed``. Ground patches are thin boxes (tops 1-4 cm above z = 0,
    each higher than the previous so overlaps are resolved, never coplanar); every solid
    keeps the route's clearance (the actor's body column never enters one).
    """
    from .actor import OUTFITS, actor_parts

    rng = np.random.default_rng([seed, 31])
    route = DEFAULT_ROUTE_XY
    lo, hi = DEFAULT_EXTENT_LO, DEFAULT_EXTENT_HI

    def pick(options: Sequence[Material], avoid: Sequence[Material] = ()) -> Material:
        opts = [m for m in options if m not in avoid]
        return opts[int(rng.integers(len(opts)))]

    base = pick(GROUND_MATERIALS)
    prims: list[Primitive] = [
        Primitive(Kind.PLANE, base, np.zeros(3), size_m=np.zeros(3), name="ground")
    ]
    top = 0.01
    # ground patches: one per leg, a strip on one side whose edge runs along the leg
    for i in range(len(route) - 1):
        a, b = route[i], route[i + 1]
        mid, u, length, nrm = _leg_frame(a, b)
        side = float(rng.choice([-1.0, 1.0]))
        edge = float(rng.uniform(-1.2, 1.2))  # the border's offset from the walking line
        width = float(rng.uniform(5.0, 10.0))
        centre = mid + nrm * (edge + side * width / 2)
        half_len = length / 2 + float(rng.uniform(1.0, 4.0))
        top += 0.004
        prims.append(
            Primitive(
                Kind.BOX,
                pick(GROUND_MATERIALS, (base,)),
                np.array([centre[0], centre[1], (top - 0.02) / 2]),
                _rot_z(float(np.arctan2(u[1], u[0]))),
                np.array([half_len, width / 2, (top + 0.02) / 2]),
                tint=float(rng.uniform(-1, 1)),
                name=f"patch{i}",
            )
        )
    for j in range(int(rng.integers(2, 5))):  # loose patches (a pond, a lawn, a car park)
        c = rng.uniform(lo + 4, hi - 4)
        half = rng.uniform(2.0, 6.0, 2)
        top += 0.004
        prims.append(
            Primitive(
                Kind.BOX,
                pick(GROUND_MATERIALS),
                np.array([c[0], c[1], (top - 0.02) / 2]),
                _rot_z(float(rng.uniform(0, np.pi))),
                np.array([half[0], half[1], (top + 0.02) / 2]),
                tint=float(rng.uniform(-1, 1)),
                name=f"lpatch{j}",
            )
        )
    # a structure beside each leg: a wall, a hedge or a board fence, 2.3-4 m from the line
    for i in range(len(route) - 1):
        a, b = route[i], route[i + 1]
        mid, u, length, nrm = _leg_frame(a, b)
        kind_i = int(rng.integers(3))
        side = float(rng.choice([-1.0, 1.0]))
        off = float(rng.uniform(2.3, 4.0))
        frac = float(rng.uniform(0.4, 0.8))
        shift = float(rng.uniform(-0.5, 0.5)) * (1 - frac) * length
        if kind_i == 0:
            mat, thick, h = pick(WALL_MATERIALS), 0.2, float(rng.uniform(2.2, 3.0))
        elif kind_i == 1:
            mat, thick, h = (
                Material.FOLIAGE,
                float(rng.uniform(0.35, 0.5)),
                float(rng.uniform(1.3, 2.0)),
            )
        else:
            mat, thick, h = Material.WOOD, 0.04, float(rng.uniform(1.2, 1.8))
        c = mid + u * shift + nrm * side * (off + thick)
        ends = c[None, :] + np.linspace(-1, 1, 21)[:, None] * (frac * length / 2) * u[None, :]
        if min(_dist_to_polyline(e, route) for e in ends) < 1.5 + thick:
            continue  # it would reach another leg near a corner
        prims.append(
            Primitive(
                Kind.BOX,
                mat,
                np.array([c[0], c[1], h / 2]),
                _rot_z(float(np.arctan2(u[1], u[0]))),
                np.array([frac * length / 2, thick, h / 2]),
                tint=float(rng.uniform(-1, 1)),
                name=f"{('wall', 'hedge', 'fence')[kind_i]}{i}",
            )
        )
    # the house in the middle of the loop
    hc = np.array([-2.0, 1.0]) + rng.uniform(-0.3, 0.3, 2)
    hl, hw, hh = 8.0, 6.0, 3.2 * rng.uniform(0.95, 1.05)
    Rh = _rot_z(float(rng.uniform(-0.05, 0.05)))
    prims.append(
        Primitive(
            Kind.BOX,
            pick(WALL_MATERIALS),
            np.array([hc[0], hc[1], hh / 2]),
            Rh,
            np.array([hl / 2, hw / 2, hh / 2]),
            tint=float(rng.uniform(-1, 1)),
            name="house",
        )
    )
    half_side = (hw / 2 + 0.35) / np.sqrt(2.0)
    prims.append(
        Primitive(
            Kind.BOX,
            Material.ROOF,
            np.array([hc[0], hc[1], hh]),
            Rh @ _rot_x(np.pi / 4),
            np.array([hl / 2 - 0.01, half_side, half_side]),
            name="roof",
        )
    )
    prims += _trees(rng, int(rng.integers(3, 7)), lo, hi, route, 1.5)
    prims += _rocks(rng, int(rng.integers(3, 7)), lo, hi, route, 1.0)
    if base == Material.SNOW_GROUND:
        for i in range(int(rng.integers(3, 7))):  # snow piles
            ra, rb, hgt = rng.uniform(2.2, 3.4), rng.uniform(2.0, 3.0), rng.uniform(1.6, 2.4)
            bury = rng.uniform(0.3, 0.7)
            foot = max(ra, rb) * np.sqrt(max(1 - (bury / (hgt + bury)) ** 2, 0.0))
            cxy = _push_clear(rng.uniform(lo + 3, hi - 3), foot, route, 1.3)
            prims.append(
                Primitive(
                    Kind.ELLIPSOID,
                    Material.SNOW_PILE,
                    np.array([cxy[0], cxy[1], -bury]),
                    _rot_z(float(rng.uniform(0, np.pi))),
                    np.array([ra, rb, hgt + bury]),
                    tint=float(rng.uniform(-1, 1)),
                    name=f"pile{i}",
                )
            )
    outfit = OUTFITS[int(rng.integers(len(OUTFITS)))]
    route3 = np.column_stack([route, np.zeros(len(route))])
    return Scene(tuple(prims), actor_parts(outfit), lo.copy(), hi.copy(), route3, None, int(seed))


# outfit -> the ground it blends into (a path of the outfit's colour; the two-colour
# outfit's red jacket on a running track)
CAMOUFLAGE_GROUND: dict[str, Material] = {
    "white": Material.SNOW_GROUND,
    "black": Material.TARMAC,
    "red": Material.TARTAN,
    "blue": Material.COURT,
    "two_colour": Material.TARTAN,
}


def _rgb_distance(a: Material, b: Material) -> float:
    return float(np.linalg.norm(np.subtract(_BASE[a], _BASE[b])))


def generate_camouflage_scene(seed: int) -> Scene:
    """A scene where the view from behind the walking actor is poor and a side view is
    good: every leg of the default route runs down the middle of a path 5-10 m wide whose
    surface has the colour of the actor's outfit (snow for white, tarmac for black, a
    running track for red or the two-colour outfit, a court for blue), over a base
    ground that contrasts with it; along one side of each leg (the side drawn per leg),
    2.3-3.5 m from the walking line, stands a long wall, hedge or fence in the material
    that contrasts most with the outfit, so that the camera on the other side sees the
    actor against it. A few trees and rocks stand away from the route.

    Filmed from behind, the actor is seen against its own colour up the path; that is
    what a plain chase films. Deterministic from ``seed``; solids keep the route's
    clearance as in ``generate_mixed_scene``.
    """
    from .actor import OUTFIT_MATERIALS, OUTFITS, actor_parts

    rng = np.random.default_rng([seed, 47])
    route = DEFAULT_ROUTE_XY
    lo, hi = DEFAULT_EXTENT_LO, DEFAULT_EXTENT_HI
    outfit = OUTFITS[int(rng.integers(len(OUTFITS)))]
    cloth = OUTFIT_MATERIALS[outfit][0]
    path_mat = CAMOUFLAGE_GROUND[outfit]
    far = sorted(GROUND_MATERIALS, key=lambda m: -_rgb_distance(m, cloth))
    base = far[int(rng.integers(2))]
    prims: list[Primitive] = [
        Primitive(Kind.PLANE, base, np.zeros(3), size_m=np.zeros(3), name="ground")
    ]
    # the structure beside each leg: of the wall, hedge and fence materials, the one
    # farthest in colour from the outfit (a random one of the two farthest)
    structures = {
        Material.BRICK: (0.2, (2.2, 3.0)),
        Material.CONCRETE: (0.2, (2.2, 3.0)),
        Material.FOLIAGE: (0.45, (1.8, 2.4)),
        Material.WOOD: (0.04, (1.6, 2.0)),
    }
    contrast = sorted(structures, key=lambda m: -_rgb_distance(m, cloth))[:2]
    top = 0.01
    for i in range(len(route) - 1):
        a, b = route[i], route[i + 1]
        mid, u, length, nrm = _leg_frame(a, b)
        half_w = float(rng.uniform(2.5, 5.0))
        half_len = length / 2 + float(rng.uniform(2.0, 4.0))
        top += 0.004
        prims.append(
            Primitive(
                Kind.BOX,
                path_mat,
                np.array([mid[0], mid[1], (top - 0.02) / 2]),
                _rot_z(float(np.arctan2(u[1], u[0]))),
                np.array([half_len, half_w, (top + 0.02) / 2]),
                tint=float(rng.uniform(-0.5, 0.5)),
                name=f"path{i}",
            )
        )
    for i in range(len(route) - 1):
        a, b = route[i], route[i + 1]
        mid, u, length, nrm = _leg_frame(a, b)
        mat = contrast[int(rng.integers(2))]
        thick, (h_lo, h_hi) = structures[mat]
        h = float(rng.uniform(h_lo, h_hi))
        side = float(rng.choice([-1.0, 1.0]))
        off = float(rng.uniform(2.3, 3.5))
        c = mid + nrm * side * (off + thick)
        # as long as the leg allows without reaching another leg near a corner
        for frac in (0.95, 0.85, 0.75, 0.65, 0.5):
            ends = c[None, :] + np.linspace(-1, 1, 21)[:, None] * (frac * length / 2) * u[None, :]
            if min(_dist_to_polyline(e, route) for e in ends) >= 1.5 + thick:
                break
        else:
            continue
        prims.append(
            Primitive(
                Kind.BOX,
                mat,
                np.array([c[0], c[1], h / 2]),
                _rot_z(float(np.arctan2(u[1], u[0]))),
                np.array([frac * length / 2, thick, h / 2]),
                tint=float(rng.uniform(-1, 1)),
                name=f"side{i}",
            )
        )
    # a few trees and rocks, away from the route
    prims += _trees(rng, int(rng.integers(2, 5)), lo, hi, route, 6.0)
    prims += _rocks(rng, int(rng.integers(2, 5)), lo, hi, route, 6.0)
    route3 = np.column_stack([route, np.zeros(len(route))])
    return Scene(tuple(prims), actor_parts(outfit), lo.copy(), hi.copy(), route3, None, int(seed))


# ---- surface sampling -----------------------------------------------------------------------


def _sample_local(
    prim: Primitive, n: int, rng: np.random.Generator, extent: tuple[np.ndarray, np.ndarray] | None
) -> np.ndarray:
    """N points uniform by area on the primitive's surface, local frame (n, 3)."""
    s = prim.size_m
    if prim.kind == Kind.PLANE:
        if extent is None:
            raise SceneError("sampling a plane needs the scene extent")
        lo, hi = extent
        xy = rng.uniform(lo, hi, size=(n, 2))
        return np.column_stack([xy, np.zeros(n)])
    if prim.kind == Kind.ELLIPSOID:
        out = np.empty((0, 3))
        a, b, c = s
        gmax = max(a * b, a * c, b * c)
        while len(out) < n:
            m = 2 * (n - len(out)) + 16
            u = rng.normal(size=(m, 3))
            u /= np.linalg.norm(u, axis=1, keepdims=True)
            g = np.sqrt((b * c * u[:, 0]) ** 2 + (a * c * u[:, 1]) ** 2 + (a * b * u[:, 2]) ** 2)
            keep = rng.uniform(0, gmax, m) < g
            out = np.concatenate([out, u[keep] * s])
        return out[:n]
    if prim.kind == Kind.BOX:
        hx, hy, hz = s
        areas = np.array([hy * hz, hy * hz, hx * hz, hx * hz, hx * hy, hx * hy])
        face = rng.choice(6, size=n, p=areas / areas.sum())
        p = rng.uniform(-1, 1, size=(n, 3)) * s
        ax = face // 2
        sign = np.where(face % 2 == 0, -1.0, 1.0)
        p[np.arange(n), ax] = sign * s[ax]
        return p
    r, h = s[0], s[2]
    if prim.kind == Kind.CYLINDER:
        a_side, a_cap = 2 * np.pi * r * h, np.pi * r * r
        part = rng.choice(3, size=n, p=np.array([a_side, a_cap, a_cap]) / (a_side + 2 * a_cap))
        th = rng.uniform(0, 2 * np.pi, n)
        rad = np.where(part == 0, r, r * np.sqrt(rng.uniform(0, 1, n)))
        z = np.where(part == 0, rng.uniform(0, h, n), np.where(part == 1, 0.0, h))
        return np.column_stack([rad * np.cos(th), rad * np.sin(th), z])
    slant = np.hypot(r, h)
    a_side, a_cap = np.pi * r * slant, np.pi * r * r
    part = rng.choice(2, size=n, p=np.array([a_side, a_cap]) / (a_side + a_cap))
    th = rng.uniform(0, 2 * np.pi, n)
    q = np.sqrt(rng.uniform(0, 1, n))
    rad = r * q
    z = np.where(part == 0, h * (1 - q), 0.0)
    return np.column_stack([rad * np.cos(th), rad * np.sin(th), z])


def _overlaps(a: Primitive, b: Primitive) -> bool:
    ca, ra = a.bounding_sphere()
    cb, rb = b.bounding_sphere()
    if not (np.isfinite(ra) and np.isfinite(rb)):
        return True
    return float(np.linalg.norm(ca - cb)) < ra + rb


def _visible_mask(
    i: int, prims: tuple[Primitive, ...], p_parent: np.ndarray, ground_z: float | None
) -> np.ndarray:
    """Points of primitive i not buried in another primitive (nor under the ground)."""
    keep = np.ones(len(p_parent), bool)
    if ground_z is not None and prims[i].kind != Kind.PLANE:
        keep &= p_parent[:, 2] > ground_z + 2e-3
    for j, other in enumerate(prims):
        if j == i or not np.any(keep):
            continue
        if other.kind == Kind.PLANE or not _overlaps(prims[i], other):
            continue
        lo, hi = other.aabb()
        cand = keep & np.all((p_parent >= lo) & (p_parent <= hi), axis=1)
        if np.any(cand):
            idx = np.nonzero(cand)[0]
            keep[idx[other.inside(p_parent[idx])]] = False
    return keep


def sample_surface(
    prims: tuple[Primitive, ...],
    n_points: int,
    rng: np.random.Generator,
    *,
    extent: tuple[np.ndarray, np.ndarray] | None = None,
    ground_z: float | None = 0.0,
    shade_dir: np.ndarray | None = SUN_DIR_ENU,
) -> RgbCloud:
    """A coloured cloud of exactly ``n_points`` uniform by visible area.

    Parameters
    ----------
    prims : primitives in one parent frame.
    n_points : number of points (>= 1).
    rng : the generator (the only source of randomness).
    extent : (lo (2,), hi (2,)) xy rectangle for PLANE primitives.
    ground_z : points of non-plane primitives at or below this height are dropped (their
        bottoms rest on the ground); None keeps them.
    shade_dir : sun direction baked into the colours with :func:`lambert`; None bakes the
        sun term's mean over headings (a body that turns, e.g. the actor).

    Returns
    -------
    RgbCloud in the parent frame. Points buried inside another primitive are removed.
    """
    if n_points < 1:
        raise SceneError(f"n_points must be >= 1, got {n_points}")
    areas = []
    for p in prims:
        if p.kind == Kind.PLANE:
            if extent is None:
                raise SceneError("a plane primitive needs the extent to sample")
            areas.append(float(np.prod(np.asarray(extent[1]) - np.asarray(extent[0]))))
        else:
            areas.append(p.area_m2())
    area = np.array(areas)
    # pass 1: estimate each primitive's visible (unburied) fraction
    frac = np.empty(len(prims))
    for i, p in enumerate(prims):
        m = 600
        pts = rmul(_sample_local(p, m, rng, extent), p.R.T) + p.center_m
        frac[i] = max(_visible_mask(i, prims, pts, ground_z).mean(), 0.0)
    vis = area * frac
    if vis.sum() <= 0:
        raise SceneError("no visible surface to sample")
    factor = 1.1
    for _ in range(5):
        xyz_parts, rgb_parts = [], []
        for i, p in enumerate(prims):
            if frac[i] <= 0:
                continue
            want = n_points * vis[i] / vis.sum()
            m = int(np.ceil(factor * want / frac[i])) + 8
            pl = _sample_local(p, m, rng, extent)
            pw = rmul(pl, p.R.T) + p.center_m
            keep = _visible_mask(i, prims, pw, ground_z)
            pl, pw = pl[keep], pw[keep]
            if len(pw) == 0:
                continue
            nl = normal_local(p, pl.astype(np.float32))
            nw = rmul(nl, p.R.T)
            spacing = np.full(len(pw), np.sqrt(vis.sum() / n_points), np.float32)
            col = albedo(
                p.material, pw.astype(np.float32), nw, spacing, p.tint, pl.astype(np.float32)
            )
            col = col * lambert(nw, shade_dir)[:, None]
            xyz_parts.append(pw.astype(np.float32))
            rgb_parts.append(to_rgb8(col))
        xyz = np.concatenate(xyz_parts)
        rgb = np.concatenate(rgb_parts)
        if len(xyz) >= n_points:
            pick = np.sort(rng.choice(len(xyz), size=n_points, replace=False))
            return RgbCloud(xyz[pick], rgb[pick])
        factor *= 1.3 * n_points / max(len(xyz), 1)
    raise SceneError(f"could not sample {n_points} visible points")  # pragma: no cover
