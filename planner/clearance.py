"""Exact clearance field of a map: distance from a query to the map's points and filled cells.

The obstacle set
----------------
The map's points are binned into cubic cells of edge ``voxel_m`` on a grid whose origin is a
multiple of ``voxel_m`` (cell of p: ``floor((p - origin_enu_m) / voxel_m)``). A map samples
surfaces only, so in every vertical column of cells the cells strictly between the lowest and
the highest cell holding a point, that hold no point themselves, are *filled*: taken as solid
cubes (the inside of a house, the space under a roof or a tree crown). The obstacle set is

    O = the map's points  U  the filled cubes,

and d(q) is the Euclidean distance from q to O, metres. Space with no map points is free; an
empty map has d = inf everywhere. "Clear" means d(q) >= clearance_m. The filled cells are
defined on the field's own grid (``field.voxel_m``, ``field.origin_enu_m``): when the voxel
grows to respect ``max_cells`` (see ``build_clearance_field``), the filled cells are those of
the coarser grid; every answer is still exact for the field's O.

What it holds
-------------
- a dense, truncated Euclidean distance transform of the *obstacle cells* (cells holding a
  point or filled), one uint16 per cell: the distance between the cell's centre and the
  nearest obstacle cell's centre in millimetres, rounded down, capped at 65.535 m. For q at
  offset u from its cell's centre, with h = sqrt(3)/2 voxel_m (centre to corner),
  ``D - h - |u| <= d(q) <= D + h + |u| + 1 mm`` (O inside an obstacle cell lies within h of its
  centre). The lower bound is O(1) per point; the two bounds decide most queries;
- the points sorted by column and height with a per-column index (point buckets), the
  z-range of obstacle cells of every column and of every block of 4 x 4 columns, and each
  column's filled runs, for the exact answers near the boundary: a query visits only the
  blocks and columns whose obstacle box is within reach and binary-searches their points by
  height.

Segments are checked in two phases. A walk on the bounds (sphere tracing): where the lower
bound at a point of the segment exceeds the threshold c, the next ``lb - c`` metres are clear
(d is 1-Lipschitz); where an upper bound is below c the segment is rejected at once; the rest
is marked uncertain, a voxel at a time. The merged uncertain stretches are then checked
exactly (closed-form segment-point distance; segment-cube distance minimised exactly on the
pieces where it is a quadratic). Every answer is exact up to float64 rounding of the
distances (no sampling); the kernels are numba ``nogil`` so a planner thread does not hold
the GIL.

Measured (``sim.world.make_world(seed=0, points=...).background``, 233 x 225 x 52 cells at
voxel 0.25 m, pad 3 m, clearance 1.0 m; 2 cores shared with other jobs, load ~2.3; min of
7-15 runs; workload in ``planner/README.md``, section "Clearance field"):

==========================================================  ===========  ===========
                                                             200k points  1M points
==========================================================  ===========  ===========
build (numba cache warm)                                      0.12 s       0.48 s
nbytes                                                        11.6 MB      30.8 MB
32 x 4 viewpoints, points_clear                               0.03 ms      0.03 ms
root -> 32 + 3 x 32 x 32 segments (median 6.4 m), all pairs   2.3 ms       3.3 ms
same, between clear candidates only                           1.4 ms       2.1 ms
same, clear candidates <= 5 m apart (443 pairs)               0.39 ms      0.60 ms
400 trajectory samples, points_clear                          0.07 ms      0.07 ms
400 trajectory samples, nearest_obstacle(r = 2.15 m)          0.57 ms      0.85 ms
128 lines of sight, pairs_clear                               0.10 ms      0.12 ms
==========================================================  ===========  ===========
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from .errors import InputError

__all__ = [
    "ClearanceField",
    "build_clearance_field",
    "distance_lower_bound",
    "nearest_obstacle",
    "pairs_clear",
    "points_clear",
    "segments_clear",
]

_MM_CAP = 65535  # uint16 cap of the stored distances, millimetres
_EPS_M = 1e-7  # slack on the bounds against float rounding (metres); exact paths do not use it
_START_TOL_M = 1e-9  # skip_blocked_start: the start's own distance, minus rounding
_MAX_PIECE = 8  # longest exactly checked piece of a segment, voxels
_BLOCK = 4  # columns per side of the blocks whose obstacle z-range prunes whole blocks
_MAX_COORD_M = 1e7  # |coordinate| and distance limit: keeps cell indices and walks well inside float64
_MIN_CELLS = 64  # the padded grid has at least 2 cells per axis (one spare)


@dataclass(frozen=True, slots=True)
class ClearanceField:
    """Distance structure of one map (built by ``build_clearance_field``; arrays read-only).

    Attributes
    ----------
    voxel_m : cell edge, metres.
    origin_enu_m : (3,) float64, ENU corner of cell (0, 0, 0), metres (a multiple of voxel_m).
    shape : (nx, ny, nz) cells.
    n_points : map points it was built from.
    n_filled_cells : filled (solid, point-free) cells.
    edt_mm : (nx, ny, nz) uint16, centre-to-nearest-obstacle-cell-centre distance, mm (floor,
        capped at 65535).
    points : (P, 3) float64 map points, sorted by column, then z.
    col_start : (nx * ny + 1,) int64, points of column c = ix * ny + iy are
        ``points[col_start[c]:col_start[c + 1]]``.
    col_zlo, col_zhi : (nx * ny,) int32, lowest and highest obstacle cell of each column
        (-1 for a column without points).
    run_start : (nx * ny + 1,) int64, filled runs of column c are
        ``runs[run_start[c]:run_start[c + 1]]``.
    runs : (R, 2) int32, inclusive z-cell ranges of filled cells.
    block_z : (ceil(nx / 4), ceil(ny / 4), 2) int32, lowest and highest obstacle cell of each
        block of 4 x 4 columns (-1, -1 for an empty block): whole blocks are skipped.
    obstacle_lo_m, obstacle_hi_m : (3,) float64, bounding box of O (points and filled cubes).
    """

    voxel_m: float
    origin_enu_m: np.ndarray
    shape: tuple[int, int, int]
    n_points: int
    n_filled_cells: int
    edt_mm: np.ndarray
    points: np.ndarray
    col_start: np.ndarray
    col_zlo: np.ndarray
    col_zhi: np.ndarray
    run_start: np.ndarray
    runs: np.ndarray
    block_z: np.ndarray
    obstacle_lo_m: np.ndarray
    obstacle_hi_m: np.ndarray

    @property
    def nbytes(self) -> int:
        """Memory held by the field's arrays, bytes."""
        return int(sum(a.nbytes for a in (self.origin_enu_m, self.edt_mm, self.points,
                                          self.col_start, self.col_zlo, self.col_zhi,
                                          self.run_start, self.runs, self.block_z,
                                          self.obstacle_lo_m,
                                          self.obstacle_hi_m)))

    @property
    def empty(self) -> bool:
        """True for a field of an empty map (everything is free)."""
        return self.n_points == 0


# ---------------------------------------------------------------------------------------------
# build


def _freeze(*arrays: np.ndarray) -> None:
    for a in arrays:
        a.setflags(write=False)


def _empty_field(voxel_m: float) -> ClearanceField:
    z3 = np.zeros(3)
    one = np.zeros(1, np.int64)
    ci = np.zeros(0, np.int32)
    arrays = (z3.copy(), np.zeros((0, 0, 0), np.uint16), np.zeros((0, 3)), one, ci, ci.copy(),
              one.copy(), np.zeros((0, 2), np.int32), np.zeros((0, 0, 2), np.int32), z3.copy(),
              z3.copy())
    _freeze(*arrays)
    return ClearanceField(float(voxel_m), arrays[0], (0, 0, 0), 0, 0, *arrays[1:])


@njit(cache=True, nogil=True)
def _dt1d(f, n, d, v, z):  # pragma: no cover - compiled
    """Felzenszwalb-Huttenlocher 1-D squared distance transform of f[:n] (inf = no site)
    into d[:n]; v (n,) int64 and z (n + 1,) float64 are scratch."""
    k = -1
    for q in range(n):
        fq = f[q]
        if fq == np.inf:
            continue
        if k < 0:
            k = 0
            v[0] = q
            z[0] = -np.inf
            z[1] = np.inf
            continue
        while True:
            vk = v[k]
            s = ((fq + q * q) - (f[vk] + vk * vk)) / (2.0 * (q - vk))
            if s <= z[k]:
                k -= 1  # z[0] = -inf, so k never drops below 0
            else:
                break
        k += 1
        v[k] = q
        z[k] = s
        z[k + 1] = np.inf
    if k < 0:
        for q in range(n):
            d[q] = np.inf
        return
    k = 0
    for q in range(n):
        while z[k + 1] < q:
            k += 1
        dq = q - v[k]
        d[q] = dq * dq + f[v[k]]


@njit(cache=True, nogil=True)
def _edt_mm(col_zlo, col_zhi, nx, ny, nz, voxel_m, cap2, cap_mm):  # pragma: no cover - compiled
    """(nx, ny, nz) uint16: floor(mm) distance from each cell centre to the nearest obstacle
    cell centre (column c's obstacle cells are z in [col_zlo[c], col_zhi[c]]); squared cell
    distances >= cap2 are treated as "far" and stored as cap_mm (still a lower bound)."""
    g = np.empty((nx, ny, nz), np.int32)
    nmax = max(nx, ny, nz)
    f = np.empty(nmax)
    d = np.empty(nmax)
    v = np.empty(nmax, np.int64)
    z = np.empty(nmax + 1)
    for x in range(nx):
        for y in range(ny):
            c = x * ny + y
            lo = col_zlo[c]
            hi = col_zhi[c]
            for k in range(nz):
                if lo < 0:
                    g[x, y, k] = cap2
                else:
                    dz = lo - k if k < lo else (k - hi if k > hi else 0)
                    g[x, y, k] = min(dz * dz, cap2)
        for k in range(nz):
            for y in range(ny):
                val = g[x, y, k]
                f[y] = np.inf if val >= cap2 else float(val)
            _dt1d(f, ny, d, v, z)
            for y in range(ny):
                g[x, y, k] = cap2 if d[y] >= cap2 else np.int32(d[y])
    out = np.empty((nx, ny, nz), np.uint16)
    scale = voxel_m * 1000.0
    for y in range(ny):
        for k in range(nz):
            for x in range(nx):
                val = g[x, y, k]
                f[x] = np.inf if val >= cap2 else float(val)
            _dt1d(f, nx, d, v, z)
            for x in range(nx):
                if d[x] >= cap2:
                    out[x, y, k] = cap_mm
                else:
                    mm = math.floor(math.sqrt(d[x]) * scale)
                    out[x, y, k] = min(mm, cap_mm)
    return out


def build_clearance_field(xyz_enu_m: np.ndarray, *, voxel_m: float = 0.25, pad_m: float = 3.0,
                          max_cells: int = 16_000_000) -> ClearanceField:
    """Build the clearance field of a map (once per map; seconds at 10^6 points).

    Parameters
    ----------
    xyz_enu_m : np.ndarray, shape (P, 3)
        Map points, ENU metres (an ``RgbCloud.xyz``); kept as float64 (exact for float32).
    voxel_m : float
        Cell edge, metres (> 0). Smaller: tighter bounds (faster queries), more memory.
    pad_m : float
        Margin of the grid around the points' bounding box, metres (>= 0). Beyond the grid
        the lower bound is the distance to O's bounding box; answers stay exact everywhere.
    max_cells : int
        Most cells of the dense grid (>= 64). If the padded box needs more at ``voxel_m``, the voxel
        grows until it fits (``field.voxel_m`` reports it); the filled cells are then those
        of the coarser grid (module docstring).

    Returns
    -------
    ClearanceField
        For an empty cloud, a field where everything is free.

    Raises
    ------
    InputError
        Bad shape or dtype, NaN/inf points, points beyond 1e7 m, sizes out of range.
    """
    pts = np.asarray(xyz_enu_m)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"clearance field points have shape {pts.shape}; expected (P, 3) ENU metres")
    if not (isinstance(voxel_m, (int, float)) and 0 < voxel_m <= _MAX_COORD_M):
        raise InputError(f"voxel_m = {voxel_m!r}; expected a positive distance in metres")
    if not (isinstance(pad_m, (int, float)) and 0 <= pad_m <= _MAX_COORD_M):
        raise InputError(f"pad_m = {pad_m!r}; expected a non-negative distance in metres")
    if not (isinstance(max_cells, (int, np.integer)) and max_cells >= _MIN_CELLS):
        raise InputError(f"max_cells = {max_cells!r}; expected an integer >= {_MIN_CELLS}")
    if not np.issubdtype(pts.dtype, np.number):
        raise InputError(f"clearance field points have dtype {pts.dtype}; expected floats")
    pts = pts.astype(np.float64)  # exact for float32 input; one compiled variant per kernel
    if not np.all(np.isfinite(pts)):
        raise InputError("clearance field points contain NaN or inf")
    if pts.size and float(np.max(np.abs(pts))) > _MAX_COORD_M:
        raise InputError(f"clearance field points lie beyond {_MAX_COORD_M:g} m from the map origin")
    if len(pts) == 0:
        return _empty_field(float(voxel_m))
    lo_m, hi_m = pts.min(axis=0), pts.max(axis=0)
    s = float(voxel_m)
    while True:
        lo_cell = np.floor((lo_m - pad_m) / s)
        hi_cell = np.floor((hi_m + pad_m) / s) + 2.0  # exclusive, one spare cell against rounding
        dims = hi_cell - lo_cell
        if float(np.prod(dims)) <= max_cells:
            break
        s *= max(1.01, (float(np.prod(dims)) / max_cells) ** (1.0 / 3.0))
    origin = lo_cell * s
    nx, ny, nz = (int(v) for v in dims)
    cells = np.floor((pts - origin) / s).astype(np.int64)
    if cells.min() < 0 or np.any(cells.max(axis=0) >= (nx, ny, nz)):
        raise InputError("clearance field: points fall outside their own grid (coordinates too "
                         "large for the voxel?)")
    col = cells[:, 0] * ny + cells[:, 1]
    order = np.lexsort((pts[:, 2], col))
    col = col[order]
    iz = cells[order, 2]
    points = np.ascontiguousarray(pts[order])
    ncol = nx * ny
    col_start = np.searchsorted(col, np.arange(ncol + 1)).astype(np.int64)
    counts = np.diff(col_start)
    nonempty = np.flatnonzero(counts > 0)
    col_zlo = np.full(ncol, -1, np.int32)
    col_zhi = np.full(ncol, -1, np.int32)
    col_zlo[nonempty] = iz[col_start[nonempty]]
    col_zhi[nonempty] = iz[col_start[nonempty + 1] - 1]
    # filled runs: gaps between consecutive distinct point cells of a column
    key = col * nz + iz
    first = np.r_[True, key[1:] != key[:-1]]
    ucol, uz = col[first], iz[first]
    gap = (ucol[1:] == ucol[:-1]) & (uz[1:] - uz[:-1] > 1)
    runs = np.column_stack([uz[:-1][gap] + 1, uz[1:][gap] - 1]).astype(np.int32).reshape(-1, 2)
    run_col = ucol[:-1][gap]
    run_start = np.searchsorted(run_col, np.arange(ncol + 1)).astype(np.int64)
    n_filled = int(np.sum(runs[:, 1] - runs[:, 0] + 1)) if len(runs) else 0
    # dense EDT of obstacle cells
    cap_cells = 65.536 / s
    cap2 = int(min(math.ceil(cap_cells * cap_cells) + 1, 2**31 - 1))
    cap_mm = int(min(_MM_CAP, math.floor(math.sqrt(cap2) * s * 1000.0)))
    edt = _edt_mm(col_zlo, col_zhi, nx, ny, nz, s, np.int32(cap2), cap_mm)
    # bounding box of O: the points and the filled cubes (inside their columns' cells)
    ob_lo = lo_m.copy()
    ob_hi = hi_m.copy()
    if len(runs):
        rc = run_col
        rx, ry = rc // ny, rc % ny
        flo = np.column_stack([rx, ry, runs[:, 0]]) * s + origin
        fhi = np.column_stack([rx + 1, ry + 1, runs[:, 1] + 1]) * s + origin
        ob_lo = np.minimum(ob_lo, flo.min(axis=0))
        ob_hi = np.maximum(ob_hi, fhi.max(axis=0))
    block_z = _block_ranges(col_zlo, col_zhi, nx, ny)
    origin = np.asarray(origin, np.float64)
    arrays = (origin, edt, points, col_start, col_zlo, col_zhi, run_start, runs, block_z, ob_lo,
              ob_hi)
    _freeze(*arrays)
    return ClearanceField(s, origin, (nx, ny, nz), len(pts), n_filled, edt, points, col_start,
                          col_zlo, col_zhi, run_start, runs, block_z, ob_lo, ob_hi)


def _block_ranges(col_zlo: np.ndarray, col_zhi: np.ndarray, nx: int, ny: int) -> np.ndarray:
    """(ceil(nx / B), ceil(ny / B), 2) int32 lowest / highest obstacle cell of each block of
    B x B columns (B = ``_BLOCK``), -1 for empty blocks."""
    b = _BLOCK
    nbx, nby = -(-nx // b), -(-ny // b)
    big = np.iinfo(np.int32).max
    zl = np.full((nbx * b, nby * b), big, np.int64)
    zh = np.full((nbx * b, nby * b), -1, np.int64)
    zl[:nx, :ny] = np.where(col_zlo >= 0, col_zlo, big).reshape(nx, ny)
    zh[:nx, :ny] = col_zhi.reshape(nx, ny)
    lo = zl.reshape(nbx, b, nby, b).min(axis=(1, 3))
    hi = zh.reshape(nbx, b, nby, b).max(axis=(1, 3))
    lo[hi < 0] = -1
    return np.ascontiguousarray(np.stack([lo, hi], axis=-1).astype(np.int32))


# ---------------------------------------------------------------------------------------------
# compiled queries (F below stands for the field's arrays, passed one by one)


@njit(cache=True, nogil=True, inline="always")
def _gap(v, lo, hi):  # pragma: no cover - compiled
    """Distance from v to the interval [lo, hi]."""
    if v < lo:
        return lo - v
    if v > hi:
        return v - hi
    return 0.0


@njit(cache=True, nogil=True)
def _bounds(qx, qy, qz, origin, s, edt, ob_lo, ob_hi):  # pragma: no cover - compiled
    """(lower, upper) bounds of d(q), metres (upper = inf when unknown)."""
    gx = _gap(qx, ob_lo[0], ob_hi[0])
    gy = _gap(qy, ob_lo[1], ob_hi[1])
    gz = _gap(qz, ob_lo[2], ob_hi[2])
    g2 = gx * gx + gy * gy + gz * gz  # squared distance to O's bounding box
    fx = (qx - origin[0]) / s
    fy = (qy - origin[1]) / s
    fz = (qz - origin[2]) / s
    ix = math.floor(fx)
    iy = math.floor(fy)
    iz = math.floor(fz)
    nx, ny, nz = edt.shape
    if ix < 0 or iy < 0 or iz < 0 or ix >= nx or iy >= ny or iz >= nz:
        return max(math.sqrt(g2) - _EPS_M, 0.0), np.inf
    ux = (fx - ix - 0.5) * s
    uy = (fy - iy - 0.5) * s
    uz = (fz - iz - 0.5) * s
    u = math.sqrt(ux * ux + uy * uy + uz * uz)
    dmm = edt[ix, iy, iz]
    dc = dmm * 1e-3
    h = 0.8660254037844386 * s
    lb = dc - h - u - _EPS_M
    if g2 > 0.0 and (lb < 0.0 or g2 > lb * lb):
        lb = max(lb, math.sqrt(g2) - _EPS_M)
    ub = np.inf if dmm >= _MM_CAP else dc + 1e-3 + h + u + _EPS_M
    return max(lb, 0.0), ub


@njit(cache=True, nogil=True)
def _lower_bounds(q, origin, s, edt, ob_lo, ob_hi):  # pragma: no cover - compiled
    m = q.shape[0]
    out = np.empty(m)
    for i in range(m):
        out[i] = _bounds(q[i, 0], q[i, 1], q[i, 2], origin, s, edt, ob_lo, ob_hi)[0]
    return out


@njit(cache=True, nogil=True)
def _first_at_or_above(points, lo, hi, zmin):  # pragma: no cover - compiled
    """First index k in [lo, hi) with points[k, 2] >= zmin (points sorted by z there)."""
    while lo < hi:
        mid = (lo + hi) >> 1
        if points[mid, 2] < zmin:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True, nogil=True)
def _nearest_exact(qx, qy, qz, radius, first_only, origin, s, shape, points, col_start,
                   col_zlo, col_zhi, run_start, runs, block_z):  # pragma: no cover - compiled
    """Nearest point of O to q strictly within ``radius``: (d2, nx, ny, nz, found). With
    ``first_only`` it returns at the first obstacle found within the radius. Blocks, then
    columns, are skipped when their obstacle box is no closer than the best so far."""
    nx, ny, nz = shape
    best2 = radius * radius
    bx = np.nan
    by = np.nan
    bz = np.nan
    found = False
    ix0 = max(0, math.floor((qx - radius - origin[0]) / s))
    ix1 = min(nx - 1, math.floor((qx + radius - origin[0]) / s))
    iy0 = max(0, math.floor((qy - radius - origin[1]) / s))
    iy1 = min(ny - 1, math.floor((qy + radius - origin[1]) / s))
    if ix0 > ix1 or iy0 > iy1:
        return best2, bx, by, bz, found
    bsz = _BLOCK * s
    for bxi in range(ix0 // _BLOCK, ix1 // _BLOCK + 1):
        bx0 = origin[0] + bxi * bsz
        gbx = _gap(qx, bx0, bx0 + bsz)
        if gbx * gbx >= best2:
            continue
        for byi in range(iy0 // _BLOCK, iy1 // _BLOCK + 1):
            bzlo = block_z[bxi, byi, 0]
            if bzlo < 0:
                continue
            by0 = origin[1] + byi * bsz
            gby = _gap(qy, by0, by0 + bsz)
            gbz = _gap(qz, origin[2] + bzlo * s, origin[2] + (block_z[bxi, byi, 1] + 1) * s)
            if gbx * gbx + gby * gby + gbz * gbz >= best2:
                continue
            for ix in range(max(ix0, bxi * _BLOCK), min(ix1, bxi * _BLOCK + _BLOCK - 1) + 1):
                x0 = origin[0] + ix * s
                gx = _gap(qx, x0, x0 + s)
                gx2 = gx * gx
                if gx2 >= best2:
                    continue
                for iy in range(max(iy0, byi * _BLOCK), min(iy1, byi * _BLOCK + _BLOCK - 1) + 1):
                    c = ix * ny + iy
                    zlo = col_zlo[c]
                    if zlo < 0:
                        continue
                    y0 = origin[1] + iy * s
                    gy = _gap(qy, y0, y0 + s)
                    g2 = gx2 + gy * gy
                    if g2 >= best2:
                        continue
                    gz = _gap(qz, origin[2] + zlo * s, origin[2] + (col_zhi[c] + 1) * s)
                    if g2 + gz * gz >= best2:
                        continue
                    r = math.sqrt(best2 - g2)
                    k = _first_at_or_above(points, col_start[c], col_start[c + 1], qz - r)
                    hi = col_start[c + 1]
                    while k < hi:
                        pz = points[k, 2]
                        if pz > qz + r:
                            break
                        dx = points[k, 0] - qx
                        dy = points[k, 1] - qy
                        dz = pz - qz
                        d2 = dx * dx + dy * dy + dz * dz
                        if d2 < best2:
                            best2 = d2
                            bx = points[k, 0]
                            by = points[k, 1]
                            bz = pz
                            found = True
                            if first_only:
                                return best2, bx, by, bz, found
                            r = math.sqrt(max(best2 - g2, 0.0))
                        k += 1
                    for j in range(run_start[c], run_start[c + 1]):
                        z0 = origin[2] + runs[j, 0] * s
                        z1 = origin[2] + (runs[j, 1] + 1) * s
                        gz = _gap(qz, z0, z1)
                        d2 = g2 + gz * gz
                        if d2 < best2:
                            best2 = d2
                            bx = min(max(qx, x0), x0 + s)
                            by = min(max(qy, y0), y0 + s)
                            bz = min(max(qz, z0), z1)
                            found = True
                            if first_only:
                                return best2, bx, by, bz, found
    return best2, bx, by, bz, found


@njit(cache=True, nogil=True)
def _nearest_kernel(q, radius, origin, s, shape, edt, points, col_start, col_zlo, col_zhi,
                    run_start, runs, block_z, ob_lo, ob_hi):  # pragma: no cover - compiled
    m = q.shape[0]
    d = np.full(m, np.inf)
    near = np.full((m, 3), np.nan)
    for i in range(m):
        lb, ub = _bounds(q[i, 0], q[i, 1], q[i, 2], origin, s, edt, ob_lo, ob_hi)
        if lb >= radius:
            continue
        # d <= ub: searching within ub (plus slack) finds the same nearest point
        r = min(radius, ub + _EPS_M)
        d2, bx, by, bz, found = _nearest_exact(q[i, 0], q[i, 1], q[i, 2], r, False, origin,
                                               s, shape, points, col_start, col_zlo, col_zhi,
                                               run_start, runs, block_z)
        if found:
            d[i] = math.sqrt(d2)
            near[i, 0] = bx
            near[i, 1] = by
            near[i, 2] = bz
    return d, near


@njit(cache=True, nogil=True)
def _point_clear(qx, qy, qz, c, origin, s, shape, edt, points, col_start, col_zlo, col_zhi,
                 run_start, runs, block_z, ob_lo, ob_hi):  # pragma: no cover - compiled
    """Exact d(q) >= c."""
    if c <= 0.0:
        return True
    lb, ub = _bounds(qx, qy, qz, origin, s, edt, ob_lo, ob_hi)
    if lb >= c:
        return True
    if ub < c:
        return False
    found = _nearest_exact(qx, qy, qz, c, True, origin, s, shape, points, col_start, col_zlo,
                           col_zhi, run_start, runs, block_z)[4]
    return not found


@njit(cache=True, nogil=True)
def _points_clear_kernel(q, c, origin, s, shape, edt, points, col_start, col_zlo, col_zhi,
                         run_start, runs, block_z, ob_lo, ob_hi):  # pragma: no cover - compiled
    m = q.shape[0]
    out = np.empty(m, np.bool_)
    for i in range(m):
        out[i] = _point_clear(q[i, 0], q[i, 1], q[i, 2], c, origin, s, shape, edt, points,
                              col_start, col_zlo, col_zhi, run_start, runs, block_z, ob_lo, ob_hi)
    return out


@njit(cache=True, nogil=True)
def _seg_point_d2(ax, ay, az, dx, dy, dz, dd, px, py, pz):  # pragma: no cover - compiled
    """Squared distance from p to the segment a + t d, t in [0, 1] (dd = |d|^2)."""
    wx = px - ax
    wy = py - ay
    wz = pz - az
    t = 0.0
    if dd > 0.0:
        t = (wx * dx + wy * dy + wz * dz) / dd
        t = min(max(t, 0.0), 1.0)
    ex = wx - t * dx
    ey = wy - t * dy
    ez = wz - t * dz
    return ex * ex + ey * ey + ez * ez


@njit(cache=True, nogil=True)
def _point_box_d2(x, y, z, lo0, lo1, lo2, hi0, hi1, hi2):  # pragma: no cover - compiled
    gx = _gap(x, lo0, hi0)
    gy = _gap(y, lo1, hi1)
    gz = _gap(z, lo2, hi2)
    return gx * gx + gy * gy + gz * gz


@njit(cache=True, nogil=True)
def _seg_box_d2(a, dvec, lo, hi, ts):  # pragma: no cover - compiled
    """Exact squared distance from the segment a + t d (t in [0, 1]) to the box [lo, hi]:
    between the parameters where the segment crosses a face plane the squared distance is a
    quadratic in t, minimised in closed form on each piece. ``ts`` is (8,) scratch."""
    n = 0
    ts[n] = 0.0
    n += 1
    ts[n] = 1.0
    n += 1
    for i in range(3):
        if dvec[i] != 0.0:
            for bound in (lo[i], hi[i]):
                t = (bound - a[i]) / dvec[i]
                if 0.0 < t < 1.0:
                    ts[n] = t
                    n += 1
    for i in range(1, n):  # insertion sort
        v = ts[i]
        j = i - 1
        while j >= 0 and ts[j] > v:
            ts[j + 1] = ts[j]
            j -= 1
        ts[j + 1] = v
    best = np.inf
    for k in range(n):  # the breakpoints themselves
        t = ts[k]
        d2 = _point_box_d2(a[0] + t * dvec[0], a[1] + t * dvec[1], a[2] + t * dvec[2],
                           lo[0], lo[1], lo[2], hi[0], hi[1], hi[2])
        best = min(best, d2)
    for k in range(n - 1):
        t0 = ts[k]
        t1 = ts[k + 1]
        if t1 <= t0:
            continue
        tm = 0.5 * (t0 + t1)
        qa = 0.0
        qb = 0.0
        for i in range(3):
            x = a[i] + tm * dvec[i]
            if x < lo[i]:
                qa += dvec[i] * dvec[i]
                qb += 2.0 * dvec[i] * (a[i] - lo[i])
            elif x > hi[i]:
                qa += dvec[i] * dvec[i]
                qb += 2.0 * dvec[i] * (a[i] - hi[i])
        if qa > 0.0:
            t = -qb / (2.0 * qa)
            if t0 < t < t1:
                d2 = _point_box_d2(a[0] + t * dvec[0], a[1] + t * dvec[1], a[2] + t * dvec[2],
                                   lo[0], lo[1], lo[2], hi[0], hi[1], hi[2])
                best = min(best, d2)
    return best


@njit(cache=True, nogil=True)
def _column_near_piece(cx, cy, dvec, dxy2, reach2):  # pragma: no cover - compiled
    """The point (cx, cy) (relative to the piece's start) lies within sqrt(reach2) of the
    piece's xy projection."""
    tt = 0.0
    if dxy2 > 0.0:
        tt = min(max((cx * dvec[0] + cy * dvec[1]) / dxy2, 0.0), 1.0)
    ex = cx - tt * dvec[0]
    ey = cy - tt * dvec[1]
    return ex * ex + ey * ey <= reach2 * (1.0 + 1e-12) + 1e-12


@njit(cache=True, nogil=True)
def _piece_blocked(p0, p1, thr, origin, s, shape, points, col_start, col_zlo, col_zhi,
                   run_start, runs, block_z, tmp):  # pragma: no cover - compiled
    """True when some point of O lies strictly closer than ``thr`` to the segment p0 -> p1.
    Blocks and columns are pruned by the distance of their centre to the piece's xy
    projection and by their obstacle z-range; then points by height (binary search) and
    filled runs by the exact segment-box distance. ``tmp`` is (5, 8) float64 scratch."""
    nx, ny, nz = shape
    thr2 = thr * thr
    dvec = tmp[0, :3]
    lo = tmp[1, :3]
    hi = tmp[2, :3]
    ts = tmp[3]
    for i in range(3):
        dvec[i] = p1[i] - p0[i]
    dd = dvec[0] * dvec[0] + dvec[1] * dvec[1] + dvec[2] * dvec[2]
    xmin = min(p0[0], p1[0])
    xmax = max(p0[0], p1[0])
    ymin = min(p0[1], p1[1])
    ymax = max(p0[1], p1[1])
    zmin = min(p0[2], p1[2]) - thr
    zmax = max(p0[2], p1[2]) + thr
    ix0 = max(0, math.floor((xmin - thr - origin[0]) / s))
    ix1 = min(nx - 1, math.floor((xmax + thr - origin[0]) / s))
    iy0 = max(0, math.floor((ymin - thr - origin[1]) / s))
    iy1 = min(ny - 1, math.floor((ymax + thr - origin[1]) / s))
    if ix0 > ix1 or iy0 > iy1:
        return False
    dxy2 = dvec[0] * dvec[0] + dvec[1] * dvec[1]
    # a column (block) with a point within thr of the piece has its centre within reach
    reach = thr + 0.7071067811865476 * s
    reach2 = reach * reach
    bsz = _BLOCK * s
    breach = thr + 0.7071067811865476 * bsz
    breach2 = breach * breach
    for bxi in range(ix0 // _BLOCK, ix1 // _BLOCK + 1):
        bx0 = origin[0] + bxi * bsz
        for byi in range(iy0 // _BLOCK, iy1 // _BLOCK + 1):
            bzlo = block_z[bxi, byi, 0]
            if bzlo < 0:
                continue
            if (origin[2] + (block_z[bxi, byi, 1] + 1) * s < zmin
                    or origin[2] + bzlo * s > zmax):
                continue
            by0 = origin[1] + byi * bsz
            if not _column_near_piece(bx0 + 0.5 * bsz - p0[0], by0 + 0.5 * bsz - p0[1], dvec,
                                      dxy2, breach2):
                continue
            for ix in range(max(ix0, bxi * _BLOCK), min(ix1, bxi * _BLOCK + _BLOCK - 1) + 1):
                x0 = origin[0] + ix * s
                if max(0.0, x0 - xmax, xmin - (x0 + s)) >= thr:
                    continue
                for iy in range(max(iy0, byi * _BLOCK), min(iy1, byi * _BLOCK + _BLOCK - 1) + 1):
                    c = ix * ny + iy
                    zlo = col_zlo[c]
                    if zlo < 0:
                        continue
                    cz0 = origin[2] + zlo * s
                    cz1 = origin[2] + (col_zhi[c] + 1) * s
                    if cz1 < zmin or cz0 > zmax:
                        continue
                    y0 = origin[1] + iy * s
                    if not _column_near_piece(x0 + 0.5 * s - p0[0], y0 + 0.5 * s - p0[1], dvec,
                                              dxy2, reach2):
                        continue
                    k = _first_at_or_above(points, col_start[c], col_start[c + 1], zmin)
                    hi_k = col_start[c + 1]
                    while k < hi_k:
                        pz = points[k, 2]
                        if pz > zmax:
                            break
                        d2 = _seg_point_d2(p0[0], p0[1], p0[2], dvec[0], dvec[1], dvec[2], dd,
                                           points[k, 0], points[k, 1], pz)
                        if d2 < thr2:
                            return True
                        k += 1
                    for j in range(run_start[c], run_start[c + 1]):
                        lo[0] = x0
                        lo[1] = y0
                        lo[2] = origin[2] + runs[j, 0] * s
                        hi[0] = x0 + s
                        hi[1] = y0 + s
                        hi[2] = origin[2] + (runs[j, 1] + 1) * s
                        if hi[2] < zmin or lo[2] > zmax:
                            continue
                        if _seg_box_d2(p0, dvec, lo, hi, ts) < thr2:
                            return True
    return False


@njit(cache=True, nogil=True)
def _segment_blocked(a, b, thr, origin, s, shape, edt, points, col_start, col_zlo, col_zhi,
                     run_start, runs, block_z, ob_lo, ob_hi, tmp, band):  # pragma: no cover - compiled
    """True when min over the segment a -> b of d < thr. Phase 1 walks the segment on the
    bounds: where lb - thr >= s the next lb - thr metres are clear (sphere tracing);
    elsewhere it steps s and marks that stretch uncertain, and an upper bound below thr
    anywhere answers "blocked". Phase 2 checks the merged uncertain stretches exactly
    (pieces of at most ``_MAX_PIECE`` voxels). ``tmp`` is (5, 8) float64 scratch, ``band``
    (K, 2) float64 scratch for the stretches (grown when full)."""
    if thr <= 0.0:
        return False, band
    dx = b[0] - a[0]
    dy = b[1] - a[1]
    dz = b[2] - a[2]
    length = math.sqrt(dx * dx + dy * dy + dz * dz)
    if length == 0.0:
        return not _point_clear(a[0], a[1], a[2], thr, origin, s, shape, edt, points, col_start,
                                col_zlo, col_zhi, run_start, runs, block_z, ob_lo, ob_hi), band
    ux = dx / length
    uy = dy / length
    uz = dz / length
    sigma = s
    nb = 0
    t = 0.0
    while t < length:
        lb, ub = _bounds(a[0] + t * ux, a[1] + t * uy, a[2] + t * uz, origin, s, edt, ob_lo,
                         ob_hi)
        if ub < thr:
            return True, band
        if lb - thr >= sigma:
            t += lb - thr  # every point within lb - thr of q keeps d >= thr
            continue
        t1 = min(t + sigma, length)
        if nb > 0 and band[nb - 1, 1] >= t:
            band[nb - 1, 1] = t1
        else:
            if nb == band.shape[0]:
                grown = np.empty((2 * nb, 2))
                grown[:nb] = band
                band = grown
            band[nb, 0] = t
            band[nb, 1] = t1
            nb += 1
        t = t1
    if nb == 0:
        return False, band
    # the end point (t = length) of the last stretch must be checked, not stepped over
    if band[nb - 1, 1] >= length:
        band[nb - 1, 1] = length
    p0 = tmp[4, :3]
    p1 = tmp[4, 3:6]
    max_piece = _MAX_PIECE * s
    for i in range(nb):
        t0 = band[i, 0]
        tend = band[i, 1]
        while True:
            t1 = min(t0 + max_piece, tend)
            p0[0] = a[0] + t0 * ux
            p0[1] = a[1] + t0 * uy
            p0[2] = a[2] + t0 * uz
            if t1 >= length:
                p1[0] = b[0]
                p1[1] = b[1]
                p1[2] = b[2]
            else:
                p1[0] = a[0] + t1 * ux
                p1[1] = a[1] + t1 * uy
                p1[2] = a[2] + t1 * uz
            if _piece_blocked(p0, p1, thr, origin, s, shape, points, col_start, col_zlo,
                              col_zhi, run_start, runs, block_z, tmp):
                return True, band
            if t1 >= tend:
                break
            t0 = t1
    return False, band


@njit(cache=True, nogil=True)
def _segments_kernel(a, b, c, skip_blocked_start, origin, s, shape, edt, points, col_start,
                     col_zlo, col_zhi, run_start, runs, block_z, ob_lo, ob_hi):  # pragma: no cover
    n = a.shape[0]
    m = b.shape[0]
    out = np.ones((n, m), np.bool_)
    tmp = np.zeros((5, 8))
    thr = np.full(n, c)
    b_ok = np.ones(m, np.bool_)
    if skip_blocked_start:
        for j in range(n):
            lb, ub = _bounds(a[j, 0], a[j, 1], a[j, 2], origin, s, edt, ob_lo, ob_hi)
            if lb < c:
                d2, _x, _y, _z, found = _nearest_exact(a[j, 0], a[j, 1], a[j, 2],
                                                       min(c, ub + _EPS_M), False,
                                                       origin, s, shape, points, col_start,
                                                       col_zlo, col_zhi, run_start, runs, block_z)
                if found:
                    thr[j] = math.sqrt(d2) - _START_TOL_M
        for k in range(m):
            b_ok[k] = _point_clear(b[k, 0], b[k, 1], b[k, 2], c, origin, s, shape, edt, points,
                                   col_start, col_zlo, col_zhi, run_start, runs, block_z, ob_lo, ob_hi)
    band = np.empty((16, 2))
    for j in range(n):
        for k in range(m):
            if not b_ok[k]:
                out[j, k] = False
                continue
            blocked, band = _segment_blocked(a[j], b[k], thr[j], origin, s, shape, edt, points,
                                             col_start, col_zlo, col_zhi, run_start, runs, block_z,
                                             ob_lo, ob_hi, tmp, band)
            if blocked:
                out[j, k] = False
    return out


@njit(cache=True, nogil=True)
def _pairs_kernel(a, b, c, origin, s, shape, edt, points, col_start, col_zlo, col_zhi,
                  run_start, runs, block_z, ob_lo, ob_hi):  # pragma: no cover - compiled
    n = a.shape[0]
    out = np.ones(n, np.bool_)
    tmp = np.zeros((5, 8))
    band = np.empty((16, 2))
    for j in range(n):
        blocked, band = _segment_blocked(a[j], b[j], c, origin, s, shape, edt, points, col_start,
                                         col_zlo, col_zhi, run_start, runs, block_z, ob_lo, ob_hi, tmp,
                                         band)
        out[j] = not blocked
    return out


# ---------------------------------------------------------------------------------------------
# public queries


def _check_points(pts: np.ndarray, name: str) -> np.ndarray:
    try:
        p = np.asarray(pts, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} are not numeric (M, 3) ENU metres: {exc}") from exc
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"{name} has shape {p.shape}; expected (M, 3) ENU metres")
    if not np.all(np.isfinite(p)):
        raise InputError(f"{name} contain NaN or inf")
    if p.size and float(np.max(np.abs(p))) > _MAX_COORD_M:
        raise InputError(f"{name} lie beyond {_MAX_COORD_M:g} m from the map origin")
    return np.ascontiguousarray(p)


def _check_distance(value: float, name: str) -> float:
    if not (isinstance(value, (int, float, np.floating, np.integer))
            and not isinstance(value, bool) and math.isfinite(value)
            and 0 <= value <= _MAX_COORD_M):
        raise InputError(f"{name} = {value!r}; expected a distance in [0, {_MAX_COORD_M:g}] metres")
    return float(value)


def _args(field: ClearanceField) -> tuple:
    return (field.origin_enu_m, field.voxel_m, field.shape, field.edt_mm, field.points,
            field.col_start, field.col_zlo, field.col_zhi, field.run_start, field.runs,
            field.block_z, field.obstacle_lo_m, field.obstacle_hi_m)


def distance_lower_bound(field: ClearanceField, pts: np.ndarray) -> np.ndarray:
    """Certified lower bound of d(q), O(1) per point (EDT and O's bounding box).

    Parameters
    ----------
    field : ClearanceField
    pts : np.ndarray, shape (M, 3)
        Query positions, ENU metres.

    Returns
    -------
    np.ndarray, shape (M,), float64
        0 <= bound <= d(q), metres; inf for an empty map. Within a grid cell the bound is
        d(q) minus at most 2 sqrt(3) voxel_m + 1 mm.
    """
    q = _check_points(pts, "query points")
    if field.empty:
        return np.full(q.shape[0], np.inf)
    return _lower_bounds(q, field.origin_enu_m, field.voxel_m, field.edt_mm, field.obstacle_lo_m,
                         field.obstacle_hi_m)


def nearest_obstacle(field: ClearanceField, pts: np.ndarray,
                     radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact distance to O and the nearest point of O, for queries closer than ``radius_m``.

    Parameters
    ----------
    field : ClearanceField
    pts : np.ndarray, shape (M, 3)
        Query positions, ENU metres.
    radius_m : float
        Search radius, metres (>= 0).

    Returns
    -------
    d : np.ndarray, shape (M,), float64
        d(q) where d(q) < radius_m, else inf.
    nearest : np.ndarray, shape (M, 3), float64
        The nearest point of O (a map point, or the nearest point of a filled cube) where
        d(q) < radius_m, else NaN.
    """
    q = _check_points(pts, "query points")
    r = _check_distance(radius_m, "radius_m")
    if field.empty or q.shape[0] == 0:
        return np.full(q.shape[0], np.inf), np.full((q.shape[0], 3), np.nan)
    f = _args(field)
    return _nearest_kernel(q, r, f[0], f[1], f[2], *f[3:])


def points_clear(field: ClearanceField, pts: np.ndarray, clearance_m: float) -> np.ndarray:
    """Exact: d(q) >= ``clearance_m``.

    Parameters
    ----------
    field : ClearanceField
    pts : np.ndarray, shape (M, 3)
        Query positions, ENU metres.
    clearance_m : float
        Required distance to O, metres (>= 0).

    Returns
    -------
    np.ndarray, shape (M,), bool
    """
    q = _check_points(pts, "query points")
    c = _check_distance(clearance_m, "clearance_m")
    if field.empty or q.shape[0] == 0:
        return np.ones(q.shape[0], bool)
    f = _args(field)
    return _points_clear_kernel(q, c, *f)


def segments_clear(field: ClearanceField, a: np.ndarray, b: np.ndarray, clearance_m: float, *,
                   skip_blocked_start: bool = False) -> np.ndarray:
    """Exact: which straight segments a_j -> b_k keep d >= ``clearance_m``, every pair (j, k).

    Parameters
    ----------
    field : ClearanceField
    a : np.ndarray, shape (n, 3)
        Segment starts, ENU metres.
    b : np.ndarray, shape (m, 3)
        Segment ends, ENU metres.
    clearance_m : float
        Required distance to O, metres (>= 0).
    skip_blocked_start : bool
        For starts already inside the margin (the vehicle's own position): segment (j, k) is
        accepted iff min over it of d >= min(clearance_m, d(a_j)) (d(a_j) less 1e-9 m of
        rounding: it may leave the margin, never get closer than it started) and
        d(b_k) >= clearance_m.

    Returns
    -------
    np.ndarray, shape (n, m), bool
    """
    pa = _check_points(a, "segment starts")
    pb = _check_points(b, "segment ends")
    c = _check_distance(clearance_m, "clearance_m")
    if field.empty or pa.shape[0] == 0 or pb.shape[0] == 0:
        return np.ones((pa.shape[0], pb.shape[0]), bool)
    return _segments_kernel(pa, pb, c, bool(skip_blocked_start), *_args(field))


def pairs_clear(field: ClearanceField, a: np.ndarray, b: np.ndarray, clearance_m: float) -> np.ndarray:
    """Exact, row-wise: segment a_k -> b_k keeps d >= ``clearance_m`` (lines of sight,
    trajectory chords).

    Parameters
    ----------
    field : ClearanceField
    a, b : np.ndarray, shape (K, 3)
        Segment ends, ENU metres.
    clearance_m : float
        Required distance to O, metres (>= 0).

    Returns
    -------
    np.ndarray, shape (K,), bool
    """
    pa = _check_points(a, "segment starts")
    pb = _check_points(b, "segment ends")
    if pa.shape != pb.shape:
        raise InputError(f"pairs_clear needs equal shapes; got {pa.shape} and {pb.shape}")
    c = _check_distance(clearance_m, "clearance_m")
    if field.empty or pa.shape[0] == 0:
        return np.ones(pa.shape[0], bool)
    return _pairs_kernel(pa, pb, c, *_args(field))
