"""planner.clearance against brute force: numpy over every map point and every filled cube.

The filled cubes are recomputed here from the points and the field's grid (origin, voxel)
with the definition of BRIEF/issue 7 (in each column, the point-free cells strictly between
the lowest and highest cell holding a point), independently of the field's own bookkeeping.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from darhp.planner.clearance import (
    ClearanceField,
    build_clearance_field,
    distance_lower_bound,
    nearest_obstacle,
    pairs_clear,
    points_clear,
    segments_clear,
)
from darhp.planner.errors import InputError
from darhp.sim.world.synthetic import box_surface

# ---------------------------------------------------------------------------------------------
# scenes and brute force


def ground(x0, x1, y0, y1, spacing, rng):
    gx, gy = np.meshgrid(np.arange(x0, x1, spacing), np.arange(y0, y1, spacing))
    z = rng.uniform(0.0, 0.05, gx.size)
    return np.column_stack([gx.ravel(), gy.ravel(), z])


def scene(seed: int) -> np.ndarray:
    """Ground, a house-like box, a wall, a floating crown and loose random points."""
    rng = np.random.default_rng(seed)
    parts = [
        ground(-6.0, 6.0, -6.0, 6.0, 0.4, rng),
        box_surface([-3.0, -2.0, 0.0], [0.0, 1.0, 2.5], rng, spacing_m=0.35),
        box_surface([2.0, -4.0, 0.0], [2.3, 2.0, 2.0], rng, spacing_m=0.3),
        box_surface([1.0, 3.0, 2.5], [3.0, 5.0, 4.0], rng, spacing_m=0.4),  # crown over the ground
        rng.uniform([-6, -6, 0], [6, 6, 5], (60, 3)),
    ]
    return np.concatenate(parts)


def filled_cubes(xyz: np.ndarray, field: ClearanceField) -> np.ndarray:
    """(F, 3) lower corners of the filled cubes of ``xyz`` on ``field``'s grid."""
    s = field.voxel_m
    cells = np.floor((np.asarray(xyz, np.float64) - field.origin_enu_m) / s).astype(np.int64)
    cols: dict[tuple[int, int], set[int]] = {}
    for ix, iy, iz in cells:
        cols.setdefault((int(ix), int(iy)), set()).add(int(iz))
    out = []
    for (ix, iy), zs in cols.items():
        for z in range(min(zs) + 1, max(zs)):
            if z not in zs:
                out.append((ix, iy, z))
    if not out:
        return np.zeros((0, 3))
    return np.asarray(out, np.float64) * s + field.origin_enu_m


def brute_distance(xyz, cubes_lo, s, q):
    """(M,) exact d(q) over points and cubes, and (M, 3) the nearest point of O."""
    q = np.asarray(q, np.float64)
    dp, ip = cKDTree(np.asarray(xyz, np.float64)).query(q)
    near = np.asarray(xyz, np.float64)[ip]
    d = dp
    if len(cubes_lo):
        lo = cubes_lo[None, :, :]
        clamped = np.clip(q[:, None, :], lo, lo + s)
        dc = np.linalg.norm(q[:, None, :] - clamped, axis=2)
        j = np.argmin(dc, axis=1)
        dcm = dc[np.arange(len(q)), j]
        better = dcm < d
        d = np.where(better, dcm, d)
        near = np.where(better[:, None], clamped[np.arange(len(q)), j], near)
    return d, near


def brute_segment_min(xyz, cubes_lo, s, a, b, n_box=400, reach=3.0):
    """Min over segment a -> b of d: exact over the points (closed form); over the cubes on
    ``n_box`` + 1 samples, returned with its error bound (half the sample spacing). Cubes
    farther than ``reach`` from the segment's bounding box are left out, so the value is exact
    (up to the sampling) only where it is below ``reach``."""
    p = np.asarray(xyz, np.float64)
    dvec = b - a
    dd = float(dvec @ dvec)
    t = np.clip(((p - a) @ dvec) / dd, 0.0, 1.0) if dd > 0 else np.zeros(len(p))
    dpts = float(np.min(np.linalg.norm(a + t[:, None] * dvec - p, axis=1)))
    if not len(cubes_lo):
        return dpts, 0.0
    lo_seg, hi_seg = np.minimum(a, b), np.maximum(a, b)
    gap = np.maximum(0.0, np.maximum(cubes_lo - hi_seg, lo_seg - (cubes_lo + s)))
    cubes_lo = cubes_lo[np.linalg.norm(gap, axis=1) < reach]
    if not len(cubes_lo):
        return dpts, 0.0
    ts = np.linspace(0.0, 1.0, n_box + 1)
    samples = a + ts[:, None] * dvec
    lo = cubes_lo[None]
    dc = np.linalg.norm(samples[:, None, :] - np.clip(samples[:, None, :], lo, lo + s), axis=2)
    return min(dpts, float(dc.min())), 0.5 * math.sqrt(dd) / n_box


@pytest.fixture(scope="module", params=[(0, 0.25), (1, 0.5), (2, 0.3)])
def world(request):
    seed, voxel = request.param
    xyz = scene(seed)
    field = build_clearance_field(xyz, voxel_m=voxel, pad_m=1.0)
    cubes = filled_cubes(xyz, field)
    return xyz, field, cubes


# ---------------------------------------------------------------------------------------------
# build


def test_build_bookkeeping(world):
    xyz, field, cubes = world
    assert field.n_points == len(xyz)
    assert field.n_filled_cells == len(cubes) > 0  # the house and the crown columns fill
    assert field.nbytes >= field.edt_mm.nbytes + field.points.nbytes
    assert field.edt_mm.shape == field.shape
    assert not field.points.flags.writeable and not field.edt_mm.flags.writeable
    # the origin is a multiple of the voxel (the same map gives the same filled cells)
    k = field.origin_enu_m / field.voxel_m
    np.testing.assert_allclose(k, np.round(k), atol=1e-9)


def test_edt_against_brute_force():
    """The stored EDT is the floor (mm) of the centre-to-nearest-obstacle-cell-centre
    distance: brute force over every obstacle cell."""
    rng = np.random.default_rng(5)
    xyz = np.concatenate(
        [box_surface([0, 0, 0], [1.0, 1.0, 1.5], rng, spacing_m=0.2), rng.uniform(-2, 3, (20, 3))]
    )
    f = build_clearance_field(xyz, voxel_m=0.25, pad_m=0.6)
    s = f.voxel_m
    occ = np.unique(np.floor((xyz - f.origin_enu_m) / s).astype(np.int64), axis=0)
    filled = np.round((filled_cubes(xyz, f) - f.origin_enu_m) / s).astype(np.int64)
    obst = np.concatenate([occ, filled]).astype(np.float64)
    grid = np.stack(np.meshgrid(*[np.arange(n) for n in f.shape], indexing="ij"), -1)
    grid = grid.reshape(-1, 3).astype(np.float64)
    dist, _ = cKDTree(obst).query(grid)
    expect = np.floor(dist * s * 1000.0 + 1e-9)
    got = f.edt_mm.reshape(-1).astype(np.float64)
    assert np.all(np.abs(got - expect) <= 1.0)  # floor of a float64 product: at most 1 mm off
    assert np.all(got <= dist * s * 1000.0 + 1e-6)  # and never above the true distance


def test_edt_is_the_integer_brute_force_exactly():
    """Each cell holds floor(sqrt(D2) * voxel * 1000) mm, D2 the exact integer squared cell
    distance to the nearest obstacle cell (points' cells and the filled cells between them
    in a column), on grids whose x, y and z extents differ."""
    rng = np.random.default_rng(31)
    for voxel, pad in ((0.25, 0.6), (0.4, 1.3)):
        xyz = np.concatenate(
            [
                box_surface([0, 0, 0], [1.0, 1.4, 1.5], rng, spacing_m=0.2),
                rng.uniform([-2, -1, 0], [3, 2, 4], (15, 3)),
            ]
        )
        f = build_clearance_field(xyz, voxel_m=voxel, pad_m=pad)
        nx, ny, nz = f.shape
        zlo = f.col_zlo.reshape(nx, ny)
        zhi = f.col_zhi.reshape(nx, ny)
        obst = np.array(
            [
                (x, y, z)
                for x in range(nx)
                for y in range(ny)
                if zlo[x, y] >= 0
                for z in range(zlo[x, y], zhi[x, y] + 1)
            ]
        )
        grid = np.stack(np.meshgrid(*[np.arange(n) for n in f.shape], indexing="ij"), -1)
        d2 = np.full(f.shape, np.iinfo(np.int64).max)
        for o in obst:
            d2 = np.minimum(d2, ((grid - o) ** 2).sum(axis=-1))
        want = np.minimum(np.floor(np.sqrt(d2.astype(np.float64)) * (f.voxel_m * 1000.0)), 65535)
        np.testing.assert_array_equal(f.edt_mm, want.astype(np.uint16))


def _dt1d_float(f: np.ndarray) -> np.ndarray:
    """The float64 Felzenszwalb-Huttenlocher transform the field used before the integer
    one (division for the parabola intersections; inf = no site), in plain Python."""
    n = len(f)
    v = np.zeros(n, np.int64)
    z = np.zeros(n + 1)
    k = -1
    for q in range(n):
        if f[q] == np.inf:
            continue
        if k < 0:
            k, v[0], z[0], z[1] = 0, q, -np.inf, np.inf
            continue
        while True:
            s = ((f[q] + q * q) - (f[v[k]] + v[k] * v[k])) / (2.0 * (q - v[k]))
            if s <= z[k]:
                k -= 1
            else:
                break
        k += 1
        v[k], z[k], z[k + 1] = q, s, np.inf
    if k < 0:
        return np.full(n, np.inf)
    d = np.empty(n)
    k = 0
    for q in range(n):
        while z[k + 1] < q:
            k += 1
        d[q] = (q - v[k]) ** 2 + f[v[k]]
    return d


def _edt_mm_float(lo, hi, nx, ny, nz, voxel_m, cap2, cap_mm) -> np.ndarray:
    """The former ``_clearance_kernels.edt_mm``: closed-form z pass, float64 transforms
    along y, then x, capped at cap2 (squared cells) and cap_mm."""
    g = np.empty((nz, ny, nx))
    for x in range(nx):
        for k in range(nz):
            f = np.full(ny, np.inf)
            for y in range(ny):
                c = x * ny + y
                if lo[c] >= 0:
                    dz = lo[c] - k if k < lo[c] else (k - hi[c] if k > hi[c] else 0)
                    if dz * dz < cap2:
                        f[y] = float(dz * dz)
            d = _dt1d_float(f)
            g[k, :, x] = np.where(d >= cap2, cap2, d)
    out = np.empty((nx, ny, nz), np.uint16)
    for y in range(ny):
        for k in range(nz):
            d = _dt1d_float(np.where(g[k, y] >= cap2, np.inf, g[k, y]))
            mm = np.floor(np.sqrt(np.where(d >= cap2, 0.0, d)) * (voxel_m * 1000.0))
            out[:, y, k] = np.where(d >= cap2, cap_mm, np.minimum(mm, cap_mm))
    return out


def test_integer_edt_is_the_float_transform_cell_for_cell():
    """``edt_mm`` (exact integer Felzenszwalb-Huttenlocher, millimetres from a table)
    against the float64 transform it replaced: random column intervals with empty columns
    and whole empty lines, on uneven grids, with a cap that bites (the table) and one that
    does not (no table)."""
    from darhp.planner import _clearance_kernels as ck

    rng = np.random.default_rng(17)
    for nx, ny, nz, p_empty in ((23, 31, 17, 0.3), (40, 9, 26, 0.9), (5, 64, 3, 0.0)):
        lo = rng.integers(0, nz, nx * ny).astype(np.int32)
        hi = np.minimum(lo + rng.integers(0, 4, nx * ny), nz - 1).astype(np.int32)
        empty = rng.random(nx * ny) < p_empty
        empty.reshape(nx, ny)[nx // 2, :] = True  # a line without any site
        lo[empty] = -1
        hi[empty] = -1
        for cap2 in (2**31 - 1, 40):
            cap_mm = int(min(ck.MM_CAP, math.floor(math.sqrt(cap2) * 0.3 * 1000.0)))
            args = (lo, hi, nx, ny, nz, 0.3, np.int32(cap2), cap_mm)
            np.testing.assert_array_equal(ck.edt_mm(*args), _edt_mm_float(*args))


def test_a_grid_axis_stays_within_the_integer_edt():
    """A map so long and thin that one axis would exceed ``EDT_INT_MAX_CELLS`` cells gets
    a coarser voxel (as for ``max_cells``), and its EDT is still the brute force."""
    from darhp.planner import _clearance_kernels as ck

    xyz = np.column_stack([np.linspace(0.0, 30.0, 7), np.zeros(7), np.zeros(7)])
    f = build_clearance_field(xyz, voxel_m=1e-5, pad_m=0.0, max_cells=2**24)
    assert max(f.shape) <= ck.EDT_INT_MAX_CELLS and f.voxel_m > 1e-5
    occ = np.floor((xyz - f.origin_enu_m) / f.voxel_m)
    cx = np.arange(f.shape[0])[::5000]
    d2 = ((cx[:, None] - occ[None, :, 0]) ** 2).min(axis=1)
    # the field's cap on squared cell distances (2**31 - 1 here) and its millimetres
    cap2 = min(math.ceil((65.536 / f.voxel_m) ** 2) + 1, 2**31 - 1)
    cap_mm = min(ck.MM_CAP, math.floor(math.sqrt(cap2) * f.voxel_m * 1000.0))
    mm = np.minimum(np.floor(np.sqrt(d2) * f.voxel_m * 1000.0), cap_mm)
    want = np.where(d2 >= cap2, cap_mm, mm)
    np.testing.assert_array_equal(f.edt_mm[cx, 0, 0], want)


def test_long_columns_sort_as_the_lexsort_reference():
    """Columns of over 32 points take the bucket sort (or, where its buckets crowd, the merge
    sort): uniform tall columns, a dense cluster with outliers, one height repeated, exact
    ties in z, all in random input order; the order is ``np.lexsort((z, column))``."""
    rng = np.random.default_rng(23)
    tall = np.column_stack([np.full(500, 0.1), np.full(500, 0.1), rng.uniform(0, 6, 500)])
    cluster = np.column_stack(
        [
            np.full(300, 0.6),
            np.full(300, 0.1),
            np.r_[rng.normal(1.0, 1e-4, 290), rng.uniform(0, 6, 10)],
        ]
    )
    flat = np.column_stack([rng.uniform(1.0, 1.2, (80, 2)), np.full(80, 2.0)])
    ties = np.column_stack([rng.uniform(0.01, 0.24, (200, 2)), rng.integers(0, 8, 200) * 0.5])
    pts = np.concatenate([tall, cluster, flat, ties, rng.uniform(-1, 2, (100, 3))])
    pts = pts[rng.permutation(len(pts))]
    f = build_clearance_field(pts, voxel_m=0.25, pad_m=0.5)
    _, ny, _ = f.shape
    cells = np.floor((pts - f.origin_enu_m) / f.voxel_m).astype(np.int64)
    col = cells[:, 0] * ny + cells[:, 1]
    assert np.bincount(col).max() > 32
    order = np.lexsort((pts[:, 2], col))
    np.testing.assert_array_equal(f.points, pts[order])


def test_empty_map_is_free():
    f = build_clearance_field(np.zeros((0, 3)))
    assert f.empty and f.n_points == 0 and f.n_filled_cells == 0
    q = np.random.default_rng(0).uniform(-10, 10, (7, 3))
    assert np.all(np.isinf(distance_lower_bound(f, q)))
    d, near = nearest_obstacle(f, q, 5.0)
    assert np.all(np.isinf(d)) and np.all(np.isnan(near))
    assert points_clear(f, q, 1.0).all()
    assert segments_clear(f, q, q[:3], 1.0, skip_blocked_start=True).all()
    assert pairs_clear(f, q, q[::-1], 1.0).all()


@pytest.mark.parametrize(
    "bad",
    [np.zeros((4, 2)), np.zeros(3), np.array([[0.0, np.nan, 1.0]]), np.array([[0.0, np.inf, 1.0]])],
)
def test_bad_map_raises(bad):
    with pytest.raises(InputError, match="clearance field points"):
        build_clearance_field(bad)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"voxel_m": 0.0},
        {"voxel_m": -1.0},
        {"voxel_m": math.nan},
        {"pad_m": -0.1},
        {"max_cells": 0},
        {"max_cells": 63},
        {"pad_m": math.inf},
    ],
)
def test_bad_sizes_raise(kwargs):
    with pytest.raises(InputError):
        build_clearance_field(np.zeros((3, 3)), **kwargs)


def test_nan_queries_raise(world):
    _, field, _ = world
    bad = np.array([[0.0, 0.0, np.nan]])
    ok = np.zeros((1, 3))
    with pytest.raises(InputError, match="NaN"):
        points_clear(field, bad, 1.0)
    with pytest.raises(InputError, match="NaN"):
        distance_lower_bound(field, bad)
    with pytest.raises(InputError, match="NaN"):
        nearest_obstacle(field, bad, 1.0)
    with pytest.raises(InputError, match="NaN"):
        segments_clear(field, ok, bad, 1.0)
    with pytest.raises(InputError, match="NaN"):
        pairs_clear(field, bad, ok, 1.0)
    with pytest.raises(InputError, match="shape"):
        points_clear(field, np.zeros((2, 4)), 1.0)
    with pytest.raises(InputError, match="equal shapes"):
        pairs_clear(field, np.zeros((2, 3)), np.zeros((3, 3)), 1.0)
    with pytest.raises(InputError, match="clearance_m"):
        points_clear(field, ok, -1.0)
    with pytest.raises(InputError, match="clearance_m"):
        points_clear(field, ok, math.inf)
    with pytest.raises(InputError, match="radius_m"):
        nearest_obstacle(field, ok, math.nan)
    with pytest.raises(InputError, match="beyond"):
        pairs_clear(field, ok, np.array([[1e300, 0.0, 0.0]]), 1.0)
    with pytest.raises(InputError, match="not numeric"):
        points_clear(field, [["a", "b", "c"]], 1.0)
    with pytest.raises(InputError, match="beyond"):
        build_clearance_field(np.array([[0.0, 0.0, 0.0], [2e7, 0.0, 0.0]]))


# ---------------------------------------------------------------------------------------------
# points


def queries(rng, n):
    """Queries over the scene and a bit beyond its grid (outside-the-grid path too)."""
    return rng.uniform([-8, -8, -1.5], [8, 8, 6.5], (n, 3))


def test_lower_bound_certified_and_tight(world):
    xyz, field, cubes = world
    q = queries(np.random.default_rng(11), 1500)
    d, _ = brute_distance(xyz, cubes, field.voxel_m, q)
    lb = distance_lower_bound(field, q)
    assert np.all(lb <= d)
    # inside the grid the bound loses at most 2 sqrt(3) voxel + 1 mm (lb = D - h - |u| and
    # d <= D + h + |u| + 1 mm, h and |u| each at most half the cell diagonal)
    inside = np.all(
        (q > field.origin_enu_m) & (q < field.origin_enu_m + np.array(field.shape) * field.voxel_m),
        axis=1,
    )
    near = inside & (d < 60.0)
    assert near.sum() > 1000
    assert np.all(d[near] - lb[near] <= 2.0 * math.sqrt(3) * field.voxel_m + 1e-3 + 1e-6)


def test_nearest_obstacle_exact(world):
    xyz, field, cubes = world
    q = queries(np.random.default_rng(12), 1500)
    d_bf, near_bf = brute_distance(xyz, cubes, field.voxel_m, q)
    for radius in (0.3, 1.0, 2.5):
        d, near = nearest_obstacle(field, q, radius)
        hit = d_bf < radius
        assert hit.any() and (~hit).any()
        np.testing.assert_array_equal(np.isfinite(d), hit)
        np.testing.assert_allclose(d[hit], d_bf[hit], rtol=0, atol=1e-12)
        assert np.all(np.isnan(near[~hit]))
        # the returned point is at the returned distance and is a point of O
        np.testing.assert_allclose(np.linalg.norm(near[hit] - q[hit], axis=1), d[hit], atol=1e-12)
        on_point = cKDTree(xyz).query(near[hit])[0] < 1e-12
        in_cube = np.zeros(hit.sum(), bool)
        if len(cubes):
            lo = cubes[None]
            in_cube = np.any(
                np.all(
                    (near[hit][:, None] >= lo - 1e-12)
                    & (near[hit][:, None] <= lo + field.voxel_m + 1e-12),
                    axis=2,
                ),
                axis=1,
            )
        assert np.all(on_point | in_cube)
        # where it is unique, it is the brute-force nearest
        same = np.linalg.norm(near[hit] - near_bf[hit], axis=1) < 1e-9
        assert same.mean() > 0.95


def test_points_clear_exact_and_at_the_boundary(world):
    xyz, field, cubes = world
    q = queries(np.random.default_rng(13), 1500)
    d, _ = brute_distance(xyz, cubes, field.voxel_m, q)
    for c in (0.5, 1.0, 1.7):
        np.testing.assert_array_equal(points_clear(field, q, c), d >= c)
    # exactly at the boundary: clearance = d(q) +- 1e-9 flips the answer
    sel = (d > 0.05) & (d < 3.0)
    for qi, di in zip(q[sel][:200], d[sel][:200], strict=True):
        assert points_clear(field, qi[None], di - 1e-9)[0]
        assert not points_clear(field, qi[None], di + 1e-9)[0]


def test_house_interior_is_not_free():
    """A closed box of surface points: its inside is filled, so a point in the middle of the
    house, 1.5 m from every wall point, is not clear at 1 m, and d there is 0."""
    rng = np.random.default_rng(3)
    house = box_surface([-3, -3, 0], [3, 3, 3], rng, spacing_m=0.2)
    xyz = np.concatenate([house, ground(-8, 8, -8, 8, 0.3, rng)])
    f = build_clearance_field(xyz, voxel_m=0.25)
    centre = np.array([[0.0, 0.0, 1.5]])
    assert cKDTree(xyz).query(centre)[0][0] > 1.4  # far from every point ...
    d, near = nearest_obstacle(f, centre, 2.0)
    assert d[0] == 0.0 and np.allclose(near[0], centre[0])  # ... but inside a filled cube
    assert not points_clear(f, centre, 1.0)[0]
    # a segment across the house is blocked, one over the roof is clear
    a, b = np.array([[-5.0, 0.0, 1.5]]), np.array([[5.0, 0.0, 1.5]])
    assert not segments_clear(f, a, b, 1.0)[0, 0]
    up = np.array([0.0, 0.0, 3.0])
    assert segments_clear(f, a + up, b + up, 1.0)[0, 0]
    # outside: 2 m from the wall and 2 m above the ground is clear
    assert points_clear(f, np.array([[5.0, 0.0, 2.0]]), 1.0)[0]


def test_float32_points_and_voxel_growth():
    rng = np.random.default_rng(4)
    xyz = scene(4).astype(np.float32)  # an RgbCloud's xyz
    f = build_clearance_field(xyz, voxel_m=0.1, pad_m=1.0, max_cells=50_000)
    assert f.voxel_m > 0.1 and np.prod(f.shape) <= 50_000
    assert f.points.dtype == np.float64
    cubes = filled_cubes(xyz, f)
    assert f.n_filled_cells == len(cubes)
    q = queries(rng, 800)
    d, _ = brute_distance(xyz.astype(np.float64), cubes, f.voxel_m, q)
    np.testing.assert_array_equal(points_clear(f, q, 1.0), d >= 1.0)
    dn, _ = nearest_obstacle(f, q, 1.5)
    np.testing.assert_allclose(dn[d < 1.5], d[d < 1.5], atol=1e-12)
    assert np.all(np.isinf(dn[d >= 1.5]))


def test_far_queries_outside_the_grid(world):
    xyz, field, cubes = world
    q = np.array([[100.0, 0.0, 1.0], [0.0, -70.0, 20.0], [0.0, 0.0, -40.0]])
    d, _ = brute_distance(xyz, cubes, field.voxel_m, q)
    lb = distance_lower_bound(field, q)
    assert np.all(lb <= d) and np.all(lb > 0.5 * d)
    assert points_clear(field, q, 10.0).all()
    dn, _ = nearest_obstacle(field, q, 200.0)
    np.testing.assert_allclose(dn, d, atol=1e-12)
    # a long segment from far outside through the scene is blocked
    assert not pairs_clear(field, q[:1], np.array([[-100.0, 0.0, 1.0]]), 0.5)[0]


# ---------------------------------------------------------------------------------------------
# segments


def random_segments(rng, n, length=3.5):
    a = rng.uniform([-7, -7, 0.5], [7, 7, 5.0], (n, 3))
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return a, a + rng.uniform(0.2, length, (n, 1)) * u


def test_segments_against_brute_force(world):
    xyz, field, cubes = world
    rng = np.random.default_rng(21)
    a, b = random_segments(rng, 12)
    c = 1.0
    got = segments_clear(field, a, b, c)
    assert got.shape == (12, 12)
    n_checked = 0
    for j in range(12):
        for k in range(12):
            m, err = brute_segment_min(xyz, cubes, field.voxel_m, a[j], b[k])
            if m - err >= c:
                assert got[j, k], (j, k, m)
            elif m < c:
                assert not got[j, k], (j, k, m)
            n_checked += 1
    assert 0 < got.sum() < got.size  # the scene makes both answers happen


def test_pairs_against_brute_force_and_segments(world):
    xyz, field, cubes = world
    rng = np.random.default_rng(22)
    a, b = random_segments(rng, 150, length=5.0)
    brute = [brute_segment_min(xyz, cubes, field.voxel_m, a[k], b[k]) for k in range(len(a))]
    for c in (0.4, 1.0):
        got = pairs_clear(field, a, b, c)
        for k, (m, err) in enumerate(brute):
            if m - err >= c:
                assert got[k], (k, m)
            elif m < c:
                assert not got[k], (k, m)
        assert 0 < got.sum() < len(got)
    full = segments_clear(field, a[:20], b[:20], 1.0)
    np.testing.assert_array_equal(np.diag(full), pairs_clear(field, a[:20], b[:20], 1.0))


def test_segment_exact_at_the_boundary():
    """Points only (one point per column, so no fills): the segment's exact distance is
    closed-form, so a clearance of that distance +- 1e-9 decides, grazing segments included."""
    rng = np.random.default_rng(8)
    xyz = rng.uniform(-3, 3, (600, 3))
    _, first = np.unique(np.floor(xyz[:, :2] / 0.25).astype(np.int64), axis=0, return_index=True)
    xyz = xyz[first]
    f = build_clearance_field(xyz, voxel_m=0.25, pad_m=1.0)
    assert f.n_filled_cells == 0
    a, b = random_segments(rng, 150, length=3.0)
    for k in range(len(a)):
        m, _ = brute_segment_min(xyz, np.zeros((0, 3)), f.voxel_m, a[k], b[k])
        assert pairs_clear(f, a[k : k + 1], b[k : k + 1], max(m - 1e-9, 0.0))[0]
        assert not pairs_clear(f, a[k : k + 1], b[k : k + 1], m + 1e-9)[0]
    # and grazing: a segment passing one point sideways at exactly r
    p = xyz[0]
    u = np.array([1.0, 0.0, 0.0])
    n = np.array([0.0, 0.6, 0.8])
    r = 0.05
    if nearest_obstacle(f, (p + r * n)[None], 1.0)[0][0] >= r - 1e-12:
        a1, b1 = p + r * n - 0.1 * u, p + r * n + 0.1 * u
        m, _ = brute_segment_min(xyz, np.zeros((0, 3)), f.voxel_m, a1, b1)
        assert pairs_clear(f, a1[None], b1[None], m - 1e-9)[0]
        assert not pairs_clear(f, a1[None], b1[None], m + 1e-9)[0]


def test_segment_corner_of_a_filled_cube():
    """One column with points at the bottom and the top cell only: the cells between are
    filled cubes; a segment passing a cube's edge diagonally is decided by the exact
    segment-box distance."""
    s = 0.5
    xyz = np.array([[0.25, 0.25, 0.25], [0.25, 0.25, 2.25]])  # cells z 0 and 4 (origin 0)
    f = build_clearance_field(xyz, voxel_m=s, pad_m=2.0)
    assert f.n_filled_cells == 3
    # the filled cubes span x, y in [0, 0.5], z in [0.5, 2.0]; pass the edge x = y = 0.5 at
    # distance r along the direction (1, -1, 0) / sqrt(2), perpendicular to the edge
    r = 0.3
    off = 0.5 + r / math.sqrt(2.0)
    a = np.array([[off - 2.0, off + 2.0, 1.2]])
    b = np.array([[off + 2.0, off - 2.0, 1.2]])
    assert pairs_clear(f, a, b, r - 1e-9)[0]
    assert not pairs_clear(f, a, b, r + 1e-9)[0]


def test_skip_blocked_start(world):
    """Accepted iff min over the segment of d >= min(c, d(a)) and d(b) >= c (brute force)."""
    xyz, field, cubes = world
    rng = np.random.default_rng(31)
    c = 1.0
    # starts near the map (inside the margin, some inside filled cubes), ends anywhere
    a = xyz[rng.choice(len(xyz), 10, replace=False)] + rng.normal(0, 0.4, (10, 3))
    b = rng.uniform([-7, -7, 0.5], [7, 7, 5.0], (10, 3))
    got = segments_clear(field, a, b, c, skip_blocked_start=True)
    da, _ = brute_distance(xyz, cubes, field.voxel_m, a)
    db, _ = brute_distance(xyz, cubes, field.voxel_m, b)
    assert (da < c).sum() >= 5
    for j in range(10):
        thr = min(c, da[j])
        for k in range(10):
            m, err = brute_segment_min(xyz, cubes, field.voxel_m, a[j], b[k])
            if db[k] < c:
                assert not got[j, k]
            elif m - err >= thr:
                assert got[j, k], (j, k, m, thr)
            elif m < thr - 1e-6:
                assert not got[j, k], (j, k, m, thr)
    # without the flag, a start inside the margin blocks every segment
    assert not segments_clear(field, a[da < c], b, c).any()
