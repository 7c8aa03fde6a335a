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

The field's build time and memory and a replan's clearance queries are measured by
``darhp bench replan`` (``clearance_field``, ``stages_ms.clearance_checks``; the
benchmarks page, docs/benchmarks.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import _clearance_kernels as _k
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

_MAX_COORD_M = (
    1e7  # |coordinate| and distance limit: keeps cell indices and walks well inside float64
)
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
        return int(
            sum(
                a.nbytes
                for a in (
                    self.origin_enu_m,
                    self.edt_mm,
                    self.points,
                    self.col_start,
                    self.col_zlo,
                    self.col_zhi,
                    self.run_start,
                    self.runs,
                    self.block_z,
                    self.obstacle_lo_m,
                    self.obstacle_hi_m,
                )
            )
        )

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
    arrays = (
        z3.copy(),
        np.zeros((0, 0, 0), np.uint16),
        np.zeros((0, 3)),
        one,
        ci,
        ci.copy(),
        one.copy(),
        np.zeros((0, 2), np.int32),
        np.zeros((0, 0, 2), np.int32),
        z3.copy(),
        z3.copy(),
    )
    _freeze(*arrays)
    return ClearanceField(float(voxel_m), arrays[0], (0, 0, 0), 0, 0, *arrays[1:])


def build_clearance_field(
    xyz_enu_m: np.ndarray, *, voxel_m: float = 0.25, pad_m: float = 3.0, max_cells: int = 16_000_000
) -> ClearanceField:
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
        Most cells of the dense grid (>= 64). If the padded box needs more at ``voxel_m``
        (or more than 2**20 cells along one axis, the exact integer EDT's limit), the voxel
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
        raise InputError(
            f"clearance field points have shape {pts.shape}; expected (P, 3) ENU metres"
        )
    if not (isinstance(voxel_m, (int, float)) and 0 < voxel_m <= _MAX_COORD_M):
        raise InputError(f"voxel_m = {voxel_m!r}; expected a positive distance in metres")
    if not (isinstance(pad_m, (int, float)) and 0 <= pad_m <= _MAX_COORD_M):
        raise InputError(f"pad_m = {pad_m!r}; expected a non-negative distance in metres")
    if not (isinstance(max_cells, (int, np.integer)) and max_cells >= _MIN_CELLS):
        raise InputError(f"max_cells = {max_cells!r}; expected an integer >= {_MIN_CELLS}")
    if not np.issubdtype(pts.dtype, np.number):
        raise InputError(f"clearance field points have dtype {pts.dtype}; expected floats")
    # exact for float32 input; one compiled variant per kernel
    pts = np.ascontiguousarray(pts, dtype=np.float64)
    finite, max_abs, lo_m, hi_m = _k.scan_points(pts)
    if not finite:
        raise InputError("clearance field points contain NaN or inf")
    if max_abs > _MAX_COORD_M:
        raise InputError(
            f"clearance field points lie beyond {_MAX_COORD_M:g} m from the map origin"
        )
    if len(pts) == 0:
        return _empty_field(float(voxel_m))
    s = float(voxel_m)
    while True:
        lo_cell = np.floor((lo_m - pad_m) / s)
        hi_cell = np.floor((hi_m + pad_m) / s) + 2.0  # exclusive, one spare cell against rounding
        dims = hi_cell - lo_cell
        longest = float(np.max(dims)) / _k.EDT_INT_MAX_CELLS
        if float(np.prod(dims)) <= max_cells and longest <= 1.0:
            break
        s *= max(1.01, (float(np.prod(dims)) / max_cells) ** (1.0 / 3.0), longest)
    origin = lo_cell * s
    nx, ny, nz = (int(v) for v in dims)
    # points by column, then height (a counting sort in numba, not np.lexsort)
    points, col_start, col_zlo, col_zhi, runs, run_col, ok = _k.sort_columns(
        pts, np.ascontiguousarray(origin), s, nx, ny, nz
    )
    if not ok:
        raise InputError(
            "clearance field: points fall outside their own grid (coordinates too "
            "large for the voxel?)"
        )
    ncol = nx * ny
    run_start = np.searchsorted(run_col, np.arange(ncol + 1)).astype(np.int64)
    n_filled = int(np.sum(runs[:, 1] - runs[:, 0] + 1)) if len(runs) else 0
    # dense EDT of obstacle cells
    cap_cells = 65.536 / s
    cap2 = int(min(math.ceil(cap_cells * cap_cells) + 1, 2**31 - 1))
    cap_mm = int(min(_k.MM_CAP, math.floor(math.sqrt(cap2) * s * 1000.0)))
    edt = _k.edt_mm(col_zlo, col_zhi, nx, ny, nz, s, np.int32(cap2), cap_mm)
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
    arrays = (
        origin,
        edt,
        points,
        col_start,
        col_zlo,
        col_zhi,
        run_start,
        runs,
        block_z,
        ob_lo,
        ob_hi,
    )
    _freeze(*arrays)
    return ClearanceField(
        s,
        origin,
        (nx, ny, nz),
        len(pts),
        n_filled,
        edt,
        points,
        col_start,
        col_zlo,
        col_zhi,
        run_start,
        runs,
        block_z,
        ob_lo,
        ob_hi,
    )


def _block_ranges(col_zlo: np.ndarray, col_zhi: np.ndarray, nx: int, ny: int) -> np.ndarray:
    """(ceil(nx / B), ceil(ny / B), 2) int32 lowest / highest obstacle cell of each block of
    B x B columns (B = ``_clearance_kernels.BLOCK``), -1 for empty blocks."""
    b = _k.BLOCK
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
# public queries


def _check_points(pts: np.ndarray, name: str) -> np.ndarray:
    try:
        p = np.asarray(pts, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} are not numeric (M, 3) ENU metres: {exc}") from exc
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"{name} has shape {p.shape}; expected (M, 3) ENU metres")
    # one reduction for both checks (a NaN makes the max NaN, which fails the comparison)
    if p.size and not float(np.max(np.abs(p))) <= _MAX_COORD_M:
        if not np.all(np.isfinite(p)):
            raise InputError(f"{name} contain NaN or inf")
        raise InputError(f"{name} lie beyond {_MAX_COORD_M:g} m from the map origin")
    return np.ascontiguousarray(p)


def _check_distance(value: float, name: str) -> float:
    if not (
        isinstance(value, (int, float, np.floating, np.integer))
        and not isinstance(value, bool)
        and math.isfinite(value)
        and 0 <= value <= _MAX_COORD_M
    ):
        raise InputError(f"{name} = {value!r}; expected a distance in [0, {_MAX_COORD_M:g}] metres")
    return float(value)


def _args(field: ClearanceField) -> tuple[Any, ...]:
    return (
        field.origin_enu_m,
        field.voxel_m,
        field.shape,
        field.edt_mm,
        field.points,
        field.col_start,
        field.col_zlo,
        field.col_zhi,
        field.run_start,
        field.runs,
        field.block_z,
        field.obstacle_lo_m,
        field.obstacle_hi_m,
    )


def kernel_args(field: ClearanceField) -> tuple[Any, ...]:
    """The field's arrays in the order the kernels of ``_clearance_kernels`` take them (``F``),
    for planner code that fuses several queries in one kernel of its own (the planner's
    graph, ``_stage_kernels.edge_masks``). Such a caller checks what these functions check:
    points finite and within ``MAX_COORD_M`` of the origin, and an empty field (every query
    clear) handled apart."""
    return _args(field)


MAX_COORD_M = _MAX_COORD_M  # |coordinate| bound of every query point (metres)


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
    return _k.lower_bounds(
        q, field.origin_enu_m, field.voxel_m, field.edt_mm, field.obstacle_lo_m, field.obstacle_hi_m
    )


def nearest_obstacle(
    field: ClearanceField, pts: np.ndarray, radius_m: float
) -> tuple[np.ndarray, np.ndarray]:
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
    return _k.nearest_kernel(q, r, f[0], f[1], f[2], *f[3:])


class FieldNearest:
    """``nearest_obstacle(field, ., radius_m)`` as a ``planner.safety.NearestFn`` (the radius
    checked once). ``query_trusted`` answers for points its caller made itself (finite
    float64 (M, 3) C arrays, e.g. the safety check's samples of a checked trajectory)
    without checking them again: the same kernel, the same answer, fresh arrays."""

    __slots__ = ("field", "radius_m", "_args")

    def __init__(self, field: ClearanceField, radius_m: float) -> None:
        self.field = field
        self.radius_m = _check_distance(radius_m, "radius_m")
        self._args = _args(field)

    def __call__(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return nearest_obstacle(self.field, pts, self.radius_m)

    def query_trusted(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.field.empty or pts.shape[0] == 0:
            return np.full(pts.shape[0], np.inf), np.full((pts.shape[0], 3), np.nan)
        f = self._args
        return _k.nearest_kernel(pts, self.radius_m, f[0], f[1], f[2], *f[3:])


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
    return _k.points_clear_kernel(q, c, *f)


def segments_clear(
    field: ClearanceField,
    a: np.ndarray,
    b: np.ndarray,
    clearance_m: float,
    *,
    skip_blocked_start: bool = False,
) -> np.ndarray:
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
    return _k.segments_kernel(pa, pb, c, bool(skip_blocked_start), *_args(field))


def pairs_clear(
    field: ClearanceField, a: np.ndarray, b: np.ndarray, clearance_m: float
) -> np.ndarray:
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
    return _k.pairs_kernel(pa, pb, c, *_args(field))
