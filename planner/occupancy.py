"""Obstacle clearance against the map cloud: a voxel set of "too close" cells.

The paper leaves collision safety to future work; this is a basic, conservative check that
the planner uses to keep its viewpoints, and the straight steps between them, away from the
map's points. It knows only the map: space without map points counts as free.

What it is
----------
The map points are binned into cubic cells of edge ``voxel_m`` on a grid anchored at the
ENU origin (cell ``floor(p / voxel_m)``), and the bounding box of the points in each
occupied cell is kept. A map cloud samples surfaces only, so the inside of a house or a
snow pile holds no points: every cell *below* an occupied cell of its vertical column,
down to the column's lowest occupied cell, is made solid too (its box is the whole cube).
Space under a roof, a tree crown or an overhang therefore counts as obstacle: conservative
for a filming drone, and the inside of a building cannot pass for free space. These
occupied and filled cells are the *solid* cells. A cell is *blocked* when the distance between its cube and the
bounding box of some occupied cell is at most ``clearance_m``. The blocked cells are stored
as sorted packed int64 keys (a hashed voxel set: memory follows the map's surface, not its
bounding volume) and looked up with ``np.searchsorted``.

Guarantees (d(q) = distance from q to the nearest map point, s = ``voxel_m``)
--------------------------------------------------------------------------------
- ``points_clear`` never accepts a point with d(q) <= ``clearance_m`` (every map point lies in
  its cell's bounding box, and q in its cell).
- It rejects a point only if d(q) <= ``clearance_m`` + sqrt(3) s (q's cube) + the diagonal of
  the nearest occupied cell's point box (<= sqrt(3) s; about the point spacing along a dense
  surface). At s = 0.5 m that is at most 1.73 m beyond the clearance, usually much less.
- ``segments_clear`` samples each segment at spacing <= s / 2 (both ends included), so an
  accepted segment keeps d >= ``clearance_m`` - s / 4 everywhere. With
  ``skip_blocked_start`` (the vehicle's own position, already too close) the leading
  blocked samples are tolerated as long as they stay out of solid cells other than the
  start's own cell: the segment may leave the margin but not pass through the obstacle.
- The ground: its points lie near z = 0 and their cells' point boxes are flat, so a
  viewpoint at ``min_altitude_m`` (1.5 m) or higher is not rejected because of the ground as
  long as ``clearance_m`` < 1.5 m minus the ground's height there (1.0 m leaves 0.5 m for
  snow speckle and the rounding of the grid). Snow piles, rocks and walls are obstacles like
  any other map point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from .errors import InputError

__all__ = ["OccupancyGrid", "points_clear", "prepare_occupancy", "segments_clear"]

_BITS = 21
_HALF = 1 << (_BITS - 1)  # cell index offset: keys hold floor(p / voxel) + _HALF in [0, 2^21)
_LIMIT = 1 << _BITS


@dataclass(frozen=True, slots=True)
class OccupancyGrid:
    """Blocked cells of a map (built by ``prepare_occupancy``).

    Attributes
    ----------
    voxel_m : cell edge, metres (grid anchored at the ENU origin).
    clearance_m : the clearance the blocked set was dilated by, metres.
    keys : (K,) int64, sorted packed keys of the blocked cells (read-only).
    solid_keys : (S,) int64, sorted packed keys of the solid cells (occupied or filled below
        an occupied cell; a subset of ``keys``; read-only).
    n_points : number of map points it was built from.
    n_occupied : number of cells holding map points.
    """

    voxel_m: float
    clearance_m: float
    keys: np.ndarray
    solid_keys: np.ndarray
    n_points: int
    n_occupied: int

    @property
    def n_blocked(self) -> int:
        return int(self.keys.shape[0])


def _cell_indices(xyz: np.ndarray, voxel_m: float) -> np.ndarray:
    """(M, 3) int64 cell indices (offset by 2^20) of ``xyz`` (M, 3) float64."""
    return np.floor(xyz / voxel_m).astype(np.int64) + _HALF


def _pack(cells: np.ndarray) -> np.ndarray:
    return (cells[:, 0] << (2 * _BITS)) | (cells[:, 1] << _BITS) | cells[:, 2]


@njit(cache=True, nogil=True, error_model="numpy")
def _blocked_keys(cells, lo, hi, voxel_m, clearance_m, reach, half):  # pragma: no cover - compiled
    """Packed keys (with repeats) of every cell whose cube lies within ``clearance_m`` of the
    point box [lo, hi] of an occupied cell ``cells[i]``; two passes (count, then fill)."""
    n = cells.shape[0]
    c2 = clearance_m * clearance_m
    out = np.empty(0, np.int64)
    for rep in range(2):
        count = 0
        for i in range(n):
            for dx in range(-reach, reach + 1):
                x0 = (cells[i, 0] - half + dx) * voxel_m  # cube's lower x, metres
                gx = max(0.0, x0 - hi[i, 0], lo[i, 0] - (x0 + voxel_m))
                gx2 = gx * gx
                if gx2 > c2:
                    continue
                for dy in range(-reach, reach + 1):
                    y0 = (cells[i, 1] - half + dy) * voxel_m
                    gy = max(0.0, y0 - hi[i, 1], lo[i, 1] - (y0 + voxel_m))
                    gxy2 = gx2 + gy * gy
                    if gxy2 > c2:
                        continue
                    for dz in range(-reach, reach + 1):
                        z0 = (cells[i, 2] - half + dz) * voxel_m
                        gz = max(0.0, z0 - hi[i, 2], lo[i, 2] - (z0 + voxel_m))
                        if gxy2 + gz * gz > c2:
                            continue
                        if rep == 1:
                            out[count] = (((cells[i, 0] + dx) << 42) | ((cells[i, 1] + dy) << 21)
                                          | (cells[i, 2] + dz))
                        count += 1
        if rep == 0:
            out = np.empty(count, np.int64)
    return out


@njit(cache=True, nogil=True)
def _fill_columns(cells):  # pragma: no cover - compiled
    """(S, 3) solid cells and (S,) bool "filled" from the occupied ``cells`` (n, 3), sorted by
    packed key (so by column, z ascending): each column's gaps between its lowest and
    highest occupied cell are filled."""
    n = cells.shape[0]
    total = 0
    for i in range(n):
        total += 1
        if i + 1 < n and cells[i + 1, 0] == cells[i, 0] and cells[i + 1, 1] == cells[i, 1]:
            total += cells[i + 1, 2] - cells[i, 2] - 1
    out = np.empty((total, 3), np.int64)
    filled = np.zeros(total, np.bool_)
    k = 0
    for i in range(n):
        out[k] = cells[i]
        k += 1
        if i + 1 < n and cells[i + 1, 0] == cells[i, 0] and cells[i + 1, 1] == cells[i, 1]:
            for z in range(cells[i, 2] + 1, cells[i + 1, 2]):
                out[k, 0] = cells[i, 0]
                out[k, 1] = cells[i, 1]
                out[k, 2] = z
                filled[k] = True
                k += 1
    return out, filled


def prepare_occupancy(xyz_enu_m: np.ndarray, clearance_m: float, voxel_m: float = 0.5) -> OccupancyGrid:
    """Build the blocked-cell set of a map (once per map).

    Parameters
    ----------
    xyz_enu_m : np.ndarray, shape (P, 3)
        Map points, ENU metres (an ``RgbCloud.xyz``).
    clearance_m : float
        Required distance from every map point, metres (> 0).
    voxel_m : float
        Cell edge, metres (> 0). Smaller is tighter (see the module docstring) and costs
        more memory and build time.

    Returns
    -------
    OccupancyGrid

    Raises
    ------
    InputError
        Bad shape, NaN/inf, non-positive sizes, or a map farther than 2^20 cells from the
        ENU origin.
    """
    pts = np.asarray(xyz_enu_m, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"occupancy points have shape {pts.shape}; expected (P, 3) ENU metres")
    if not (math.isfinite(clearance_m) and clearance_m > 0):
        raise InputError(f"clearance_m = {clearance_m}; expected a positive distance in metres")
    if not (math.isfinite(voxel_m) and voxel_m > 0):
        raise InputError(f"occupancy voxel_m = {voxel_m}; expected a positive distance in metres")
    if not np.all(np.isfinite(pts)):
        raise InputError("occupancy points contain NaN or inf")
    reach = int(math.ceil(clearance_m / voxel_m)) + 1
    if len(pts) == 0:
        keys = np.zeros(0, np.int64)
        keys.setflags(write=False)
        return OccupancyGrid(float(voxel_m), float(clearance_m), keys, keys, 0, 0)
    cells = _cell_indices(pts, voxel_m)
    if cells.min() - reach < 0 or cells.max() + reach >= _LIMIT:
        raise InputError(f"map extends beyond {_HALF * voxel_m:g} m from the ENU origin; "
                         f"the occupancy grid (voxel {voxel_m:g} m) cannot hold it")
    flat = _pack(cells)
    order = np.argsort(flat, kind="stable")
    flat_sorted = flat[order]
    starts = np.flatnonzero(np.r_[True, flat_sorted[1:] != flat_sorted[:-1]])
    p_sorted = pts[order]
    lo = np.minimum.reduceat(p_sorted, starts, axis=0)
    hi = np.maximum.reduceat(p_sorted, starts, axis=0)
    occ_cells = np.ascontiguousarray(cells[order][starts])
    solid, filled = _fill_columns(occ_cells)
    box_lo = np.empty((len(solid), 3))
    box_hi = np.empty((len(solid), 3))
    box_lo[~filled], box_hi[~filled] = lo, hi
    box_lo[filled] = (solid[filled] - _HALF) * voxel_m
    box_hi[filled] = box_lo[filled] + voxel_m
    raw = _blocked_keys(solid, box_lo, box_hi, float(voxel_m), float(clearance_m), reach, _HALF)
    keys = np.unique(raw)
    solid_keys = _pack(solid)  # sorted: occupied cells were, and fills keep the order
    for a in (keys, solid_keys):
        a.setflags(write=False)
    return OccupancyGrid(float(voxel_m), float(clearance_m), keys, solid_keys, len(pts), len(starts))


def _check_points(pts: np.ndarray, name: str) -> np.ndarray:
    p = np.asarray(pts, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"{name} has shape {p.shape}; expected (M, 3) ENU metres")
    if not np.all(np.isfinite(p)):
        raise InputError(f"{name} contains NaN or inf")
    return p


def _blocked(occ: OccupancyGrid, p: np.ndarray) -> np.ndarray:
    """(M,) bool: the cell of each row of ``p`` (M, 3) is blocked."""
    if occ.keys.shape[0] == 0 or p.shape[0] == 0:
        return np.zeros(p.shape[0], bool)
    cells = _cell_indices(p, occ.voxel_m)
    inside = np.all((cells >= 0) & (cells < _LIMIT), axis=1)  # beyond the grid: no map there
    key = _pack(np.where(inside[:, None], cells, 0))
    idx = np.searchsorted(occ.keys, key)
    np.minimum(idx, occ.keys.shape[0] - 1, out=idx)
    return inside & (occ.keys[idx] == key)


def points_clear(occ: OccupancyGrid, pts: np.ndarray) -> np.ndarray:
    """Which points keep the clearance (see the module docstring for the guarantees).

    Parameters
    ----------
    occ : OccupancyGrid
    pts : np.ndarray, shape (M, 3)
        Query positions, ENU metres.

    Returns
    -------
    np.ndarray, shape (M,), bool
        True where the point is clear of the map.
    """
    return ~_blocked(occ, _check_points(pts, "query points"))


def segments_clear(occ: OccupancyGrid, a: np.ndarray, b: np.ndarray, *,
                   skip_blocked_start: bool = False) -> np.ndarray:
    """Which straight segments a_j -> b_k keep the clearance, for every pair (j, k).

    Each segment is sampled at ``ceil(length / (voxel_m / 2)) + 1`` evenly spaced points,
    both ends included; it is clear when no sample lies in a blocked cell.

    Parameters
    ----------
    occ : OccupancyGrid
    a : np.ndarray, shape (n, 3)
        Segment starts, ENU metres.
    b : np.ndarray, shape (m, 3)
        Segment ends, ENU metres.
    skip_blocked_start : bool
        Tolerate blocked samples before the first clear one (a start already too close to
        the map, e.g. the vehicle's position: the segment may leave the obstacle's margin
        but not re-enter it, and its end must be clear).

    Returns
    -------
    np.ndarray, shape (n, m), bool
    """
    pa = _check_points(a, "segment starts")
    pb = _check_points(b, "segment ends")
    n, m = pa.shape[0], pb.shape[0]
    if n == 0 or m == 0 or occ.keys.shape[0] == 0:
        return np.ones((n, m), bool)
    return _segments_clear_kernel(occ.keys, occ.solid_keys, pa, pb, float(occ.voxel_m), _HALF, _LIMIT,
                                  bool(skip_blocked_start))


@njit(cache=True, nogil=True, error_model="numpy")
def _cell_key(x, y, z, voxel_m, half, limit):  # pragma: no cover - compiled
    """Packed key of the cell holding (x, y, z), or -1 outside the grid."""
    ix = np.int64(math.floor(x / voxel_m)) + half
    iy = np.int64(math.floor(y / voxel_m)) + half
    iz = np.int64(math.floor(z / voxel_m)) + half
    if ix < 0 or iy < 0 or iz < 0 or ix >= limit or iy >= limit or iz >= limit:
        return np.int64(-1)
    return (ix << 42) | (iy << 21) | iz


@njit(cache=True, nogil=True)
def _contains(keys, key):  # pragma: no cover - compiled
    if key < 0 or keys.shape[0] == 0:
        return False
    i = np.searchsorted(keys, key)
    return i < keys.shape[0] and keys[i] == key


@njit(cache=True, nogil=True, error_model="numpy")
def _segments_clear_kernel(keys, solid, a, b, voxel_m, half, limit, skip_blocked_start):  # pragma: no cover
    """(n, m) bool; sample k of segment (j, q) is a_j + (k / K) (b_q - a_j), k = 0..K,
    K = max(1, ceil(length / (voxel_m / 2))); stops at the first offending sample."""
    n, m = a.shape[0], b.shape[0]
    out = np.ones((n, m), np.bool_)
    step = 0.5 * voxel_m
    for j in range(n):
        for q in range(m):
            dx = b[q, 0] - a[j, 0]
            dy = b[q, 1] - a[j, 1]
            dz = b[q, 2] - a[j, 2]
            length = math.sqrt(dx * dx + dy * dy + dz * dz)
            kk = max(1, int(math.ceil(length / step)))
            seen_clear = not skip_blocked_start
            start_key = _cell_key(a[j, 0], a[j, 1], a[j, 2], voxel_m, half, limit)
            for k in range(kk + 1):
                t = k / kk
                key = _cell_key(a[j, 0] + t * dx, a[j, 1] + t * dy, a[j, 2] + t * dz, voxel_m, half, limit)
                if _contains(keys, key):
                    # a blocked start may cross the margin, not a solid cell (but its own)
                    if seen_clear or (key != start_key and _contains(solid, key)):
                        out[j, q] = False
                        break
                else:
                    seen_clear = True
            if not seen_clear:  # no clear sample at all, the end included
                out[j, q] = False
    return out
