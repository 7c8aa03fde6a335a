"""Compiled (numba) kernels behind ``planner.clearance``.

Private module: ``planner.clearance`` builds the field and validates every query, then calls
these with the field's arrays passed one by one (``F`` in the signatures below: origin,
voxel, shape, EDT, points, column index, column z-ranges, filled runs, block z-ranges,
obstacle bounding box). Every kernel is ``nogil`` (a planner thread does not hold the GIL)
and cached; the tests check them against brute force through the public functions.
``_stage_kernels.edge_masks`` calls the point, segment and pair kernels from a kernel of its
own, and numba's cache does not follow edits across files: after editing this file, clear the
numba cache (or touch ``_stage_kernels.py``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

MM_CAP = 65535  # uint16 cap of the stored distances, millimetres
EPS_M = 1e-7  # slack on the bounds against float rounding (metres); exact paths do not use it
START_TOL_M = 1e-9  # skip_blocked_start: the start's own distance, minus rounding
MAX_PIECE = 8  # longest exactly checked piece of a segment, voxels
BLOCK = 4  # columns per side of the blocks whose obstacle z-range prunes whole blocks


# ---------------------------------------------------------------------------------------------
# build: the distance transform


EDT_INT_MAX_CELLS = 1 << 20  # longest axis for dt1d_int: its products stay below 2**62
EDT_MM_TABLE = 1 << 20  # edt_mm looks the millimetres up in a table below this cap2


@njit(cache=True, nogil=True)
def dt1d_int(f, n, d, v, h, zn, zd):  # pragma: no cover - compiled
    """Felzenszwalb-Huttenlocher 1-D squared distance transform in exact integer
    arithmetic: the lower envelope of the parabolas (q - p)**2 + f[p] over the sites p with
    f[p] >= 0 (int64; -1: no site), evaluated at q = 0..n-1 into d[:n] int64 (-1
    everywhere when there is no site). The envelope's parabolas are v[:k+1] with heights h = f[p] + p*p; the boundary between envelope
    parabolas j-1 and j is the fraction zn[j] / zd[j] (zd > 0), compared by cross
    multiplication: no division, no rounding. Needs n <= EDT_INT_MAX_CELLS and
    f < 2**31 (|products| < 2**62). v, h, zn, zd: (n,) int64 scratch."""
    k = -1
    for q in range(n):
        fq = f[q]
        if fq < 0:
            continue
        hq = fq + q * q
        if k < 0:
            k = 0
            v[0] = q
            h[0] = hq
            continue
        num = hq - h[k]
        den = 2 * (q - v[k])
        while k > 0 and num * zd[k] <= zn[k] * den:
            k -= 1
            num = hq - h[k]
            den = 2 * (q - v[k])
        k += 1
        v[k] = q
        h[k] = hq
        zn[k] = num
        zd[k] = den
    if k < 0:
        for q in range(n):
            d[q] = -1
        return
    m = k
    k = 0
    nxt_n = zn[1] if m > 0 else 0
    nxt_d = zd[1] if m > 0 else 1
    for q in range(n):
        while k < m and nxt_n < q * nxt_d:
            k += 1
            if k < m:
                nxt_n = zn[k + 1]
                nxt_d = zd[k + 1]
        dq = q - v[k]
        d[q] = dq * dq + (h[k] - v[k] * v[k])


@njit(cache=True, nogil=True)
def edt_mm(col_zlo, col_zhi, nx, ny, nz, voxel_m, cap2, cap_mm):  # pragma: no cover - compiled
    """(nx, ny, nz) uint16: floor(mm) distance from each cell centre to the nearest obstacle
    cell centre (column c's obstacle cells are z in [col_zlo[c], col_zhi[c]]); squared cell
    distances >= cap2 are treated as "far" and stored as cap_mm (still a lower bound).

    Separable (Felzenszwalb-Huttenlocher): the z pass is closed-form (a column's obstacle
    cells are one interval), then exact integer 1-D transforms (``dt1d_int``) along y and
    along x. The intermediate is kept z-major, (nz, ny, nx), so that the x lines are
    contiguous. The squared distances are exact integers, so the result is that of
    its float64 formulation (the Felzenszwalb-Huttenlocher division, the test's reference)
    cell for cell; the millimetres of each squared distance come from a table of the same
    expression when cap2 <= ``EDT_MM_TABLE``. Needs every axis <= ``EDT_INT_MAX_CELLS``
    (``build_clearance_field`` grows the voxel to keep it)."""
    nmax = max(nx, ny, nz)
    g = np.empty((nz, ny, nx), np.int32)
    f = np.empty(nmax, np.int64)
    d = np.empty(nmax, np.int64)
    v = np.empty(nmax, np.int64)
    h = np.empty(nmax, np.int64)
    zn = np.empty(nmax + 1, np.int64)
    zd = np.empty(nmax + 1, np.int64)
    for x in range(nx):
        base = x * ny
        for k in range(nz):
            for y in range(ny):
                lo = col_zlo[base + y]
                if lo < 0:
                    f[y] = -1
                else:
                    hi = col_zhi[base + y]
                    dz = np.int64(lo - k if k < lo else (k - hi if k > hi else 0))
                    val = dz * dz
                    f[y] = -1 if val >= cap2 else val
            dt1d_int(f, ny, d, v, h, zn, zd)
            for y in range(ny):
                dy = d[y]
                g[k, y, x] = cap2 if (dy < 0 or dy >= cap2) else np.int32(dy)
    out = np.empty((nx, ny, nz), np.uint16)
    scale = voxel_m * 1000.0
    # the stored millimetres of every squared distance below the cap, when few enough
    table = np.empty(cap2 if cap2 <= EDT_MM_TABLE else 0, np.uint16)
    for d2 in range(table.shape[0]):
        table[d2] = min(math.floor(math.sqrt(np.float64(d2)) * scale), cap_mm)
    for y in range(ny):
        for k in range(nz):
            for x in range(nx):
                val = g[k, y, x]
                f[x] = -1 if val >= cap2 else np.int64(val)
            dt1d_int(f, nx, d, v, h, zn, zd)
            for x in range(nx):
                dx = d[x]
                if dx < 0 or dx >= cap2:
                    out[x, y, k] = cap_mm
                elif dx < table.shape[0]:
                    out[x, y, k] = table[dx]
                else:
                    mm = math.floor(math.sqrt(np.float64(dx)) * scale)
                    out[x, y, k] = min(mm, cap_mm)
    return out


@njit(cache=True, nogil=True)
def scan_points(pts):  # pragma: no cover - compiled
    """One pass over the map ``pts`` (P, 3): (all finite, max |coordinate|, lower corner (3,),
    upper corner (3,)) (the corners meaningful only when all are finite)."""
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    big = 0.0
    finite = True
    for i in range(pts.shape[0]):
        for a in range(3):
            x = np.float64(pts[i, a])
            if not math.isfinite(x):
                finite = False
            else:
                lo[a] = min(lo[a], x)
                hi[a] = max(hi[a], x)
                big = max(big, abs(x))
    return finite, big, lo, hi


@njit(cache=True, nogil=True)
def _insertion_sort_by_z(points, a, e):  # pragma: no cover - compiled
    """Stable insertion sort of the rows ``points[a:e]`` by z (fast when nearly sorted)."""
    for j in range(a + 1, e):
        zo = points[j, 2]
        if points[j - 1, 2] <= zo:
            continue
        r0 = points[j, 0]
        r1 = points[j, 1]
        u = j - 1
        while u >= a and points[u, 2] > zo:
            points[u + 1, 0] = points[u, 0]
            points[u + 1, 1] = points[u, 1]
            points[u + 1, 2] = points[u, 2]
            u -= 1
        points[u + 1, 0] = r0
        points[u + 1, 1] = r1
        points[u + 1, 2] = zo


@njit(cache=True, nogil=True)
def _merge_sort_by_z(points, a, e, scratch):  # pragma: no cover - compiled
    """Stable bottom-up merge sort of the rows ``points[a:e]`` by z: runs of 16 sorted by
    insertion, then merged pairwise through ``scratch`` (>= e - a rows)."""
    m = e - a
    for r0 in range(a, e, 16):
        _insertion_sort_by_z(points, r0, min(r0 + 16, e))
    width = 16
    src = points
    dst = scratch
    s_off = a  # row of element 0 in src
    d_off = 0
    while width < m:
        for lo in range(0, m, 2 * width):
            mid = min(lo + width, m)
            hi = min(lo + 2 * width, m)
            i = lo
            j = mid
            for t in range(lo, hi):
                if j >= hi or (i < mid and src[s_off + i, 2] <= src[s_off + j, 2]):
                    u = s_off + i
                    i += 1
                else:
                    u = s_off + j
                    j += 1
                dst[d_off + t, 0] = src[u, 0]
                dst[d_off + t, 1] = src[u, 1]
                dst[d_off + t, 2] = src[u, 2]
        src, dst = dst, src
        s_off, d_off = d_off, s_off
        width *= 2
    if s_off != a:  # the sorted rows are in scratch
        for t in range(m):
            points[a + t, 0] = src[t, 0]
            points[a + t, 1] = src[t, 1]
            points[a + t, 2] = src[t, 2]


@njit(cache=True, nogil=True)
def _sort_column_by_z(points, a, e, scratch, keys, count):  # pragma: no cover - compiled
    """Sort the rows ``points[a:e]`` by z, stably (ties keep their order). Short runs: an
    insertion sort. Long ones: a stable bucket sort on ``floor((z - z_min) * (m - 1) /
    (z_max - z_min))`` (monotone in z, about one point per bucket), then the insertion sort
    finishes inside the buckets; a run whose buckets are crowded is merge-sorted instead
    (``_merge_sort_by_z``).
    scratch (>= m, 3), keys (>= m,), count (>= m + 1,) are work space."""
    m = e - a
    if m < 2:
        return
    if m <= 32:
        _insertion_sort_by_z(points, a, e)
        return
    z_lo = points[a, 2]
    z_hi = points[a, 2]
    for j in range(a + 1, e):
        z_lo = min(z_lo, points[j, 2])
        z_hi = max(z_hi, points[j, 2])
    if not z_hi > z_lo:
        return  # one height: already in order
    inv = (m - 1) / (z_hi - z_lo)
    count[: m + 1] = 0
    for j in range(m):
        key = min(max(np.int64(math.floor((points[a + j, 2] - z_lo) * inv)), 0), m - 1)
        keys[j] = key
        count[key + 1] += 1
    crowded = 0
    for b in range(m):
        crowded = max(crowded, count[b + 1])
        count[b + 1] += count[b]
    if crowded > 32:
        _merge_sort_by_z(points, a, e, scratch)
        return
    for j in range(m):
        p = count[keys[j]]
        scratch[p, 0] = points[a + j, 0]
        scratch[p, 1] = points[a + j, 1]
        scratch[p, 2] = points[a + j, 2]
        count[keys[j]] = p + 1
    for j in range(m):
        points[a + j, 0] = scratch[j, 0]
        points[a + j, 1] = scratch[j, 1]
        points[a + j, 2] = scratch[j, 2]
    _insertion_sort_by_z(points, a, e)


@njit(cache=True, nogil=True)
def sort_columns(pts, origin, s, nx, ny, nz):  # pragma: no cover - compiled
    """Bin the points ``pts`` (P, 3) float64 into the grid's cells
    (``floor((p - origin) / s)``) and order them by column ``ix * ny + iy``, then by z, ties
    kept in input order (``np.lexsort((pts[:, 2], col))``): stable counting sorts that move
    the points themselves, by x slab (few output streams), then by column inside each slab
    (in cache), never gathering in random order; then a stable sort by z inside each
    column. Returns (the sorted
    points (P, 3) float64, col_start (nx * ny + 1,) int64, col_zlo, col_zhi (nx * ny,)
    int32, the filled runs (R, 2) int32 with their column run_col (R,) int64, ok); ok is
    False when a point falls outside the grid."""
    n = pts.shape[0]
    ncol = nx * ny
    cell_x = np.empty(n, np.int64)
    cell_y = np.empty(n, np.int64)
    x_start = np.zeros(nx + 1, np.int64)
    col_start = np.zeros(ncol + 1, np.int64)
    col_zlo = np.full(ncol, -1, np.int32)
    col_zhi = np.full(ncol, -1, np.int32)
    for i in range(n):
        cx = np.int64(math.floor((pts[i, 0] - origin[0]) / s))
        cy = np.int64(math.floor((pts[i, 1] - origin[1]) / s))
        cz = np.int64(math.floor((pts[i, 2] - origin[2]) / s))
        if cx < 0 or cy < 0 or cz < 0 or cx >= nx or cy >= ny or cz >= nz:
            return (
                np.zeros((0, 3)),
                col_start,
                col_zlo,
                col_zhi,
                np.zeros((0, 2), np.int32),
                np.zeros(0, np.int64),
                False,
            )
        cell_x[i] = cx
        cell_y[i] = cy
        x_start[cx + 1] += 1
        col_start[cx * ny + cy + 1] += 1
    for c in range(nx):
        x_start[c + 1] += x_start[c]
    for c in range(ncol):
        col_start[c + 1] += col_start[c]
    # by x slab first (few output streams), then by column inside each slab (in cache)
    pos = x_start[:nx].copy()
    slab = np.empty((n, 3))
    slab_y = np.empty(n, np.int64)
    for i in range(n):
        c = cell_x[i]
        p = pos[c]
        slab[p, 0] = pts[i, 0]
        slab[p, 1] = pts[i, 1]
        slab[p, 2] = pts[i, 2]
        slab_y[p] = cell_y[i]
        pos[c] = p + 1
    points = np.empty((n, 3))
    pos = col_start[:ncol].copy()
    for slab_x in range(nx):
        base = slab_x * ny
        for j in range(x_start[slab_x], x_start[slab_x + 1]):
            c = base + slab_y[j]
            p = pos[c]
            points[p, 0] = slab[j, 0]
            points[p, 1] = slab[j, 1]
            points[p, 2] = slab[j, 2]
            pos[c] = p + 1
    # z order inside each column (stable)
    longest = 0
    for c in range(ncol):
        longest = max(longest, col_start[c + 1] - col_start[c])
    scratch = np.empty((longest, 3))
    keys = np.empty(longest, np.int64)
    count = np.empty(longest + 1, np.int64)
    for c in range(ncol):
        _sort_column_by_z(points, col_start[c], col_start[c + 1], scratch, keys, count)
    # z-range of each column and the gaps between its occupied cells (the filled runs)
    n_runs = 0
    for c in range(ncol):
        a = col_start[c]
        e = col_start[c + 1]
        if e == a:
            continue
        col_zlo[c] = np.int32(math.floor((points[a, 2] - origin[2]) / s))
        col_zhi[c] = np.int32(math.floor((points[e - 1, 2] - origin[2]) / s))
        prev = col_zlo[c]
        for j in range(a + 1, e):
            cz = np.int64(math.floor((points[j, 2] - origin[2]) / s))
            if cz - prev > 1:
                n_runs += 1
            prev = cz
    runs = np.empty((n_runs, 2), np.int32)
    run_col = np.empty(n_runs, np.int64)
    r = 0
    for c in range(ncol):
        a = col_start[c]
        e = col_start[c + 1]
        if e == a:
            continue
        prev = np.int64(col_zlo[c])
        for j in range(a + 1, e):
            cz = np.int64(math.floor((points[j, 2] - origin[2]) / s))
            if cz - prev > 1:
                runs[r, 0] = prev + 1
                runs[r, 1] = cz - 1
                run_col[r] = c
                r += 1
            prev = cz
    return points, col_start, col_zlo, col_zhi, runs, run_col, True


# ---------------------------------------------------------------------------------------------
# queries


@njit(cache=True, nogil=True, inline="always")
def gap(v, lo, hi):  # pragma: no cover - compiled
    """Distance from v to the interval [lo, hi]."""
    if v < lo:
        return lo - v
    if v > hi:
        return v - hi
    return 0.0


@njit(cache=True, nogil=True)
def bounds(qx, qy, qz, origin, s, edt, ob_lo, ob_hi):  # pragma: no cover - compiled
    """(lower, upper) bounds of d(q), metres (upper = inf when unknown)."""
    gx = gap(qx, ob_lo[0], ob_hi[0])
    gy = gap(qy, ob_lo[1], ob_hi[1])
    gz = gap(qz, ob_lo[2], ob_hi[2])
    g2 = gx * gx + gy * gy + gz * gz  # squared distance to O's bounding box
    fx = (qx - origin[0]) / s
    fy = (qy - origin[1]) / s
    fz = (qz - origin[2]) / s
    ix = math.floor(fx)
    iy = math.floor(fy)
    iz = math.floor(fz)
    nx, ny, nz = edt.shape
    if ix < 0 or iy < 0 or iz < 0 or ix >= nx or iy >= ny or iz >= nz:
        return max(math.sqrt(g2) - EPS_M, 0.0), np.inf
    ux = (fx - ix - 0.5) * s
    uy = (fy - iy - 0.5) * s
    uz = (fz - iz - 0.5) * s
    u = math.sqrt(ux * ux + uy * uy + uz * uz)
    dmm = edt[ix, iy, iz]
    dc = dmm * 1e-3
    h = 0.8660254037844386 * s
    lb = dc - h - u - EPS_M
    if g2 > 0.0 and (lb < 0.0 or g2 > lb * lb):
        lb = max(lb, math.sqrt(g2) - EPS_M)
    ub = np.inf if dmm >= MM_CAP else dc + 1e-3 + h + u + EPS_M
    return max(lb, 0.0), ub


@njit(cache=True, nogil=True)
def lower_bounds(q, origin, s, edt, ob_lo, ob_hi):  # pragma: no cover - compiled
    m = q.shape[0]
    out = np.empty(m)
    for i in range(m):
        out[i] = bounds(q[i, 0], q[i, 1], q[i, 2], origin, s, edt, ob_lo, ob_hi)[0]
    return out


@njit(cache=True, nogil=True)
def first_at_or_above(points, lo, hi, zmin):  # pragma: no cover - compiled
    """First index k in [lo, hi) with points[k, 2] >= zmin (points sorted by z there)."""
    while lo < hi:
        mid = (lo + hi) >> 1
        if points[mid, 2] < zmin:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True, nogil=True)
def nearest_exact(
    qx,
    qy,
    qz,
    radius,
    first_only,
    origin,
    s,
    shape,
    points,
    col_start,
    col_zlo,
    col_zhi,
    run_start,
    runs,
    block_z,
):  # pragma: no cover - compiled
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
    bsz = BLOCK * s
    for bxi in range(ix0 // BLOCK, ix1 // BLOCK + 1):
        bx0 = origin[0] + bxi * bsz
        gbx = gap(qx, bx0, bx0 + bsz)
        if gbx * gbx >= best2:
            continue
        for byi in range(iy0 // BLOCK, iy1 // BLOCK + 1):
            bzlo = block_z[bxi, byi, 0]
            if bzlo < 0:
                continue
            by0 = origin[1] + byi * bsz
            gby = gap(qy, by0, by0 + bsz)
            gbz = gap(qz, origin[2] + bzlo * s, origin[2] + (block_z[bxi, byi, 1] + 1) * s)
            if gbx * gbx + gby * gby + gbz * gbz >= best2:
                continue
            for ix in range(max(ix0, bxi * BLOCK), min(ix1, bxi * BLOCK + BLOCK - 1) + 1):
                x0 = origin[0] + ix * s
                gx = gap(qx, x0, x0 + s)
                gx2 = gx * gx
                if gx2 >= best2:
                    continue
                for iy in range(max(iy0, byi * BLOCK), min(iy1, byi * BLOCK + BLOCK - 1) + 1):
                    c = ix * ny + iy
                    zlo = col_zlo[c]
                    if zlo < 0:
                        continue
                    y0 = origin[1] + iy * s
                    gy = gap(qy, y0, y0 + s)
                    g2 = gx2 + gy * gy
                    if g2 >= best2:
                        continue
                    gz = gap(qz, origin[2] + zlo * s, origin[2] + (col_zhi[c] + 1) * s)
                    if g2 + gz * gz >= best2:
                        continue
                    r = math.sqrt(best2 - g2)
                    k = first_at_or_above(points, col_start[c], col_start[c + 1], qz - r)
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
                        gz = gap(qz, z0, z1)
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
def nearest_kernel(
    q,
    radius,
    origin,
    s,
    shape,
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
):  # pragma: no cover - compiled
    m = q.shape[0]
    d = np.full(m, np.inf)
    near = np.full((m, 3), np.nan)
    for i in range(m):
        lb, ub = bounds(q[i, 0], q[i, 1], q[i, 2], origin, s, edt, ob_lo, ob_hi)
        if lb >= radius:
            continue
        # d <= ub: searching within ub (plus slack) finds the same nearest point
        r = min(radius, ub + EPS_M)
        d2, bx, by, bz, found = nearest_exact(
            q[i, 0],
            q[i, 1],
            q[i, 2],
            r,
            False,
            origin,
            s,
            shape,
            points,
            col_start,
            col_zlo,
            col_zhi,
            run_start,
            runs,
            block_z,
        )
        if found:
            d[i] = math.sqrt(d2)
            near[i, 0] = bx
            near[i, 1] = by
            near[i, 2] = bz
    return d, near


@njit(cache=True, nogil=True)
def point_clear(
    qx,
    qy,
    qz,
    c,
    origin,
    s,
    shape,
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
):  # pragma: no cover - compiled
    """Exact d(q) >= c."""
    if c <= 0.0:
        return True
    lb, ub = bounds(qx, qy, qz, origin, s, edt, ob_lo, ob_hi)
    if lb >= c:
        return True
    if ub < c:
        return False
    found = nearest_exact(
        qx,
        qy,
        qz,
        c,
        True,
        origin,
        s,
        shape,
        points,
        col_start,
        col_zlo,
        col_zhi,
        run_start,
        runs,
        block_z,
    )[4]
    return not found


@njit(cache=True, nogil=True)
def points_clear_kernel(
    q,
    c,
    origin,
    s,
    shape,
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
):  # pragma: no cover - compiled
    m = q.shape[0]
    out = np.empty(m, np.bool_)
    for i in range(m):
        out[i] = point_clear(
            q[i, 0],
            q[i, 1],
            q[i, 2],
            c,
            origin,
            s,
            shape,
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
    return out


@njit(cache=True, nogil=True)
def seg_point_d2(ax, ay, az, dx, dy, dz, dd, px, py, pz):  # pragma: no cover - compiled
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
def point_box_d2(x, y, z, lo0, lo1, lo2, hi0, hi1, hi2):  # pragma: no cover - compiled
    gx = gap(x, lo0, hi0)
    gy = gap(y, lo1, hi1)
    gz = gap(z, lo2, hi2)
    return gx * gx + gy * gy + gz * gz


@njit(cache=True, nogil=True)
def seg_box_d2(a, dvec, lo, hi, ts):  # pragma: no cover - compiled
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
        d2 = point_box_d2(
            a[0] + t * dvec[0],
            a[1] + t * dvec[1],
            a[2] + t * dvec[2],
            lo[0],
            lo[1],
            lo[2],
            hi[0],
            hi[1],
            hi[2],
        )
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
                d2 = point_box_d2(
                    a[0] + t * dvec[0],
                    a[1] + t * dvec[1],
                    a[2] + t * dvec[2],
                    lo[0],
                    lo[1],
                    lo[2],
                    hi[0],
                    hi[1],
                    hi[2],
                )
                best = min(best, d2)
    return best


@njit(cache=True, nogil=True)
def column_near_piece(cx, cy, dvec, dxy2, reach2):  # pragma: no cover - compiled
    """The point (cx, cy) (relative to the piece's start) lies within sqrt(reach2) of the
    piece's xy projection."""
    tt = 0.0
    if dxy2 > 0.0:
        tt = min(max((cx * dvec[0] + cy * dvec[1]) / dxy2, 0.0), 1.0)
    ex = cx - tt * dvec[0]
    ey = cy - tt * dvec[1]
    return ex * ex + ey * ey <= reach2 * (1.0 + 1e-12) + 1e-12


@njit(cache=True, nogil=True)
def piece_blocked(
    p0,
    p1,
    thr,
    origin,
    s,
    shape,
    points,
    col_start,
    col_zlo,
    col_zhi,
    run_start,
    runs,
    block_z,
    tmp,
):  # pragma: no cover - compiled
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
    bsz = BLOCK * s
    breach = thr + 0.7071067811865476 * bsz
    breach2 = breach * breach
    for bxi in range(ix0 // BLOCK, ix1 // BLOCK + 1):
        bx0 = origin[0] + bxi * bsz
        for byi in range(iy0 // BLOCK, iy1 // BLOCK + 1):
            bzlo = block_z[bxi, byi, 0]
            if bzlo < 0:
                continue
            if origin[2] + (block_z[bxi, byi, 1] + 1) * s < zmin or origin[2] + bzlo * s > zmax:
                continue
            by0 = origin[1] + byi * bsz
            if not column_near_piece(
                bx0 + 0.5 * bsz - p0[0], by0 + 0.5 * bsz - p0[1], dvec, dxy2, breach2
            ):
                continue
            for ix in range(max(ix0, bxi * BLOCK), min(ix1, bxi * BLOCK + BLOCK - 1) + 1):
                x0 = origin[0] + ix * s
                if max(0.0, x0 - xmax, xmin - (x0 + s)) >= thr:
                    continue
                for iy in range(max(iy0, byi * BLOCK), min(iy1, byi * BLOCK + BLOCK - 1) + 1):
                    c = ix * ny + iy
                    zlo = col_zlo[c]
                    if zlo < 0:
                        continue
                    cz0 = origin[2] + zlo * s
                    cz1 = origin[2] + (col_zhi[c] + 1) * s
                    if cz1 < zmin or cz0 > zmax:
                        continue
                    y0 = origin[1] + iy * s
                    if not column_near_piece(
                        x0 + 0.5 * s - p0[0], y0 + 0.5 * s - p0[1], dvec, dxy2, reach2
                    ):
                        continue
                    k = first_at_or_above(points, col_start[c], col_start[c + 1], zmin)
                    hi_k = col_start[c + 1]
                    while k < hi_k:
                        pz = points[k, 2]
                        if pz > zmax:
                            break
                        d2 = seg_point_d2(
                            p0[0],
                            p0[1],
                            p0[2],
                            dvec[0],
                            dvec[1],
                            dvec[2],
                            dd,
                            points[k, 0],
                            points[k, 1],
                            pz,
                        )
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
                        if seg_box_d2(p0, dvec, lo, hi, ts) < thr2:
                            return True
    return False


@njit(cache=True, nogil=True)
def segment_blocked(
    a,
    b,
    thr,
    origin,
    s,
    shape,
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
    tmp,
    band,
):  # pragma: no cover - compiled
    """True when min over the segment a -> b of d < thr. Phase 1 walks the segment on the
    bounds: where lb - thr >= s the next lb - thr metres are clear (sphere tracing);
    elsewhere it steps s and marks that stretch uncertain, and an upper bound below thr
    anywhere answers "blocked". Phase 2 checks the merged uncertain stretches exactly
    (pieces of at most ``MAX_PIECE`` voxels). ``tmp`` is (5, 8) float64 scratch, ``band``
    (K, 2) float64 scratch for the stretches (grown when full)."""
    if thr <= 0.0:
        return False, band
    dx = b[0] - a[0]
    dy = b[1] - a[1]
    dz = b[2] - a[2]
    length = math.sqrt(dx * dx + dy * dy + dz * dz)
    if length == 0.0:
        return not point_clear(
            a[0],
            a[1],
            a[2],
            thr,
            origin,
            s,
            shape,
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
        ), band
    ux = dx / length
    uy = dy / length
    uz = dz / length
    sigma = s
    nb = 0
    t = 0.0
    while t < length:
        lb, ub = bounds(a[0] + t * ux, a[1] + t * uy, a[2] + t * uz, origin, s, edt, ob_lo, ob_hi)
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
    max_piece = MAX_PIECE * s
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
            if piece_blocked(
                p0,
                p1,
                thr,
                origin,
                s,
                shape,
                points,
                col_start,
                col_zlo,
                col_zhi,
                run_start,
                runs,
                block_z,
                tmp,
            ):
                return True, band
            if t1 >= tend:
                break
            t0 = t1
    return False, band


@njit(cache=True, nogil=True)
def segments_kernel(
    a,
    b,
    c,
    skip_blocked_start,
    origin,
    s,
    shape,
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
):  # pragma: no cover
    n = a.shape[0]
    m = b.shape[0]
    out = np.ones((n, m), np.bool_)
    tmp = np.zeros((5, 8))
    thr = np.full(n, c)
    b_ok = np.ones(m, np.bool_)
    if skip_blocked_start:
        for j in range(n):
            lb, ub = bounds(a[j, 0], a[j, 1], a[j, 2], origin, s, edt, ob_lo, ob_hi)
            if lb < c:
                d2, _x, _y, _z, found = nearest_exact(
                    a[j, 0],
                    a[j, 1],
                    a[j, 2],
                    min(c, ub + EPS_M),
                    False,
                    origin,
                    s,
                    shape,
                    points,
                    col_start,
                    col_zlo,
                    col_zhi,
                    run_start,
                    runs,
                    block_z,
                )
                if found:
                    thr[j] = math.sqrt(d2) - START_TOL_M
        for k in range(m):
            b_ok[k] = point_clear(
                b[k, 0],
                b[k, 1],
                b[k, 2],
                c,
                origin,
                s,
                shape,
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
    band = np.empty((16, 2))
    for j in range(n):
        for k in range(m):
            if not b_ok[k]:
                out[j, k] = False
                continue
            blocked, band = segment_blocked(
                a[j],
                b[k],
                thr[j],
                origin,
                s,
                shape,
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
                tmp,
                band,
            )
            if blocked:
                out[j, k] = False
    return out


@njit(cache=True, nogil=True)
def pairs_kernel(
    a,
    b,
    c,
    origin,
    s,
    shape,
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
):  # pragma: no cover - compiled
    n = a.shape[0]
    out = np.ones(n, np.bool_)
    tmp = np.zeros((5, 8))
    band = np.empty((16, 2))
    for j in range(n):
        blocked, band = segment_blocked(
            a[j],
            b[j],
            c,
            origin,
            s,
            shape,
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
            tmp,
            band,
        )
        out[j] = not blocked
    return out
