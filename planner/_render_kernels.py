"""Compiled (numba) kernels behind ``planner.render`` and ``planner.detectability``.

Private module. Every kernel here has a pure-numpy twin in ``render.py`` /
``detectability.py`` that the tests compare it with; keep the arithmetic of the two in the
same order so the results agree bit for bit (labels) or to rounding (depths, scores).

Labels are passed as plain ints (0 empty, 1 background, 2 actor) to keep the kernels free of
Python-level imports. The kernels release the GIL (``nogil=True``): a replan running in the
service's planner thread does not stall the asyncio loop that streams setpoints.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numba.core import types as _nbt
from numba.extending import intrinsic

_EMPTY = 0
_BACKGROUND = 1
_ACTOR = 2


# --------------------------------------------------------------------------------------
# map preparation: sorting, voxel means, blocks
# --------------------------------------------------------------------------------------

KNN_K_MAX = 8  # knn_pass keeps the k best in this many registers
RADIX_BITS = 11  # digit of the LSD radix sort (2048 buckets: the counts stay in L1)


@njit(cache=True, error_model="numpy", nogil=True)
def radix_argsort(keys, n_bits):  # pragma: no cover - compiled
    """Stable argsort (n,) int64 of non-negative int64 ``keys`` < 2**n_bits: an LSD radix
    sort, ``ceil(n_bits / RADIX_BITS)`` counting passes (the same order as
    ``np.argsort(keys, kind="stable")``)."""
    n = keys.shape[0]
    order = np.arange(n)
    if n < 2 or n_bits <= 0:
        return order
    cur = keys.copy()  # the keys in the current order (read in sequence, not gathered)
    tmp = np.empty(n, np.int64)
    tmp_k = np.empty(n, np.int64)
    nb = 1 << RADIX_BITS
    mask = nb - 1
    count = np.empty(nb + 1, np.int64)
    shift = 0
    while shift < n_bits:
        count[:] = 0
        for i in range(n):
            count[((cur[i] >> shift) & mask) + 1] += 1
        for j in range(nb):
            count[j + 1] += count[j]
        for i in range(n):
            key = cur[i]
            d = (key >> shift) & mask
            p = count[d]
            tmp[p] = order[i]
            tmp_k[p] = key
            count[d] = p + 1
        order, tmp = tmp, order
        cur, tmp_k = tmp_k, cur
        shift += RADIX_BITS
    return order
    tmp = np.empty(n, np.int64)
    nb = 1 << RADIX_BITS
    mask = nb - 1
    count = np.empty(nb + 1, np.int64)
    shift = 0
    while shift < n_bits:
        count[:] = 0
        for i in range(n):
            count[((keys[i] >> shift) & mask) + 1] += 1
        for j in range(nb):
            count[j + 1] += count[j]
        for i in range(n):
            o = order[i]
            d = (keys[o] >> shift) & mask
            tmp[count[d]] = o
            count[d] += 1
        order, tmp = tmp, order
        shift += RADIX_BITS
    return order


@njit(cache=True, error_model="numpy", nogil=True)
def bit_length(x):  # pragma: no cover - compiled
    """Bits needed for the non-negative int ``x``."""
    b = 0
    while x > 0:
        x >>= 1
        b += 1
    return b


@njit(cache=True, error_model="numpy", nogil=True)
def grid_keys(xyz, inv, scale_f32):  # pragma: no cover - compiled
    """Cell keys (n,) int64 of the points ``xyz`` (n, 3), ordered like the cells (x, then
    y, then z), and the number of bits they need; -1 bits when a span exceeds 2**21 cells.
    A point's cell is ``floor(p * inv)`` in float64, or with ``scale_f32`` (a float32)
    ``floor(p / scale_f32)`` in float32 as ``np.floor(xyz / np.float32(s))`` computes it."""
    n = xyz.shape[0]
    ix = np.empty(n, np.int64)
    iy = np.empty(n, np.int64)
    iz = np.empty(n, np.int64)
    big = np.int64(1) << 62
    mn0 = big
    mn1 = big
    mn2 = big
    mx0 = -big
    mx1 = -big
    mx2 = -big
    for i in range(n):
        if scale_f32 > 0:
            a = np.int64(math.floor(xyz[i, 0] / scale_f32))
            b = np.int64(math.floor(xyz[i, 1] / scale_f32))
            c = np.int64(math.floor(xyz[i, 2] / scale_f32))
        else:
            a = np.int64(math.floor(np.float64(xyz[i, 0]) * inv))
            b = np.int64(math.floor(np.float64(xyz[i, 1]) * inv))
            c = np.int64(math.floor(np.float64(xyz[i, 2]) * inv))
        ix[i] = a
        iy[i] = b
        iz[i] = c
        mn0 = min(mn0, a)
        mn1 = min(mn1, b)
        mn2 = min(mn2, c)
        mx0 = max(mx0, a)
        mx1 = max(mx1, b)
        mx2 = max(mx2, c)
    keys = np.empty(n, np.int64)
    if n == 0:
        return keys, 0
    s1 = mx1 - mn1 + 1
    s2 = mx2 - mn2 + 1
    if mx0 - mn0 + 1 > (1 << 21) or s1 > (1 << 21) or s2 > (1 << 21):
        return keys, -1
    for i in range(n):
        keys[i] = ((ix[i] - mn0) * s1 + (iy[i] - mn1)) * s2 + (iz[i] - mn2)
    return keys, bit_length((mx0 - mn0 + 1) * s1 * s2 - 1)


@njit(cache=True, error_model="numpy", nogil=True)
def voxel_means(xyz, rgb, voxel_f32):  # pragma: no cover - compiled
    """Centroid (m, 3) float32 and rounded mean colour (m, 3) uint8 of the points of each
    occupied voxel of edge ``voxel_f32`` (a float32), voxels in key order (x, then y, then
    z), sums in float64 in input order: ``render.voxel_downsample``'s arithmetic (the
    ``np.unique`` / ``np.bincount`` formulation) bit for bit. Returns (xyz, rgb, ok); ok is
    False when the cloud spans more than 2**21 voxels on an axis."""
    n = xyz.shape[0]
    keys, n_bits = grid_keys(xyz, 0.0, voxel_f32)
    if n_bits < 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), False
    order = radix_argsort(keys, n_bits)
    m = 0
    for j in range(n):
        if j == 0 or keys[order[j]] != keys[order[j - 1]]:
            m += 1
    out_xyz = np.empty((m, 3), np.float32)
    out_rgb = np.empty((m, 3), np.uint8)
    j = 0
    v = 0
    while j < n:
        key = keys[order[j]]
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        c0 = 0.0
        c1 = 0.0
        c2 = 0.0
        cnt = 0
        while j < n and keys[order[j]] == key:
            i = order[j]
            s0 += np.float64(xyz[i, 0])
            s1 += np.float64(xyz[i, 1])
            s2 += np.float64(xyz[i, 2])
            c0 += np.float64(rgb[i, 0])
            c1 += np.float64(rgb[i, 1])
            c2 += np.float64(rgb[i, 2])
            cnt += 1
            j += 1
        fc = np.float64(cnt)
        out_xyz[v, 0] = np.float32(s0 / fc)
        out_xyz[v, 1] = np.float32(s1 / fc)
        out_xyz[v, 2] = np.float32(s2 / fc)
        out_rgb[v, 0] = np.uint8(np.rint(c0 / fc))
        out_rgb[v, 1] = np.uint8(np.rint(c1 / fc))
        out_rgb[v, 2] = np.uint8(np.rint(c2 / fc))
        v += 1
    return out_xyz, out_rgb, True


DENSE_BLOCK_KEYS = 1 << 20  # organize_blocks numbers blocks with a dense table up to this


@njit(cache=True, error_model="numpy", nogil=True)
def organize_blocks(xyz, rgb, radius, level_start, block_f32):  # pragma: no cover - compiled
    """Group the points of every LOD level by block: ``xyz`` (P, 3) float32, ``rgb`` (P, 3)
    uint8 and ``radius`` (P,) float32 hold the levels one after the other (level l is
    ``level_start[l]:level_start[l + 1]``); blocks are the cells of edge ``block_f32`` (a
    float32) that hold a point of any level, numbered in key order. Returns (xyz, rgb,
    radius sorted by level, then block, keeping their order within a block; offsets
    (L, B + 1) int64 as ``PreparedBackground.offsets``; ok: False when the map spans more
    than 2**21 blocks on an axis). Blocks are numbered with a dense table of the keys when
    they span at most ``DENSE_BLOCK_KEYS`` (a map of a few km) and not many more than the
    points, else by a radix sort of the keys."""
    n = xyz.shape[0]
    n_levels = level_start.shape[0] - 1
    keys, n_bits = grid_keys(xyz, 0.0, block_f32)
    if n_bits < 0:
        return (
            np.zeros((0, 3), np.float32),
            np.zeros((0, 3), np.uint8),
            np.zeros(0, np.float32),
            np.zeros((n_levels, 1), np.int64),
            False,
        )
    block_id = np.empty(n, np.int64)
    span = np.int64(1) << n_bits
    if span <= DENSE_BLOCK_KEYS and span <= 4 * n + 4096:
        table = np.zeros(span, np.int64)
        for i in range(n):
            table[keys[i]] = 1
        b = 0
        for key in range(table.shape[0]):
            if table[key]:
                table[key] = b
                b += 1
        for i in range(n):
            block_id[i] = table[keys[i]]
        n_blocks = b
    else:
        by_key = radix_argsort(keys, n_bits)
        b = -1
        for j in range(n):
            i = by_key[j]
            if j == 0 or keys[i] != keys[by_key[j - 1]]:
                b += 1
            block_id[i] = b
        n_blocks = b + 1
    # a stable counting sort by (level, block): the levels are contiguous runs already
    offsets = np.zeros((n_levels, n_blocks + 1), np.int64)
    out_xyz = np.empty((n, 3), np.float32)
    out_rgb = np.empty((n, 3), np.uint8)
    out_rad = np.empty(n, np.float32)
    for lv in range(n_levels):
        a = level_start[lv]
        e = level_start[lv + 1]
        cnt = offsets[lv]
        for i in range(a, e):
            cnt[block_id[i] + 1] += 1
        cnt[0] = a
        for q in range(n_blocks):
            cnt[q + 1] += cnt[q]
        pos = cnt[:n_blocks].copy()
        for i in range(a, e):
            q = block_id[i]
            p = pos[q]
            out_xyz[p, 0] = xyz[i, 0]
            out_xyz[p, 1] = xyz[i, 1]
            out_xyz[p, 2] = xyz[i, 2]
            out_rgb[p, 0] = rgb[i, 0]
            out_rgb[p, 1] = rgb[i, 1]
            out_rgb[p, 2] = rgb[i, 2]
            out_rad[p] = radius[i]
            pos[q] = p + 1
    return out_xyz, out_rgb, out_rad, offsets, True


@njit(cache=True, error_model="numpy", nogil=True)
def block_bounds(xyz, radius, offsets):  # pragma: no cover - compiled
    """Per block (B,): bounds (B, 3) float64 of its points over every level and its largest
    splat radius (float64); empty blocks keep (inf, -inf, 0)."""
    n_levels = offsets.shape[0]
    n_blocks = offsets.shape[1] - 1
    lo = np.full((n_blocks, 3), np.inf)
    hi = np.full((n_blocks, 3), -np.inf)
    pad = np.zeros(n_blocks)
    for lv in range(n_levels):
        for b in range(n_blocks):
            for i in range(offsets[lv, b], offsets[lv, b + 1]):
                for a in range(3):
                    x = np.float64(xyz[i, a])
                    if x < lo[b, a]:
                        lo[b, a] = x
                    if x > hi[b, a]:
                        hi[b, a] = x
                r = np.float64(radius[i])
                if r > pad[b]:
                    pad[b] = r
    return lo, hi, pad


CHUNK = 32  # points per culling chunk of a block's level run
CHUNK_MARGIN_M = 1e-6  # added to every chunk radius: float rounding never decides a cull


@njit(cache=True, error_model="numpy", nogil=True)
def chunk_spheres(xyz, radius, offsets):  # pragma: no cover - compiled
    """Split every level run of every block (``offsets``) into chunks of at most ``CHUNK``
    consecutive points and bound each: (chunk_offsets (L, B + 1) int64, the chunks of
    level l of block b being ``chunk_offsets[l, b]:chunk_offsets[l, b + 1]``; chunk_start
    (K + 1,) int64, chunk j holding the points ``chunk_start[j]:chunk_start[j + 1]``;
    sphere (K, 4) float64, centre and radius: every point's splat sphere (its own radius
    around it) lies inside, with ``CHUNK_MARGIN_M`` to spare)."""
    n_levels = offsets.shape[0]
    n_blocks = offsets.shape[1] - 1
    chunk_offsets = np.zeros((n_levels, n_blocks + 1), np.int64)
    k = 0
    for lv in range(n_levels):
        for b in range(n_blocks):
            chunk_offsets[lv, b] = k
            k += (offsets[lv, b + 1] - offsets[lv, b] + CHUNK - 1) // CHUNK
        chunk_offsets[lv, n_blocks] = k
    chunk_start = np.empty(k + 1, np.int64)
    sphere = np.empty((k, 4))
    j = 0
    for lv in range(n_levels):
        for b in range(n_blocks):
            a = offsets[lv, b]
            e = offsets[lv, b + 1]
            while a < e:
                stop = min(a + CHUNK, e)
                lo0 = lo1 = lo2 = np.inf
                hi0 = hi1 = hi2 = -np.inf
                for i in range(a, stop):
                    x = np.float64(xyz[i, 0])
                    y = np.float64(xyz[i, 1])
                    z = np.float64(xyz[i, 2])
                    lo0 = min(lo0, x)
                    hi0 = max(hi0, x)
                    lo1 = min(lo1, y)
                    hi1 = max(hi1, y)
                    lo2 = min(lo2, z)
                    hi2 = max(hi2, z)
                c0 = 0.5 * (lo0 + hi0)
                c1 = 0.5 * (lo1 + hi1)
                c2 = 0.5 * (lo2 + hi2)
                rad = 0.0
                for i in range(a, stop):
                    dx = np.float64(xyz[i, 0]) - c0
                    dy = np.float64(xyz[i, 1]) - c1
                    dz = np.float64(xyz[i, 2]) - c2
                    rad = max(rad, math.sqrt(dx * dx + dy * dy + dz * dz) + radius[i])
                chunk_start[j] = a
                sphere[j, 0] = c0
                sphere[j, 1] = c1
                sphere[j, 2] = c2
                sphere[j, 3] = rad * (1.0 + 1e-9) + CHUNK_MARGIN_M
                j += 1
                a = stop
    chunk_start[k] = offsets[n_levels - 1, n_blocks] if k > 0 else 0
    return chunk_offsets, chunk_start, sphere


# --------------------------------------------------------------------------------------
# point spacing (splat size) estimation
# --------------------------------------------------------------------------------------


_HASH_MUL = np.uint64(0x9E3779B97F4A7C15)  # Fibonacci hashing


@njit(cache=True, error_model="numpy", nogil=True)
def near_cells(keys, todo, n_q, sy, sz):  # pragma: no cover - compiled
    """Indices (ascending) of the points whose cell key (``knn_pass``'s, strides sy, sz)
    is one of the 27 cells around the cell of a point with ``todo`` set (n_q of them)."""
    cap = 2
    while cap < 54 * n_q:
        cap *= 2
    shift = np.uint64(64 - bit_length(cap - 1))
    table = np.full(cap, -1, np.int64)
    mask = cap - 1
    for i in range(keys.shape[0]):
        if not todo[i]:
            continue
        for ox in range(-1, 2):
            for oy in range(-1, 2):
                for oz in range(-1, 2):
                    key = keys[i] + (ox * sy + oy) * sz + oz
                    h = np.int64((np.uint64(key) * _HASH_MUL) >> shift)
                    while table[h] != -1 and table[h] != key:
                        h = (h + 1) & mask
                    table[h] = key
    keep = np.empty(keys.shape[0], np.int64)
    m = 0
    for i in range(keys.shape[0]):
        key = keys[i]
        h = np.int64((np.uint64(key) * _HASH_MUL) >> shift)
        while table[h] != -1 and table[h] != key:
            h = (h + 1) & mask
        if table[h] == key:
            keep[m] = i
            m += 1
    return keep[:m]


@njit(cache=True, error_model="numpy", nogil=True)
def ring_search(
    m, kx, ky, kz, sx, sy, sz, ukeys, starts, px, py, pz, k, cell_m, faces, max_m, bound
):  # pragma: no cover - compiled
    """``knn_pass``'s search for a query its 27 cells did not settle: a cube of
    (2R + 1)**3 cells around the query's cell (key coordinates kx, ky, kz of the sorted grid
    ``ukeys`` / ``starts``, strides sx, sy, sz; the query is point m), R = 2, 3, ..., until
    the k-th smallest squared distance bk (the same float32 sums as ``knn_pass``) is at most
    g**2, g = (R * cell_m + face) * (1 - 1e-9) the distance to the cube's boundary, or
    g >= max_m. ``faces``: distances to the own cell's faces (x low, x high, y low, y high,
    and ``face``, the nearest of all six). ``bound``: the k-th smallest of the 27 cells (inf
    if they hold fewer than k points), an upper bound of bk: the first cube is made to reach
    beyond it (one cube settles the query) and its columns farther than it are skipped.
    Returns (bk, g)."""
    qx = px[m]
    qy = py[m]
    qz = pz[m]
    face = faces[4]
    best = np.empty(k)
    r = 2
    lim = np.inf
    if bound < np.inf:
        r = max(2, math.ceil((math.sqrt(bound) * (1.0 + 1e-6) - face) / cell_m) + 1)
        lim = bound * (1.0 + 1e-5) + 1e-12  # the float32 rounding of d2, as in knn_pass
    while True:
        best[:] = np.inf
        for cx in range(max(kx - r, 0), min(kx + r, sx - 1) + 1):
            ox = cx - kx
            gx = 0.0
            if ox < 0:
                gx = (-ox - 1) * cell_m + faces[0]
            elif ox > 0:
                gx = (ox - 1) * cell_m + faces[1]
            for cy in range(max(ky - r, 0), min(ky + r, sy - 1) + 1):
                oy = cy - ky
                gy = 0.0
                if oy < 0:
                    gy = (-oy - 1) * cell_m + faces[2]
                elif oy > 0:
                    gy = (oy - 1) * cell_m + faces[3]
                if (gx * gx + gy * gy) * (1.0 - 1e-5) >= lim:
                    continue  # every point of the column is farther than the bound
                base = (cx * sy + cy) * sz
                target = base + max(kz - r, 0)
                j = 0  # the first cell with key >= target (binary search)
                e = ukeys.shape[0]
                while j < e:
                    mid = (j + e) >> 1
                    if ukeys[mid] < target:
                        j = mid + 1
                    else:
                        e = mid
                top = base + min(kz + r, sz - 1)
                while j < ukeys.shape[0] and ukeys[j] <= top:
                    for mm in range(starts[j], starts[j + 1]):
                        if mm == m:
                            continue
                        dx = px[mm] - qx
                        dy = py[mm] - qy
                        dz = pz[mm] - qz
                        d2 = np.float64(dx * dx + dy * dy + dz * dz)
                        if d2 < best[k - 1]:
                            t = k - 1
                            while t > 0 and best[t - 1] > d2:
                                best[t] = best[t - 1]
                                t -= 1
                            best[t] = d2
                    j += 1
        g = (r * cell_m + face) * (1.0 - 1e-9)
        bk = best[k - 1]
        if bk <= g * g or g >= max_m:
            return bk, g
        r += 1
        lim = np.inf


@njit(cache=True, error_model="numpy", nogil=True)
def knn_pass(xyz, todo, cell_m, k, max_m, out, widen):  # pragma: no cover - compiled
    """One pass of the exact k-th neighbour search behind ``render.splat_radii``
    (1 <= k <= KNN_K_MAX).

    For every point i of ``xyz`` (P, 3) float32 with ``todo[i]`` set, r_k(i) is the k-th
    smallest squared distance from it to the other points (the float32 sum
    dx*dx + dy*dy + dz*dz of float32 differences; duplicates count). The points are
    binned in cubic cells of edge ``cell_m``, sorted by cell (x, then y, then z: a cell
    and the cells above and below it are one run), and each query scans the 27 cells
    around its own; the nine column runs are found with one forward-only pointer per
    column offset (cells are visited in key order). The search is exact for the query
    when r_k <= g, g the distance from the point to the boundary of those 27 cells (less
    a relative 1e-9 against rounding): then ``out[i]`` is ``sqrt(r_k) / sqrt(k / pi)``
    (float32; the spacing of a surface sampled on a grid), or -1 when r_k > ``max_m``
    (also when g >= max_m and nothing settles within it), and ``todo[i]`` is cleared.
    With ``widen`` and every point gridded (not the few-queries case below), a query its
    27 cells do not settle searches cubes of 5**3, 7**3, ... cells of the same grid
    (``ring_search``) until it settles: one pass settles every query. Otherwise such
    queries are left for a pass with larger cells. Returns the number settled, or -1
    (nothing done) when the cloud spans more than 2**20 - 3 cells on an axis.
    """
    n = xyz.shape[0]
    if n == 0:
        return 0
    inv = 1.0 / cell_m
    ixyz = np.empty((n, 3), np.int64)
    big = np.int64(1) << 62
    mn0 = big
    mn1 = big
    mn2 = big
    mx0 = -big
    mx1 = -big
    mx2 = -big
    for i in range(n):
        a0 = np.int64(math.floor(np.float64(xyz[i, 0]) * inv))
        a1 = np.int64(math.floor(np.float64(xyz[i, 1]) * inv))
        a2 = np.int64(math.floor(np.float64(xyz[i, 2]) * inv))
        ixyz[i, 0] = a0
        ixyz[i, 1] = a1
        ixyz[i, 2] = a2
        mn0 = min(mn0, a0)
        mn1 = min(mn1, a1)
        mn2 = min(mn2, a2)
        mx0 = max(mx0, a0)
        mx1 = max(mx1, a1)
        mx2 = max(mx2, a2)
    if max(mx0 - mn0, max(mx1 - mn1, mx2 - mn2)) > (1 << 20) - 3:
        return -1  # keys would overflow: the caller reports it
    # keys with a one-cell margin so that neighbour offsets stay non-negative
    sy = mx1 - mn1 + 3
    sz = mx2 - mn2 + 3
    keys = np.empty(n, np.int64)
    for i in range(n):
        keys[i] = ((ixyz[i, 0] - mn0 + 1) * sy + (ixyz[i, 1] - mn1 + 1)) * sz + (
            ixyz[i, 2] - mn2 + 1
        )
    n_bits = bit_length(keys.max())
    n_q = 0
    for i in range(n):
        if todo[i]:
            n_q += 1
    if n_q == 0:
        return 0
    full = 108 * n_q >= n  # every point is gridded (unsettled queries may search wider)
    if not full:
        # few queries (a late pass): grid only the points in the 27 cells around a query's
        # cell, found with a hash set of those cells' keys
        sel = near_cells(keys, todo, n_q, sy, sz)
        order = sel[radix_argsort(keys[sel], n_bits)]
        n = sel.shape[0]
    else:
        order = radix_argsort(keys, n_bits)
    px = np.empty(n, np.float32)
    py = np.empty(n, np.float32)
    pz = np.empty(n, np.float32)
    sk = np.empty(n, np.int64)
    for m in range(n):
        o = order[m]
        px[m] = xyz[o, 0]
        py[m] = xyz[o, 1]
        pz[m] = xyz[o, 2]
        sk[m] = keys[o]
    n_cells = 1
    for m in range(1, n):
        if sk[m] != sk[m - 1]:
            n_cells += 1
    ukeys = np.empty(n_cells, np.int64)
    starts = np.empty(n_cells + 1, np.int64)
    ukeys[0] = sk[0]
    starts[0] = 0
    c = 0
    for m in range(1, n):
        if sk[m] != sk[m - 1]:
            c += 1
            ukeys[c] = sk[m]
            starts[c] = m
    starts[n_cells] = n
    lo = np.empty(9, np.int64)
    hi = np.empty(9, np.int64)
    ptr = np.zeros(9, np.int64)  # per column offset: first cell with key >= its target
    delta = np.empty(9, np.int64)  # key offset of the cell below in that column
    t = 0
    for ox in range(-1, 2):
        for oy in range(-1, 2):
            delta[t] = (ox * sy + oy) * sz - 1
            t += 1
    scale = 1.0 / math.sqrt(k / math.pi)
    max2 = max_m * max_m
    # own column first, then the edge and corner neighbours; their x and y offsets
    wide = k > 6
    visit = np.array([4, 1, 3, 5, 7, 0, 2, 6, 8])
    vox = np.array([0, -1, 0, 0, 1, -1, -1, 1, 1])
    voy = np.array([0, 0, -1, 1, 0, -1, 1, -1, 1])
    gxs = np.zeros(3)
    gys = np.zeros(3)
    faces = np.zeros(5)
    n_done = 0
    for c in range(n_cells):
        any_query = False
        for m in range(starts[c], starts[c + 1]):
            if todo[order[m]]:
                any_query = True
                break
        if not any_query:
            continue
        for t in range(9):
            first = ukeys[c] + delta[t]  # the cell below, in column t; its run ends 2 above
            j = ptr[t]
            while j < n_cells and ukeys[j] < first:
                j += 1
            ptr[t] = j
            e = j
            while e < n_cells and ukeys[e] <= first + 2:
                e += 1
            lo[t] = starts[j]
            hi[t] = starts[e]
        o = order[starts[c]]
        x_lo = ixyz[o, 0] * cell_m  # the corner of this cell, metres
        y_lo = ixyz[o, 1] * cell_m
        z_lo = ixyz[o, 2] * cell_m
        prev = -1  # the last query of this cell settled in this pass
        prev_bk = 0.0
        for m in range(starts[c], starts[c + 1]):
            i = order[m]
            if not todo[i]:
                continue
            qx = px[m]
            qy = py[m]
            qz = pz[m]
            fx = np.float64(qx)
            fy = np.float64(qy)
            fz = np.float64(qz)
            # distances to the own cell's faces (>= 0 up to rounding): a neighbour column
            # no nearer than the k-th best so far is skipped
            gxs[0] = max(fx - x_lo, 0.0)
            gxs[2] = max(x_lo + cell_m - fx, 0.0)
            gys[0] = max(fy - y_lo, 0.0)
            gys[2] = max(y_lo + cell_m - fy, 0.0)
            # an upper bound on the k-th distance from the last point settled in this cell,
            # r_k(q) <= r_k(p) + |pq| (with a margin for the float32 rounding of d2): most
            # candidates then fail one comparison
            bound = np.inf
            if prev >= 0:
                ex = fx - np.float64(px[prev])
                ey = fy - np.float64(py[prev])
                ez = fz - np.float64(pz[prev])
                bound = (math.sqrt(prev_bk) + math.sqrt(ex * ex + ey * ey + ez * ez)) * (
                    1.0 + 1e-5
                ) + 1e-12
                bound *= bound
            bk = bound
            for _attempt in range(2):
                # the k smallest so far, ascending, in registers (K_MAX of them: a
                # branch-free insertion; only the first k matter)
                b0 = b1 = b2 = b3 = b4 = b5 = b6 = b7 = bound
                bk = bound
                for rank in range(9):
                    r = visit[rank]
                    if rank > 0:
                        gx = gxs[vox[rank] + 1]
                        gy = gys[voy[rank] + 1]
                        if (gx * gx + gy * gy) * (1.0 - 1e-5) >= bk:
                            continue
                    for mm in range(lo[r], hi[r]):
                        dx = px[mm] - qx
                        dy = py[mm] - qy
                        dz = pz[mm] - qz
                        d2 = np.inf if mm == m else np.float64(dx * dx + dy * dy + dz * dz)
                        if wide:  # k > 6 (the default k = 6 skips two of eight)
                            b7 = min(b7, max(b6, d2))
                            b6 = min(b6, max(b5, d2))
                        b5 = min(b5, max(b4, d2))
                        b4 = min(b4, max(b3, d2))
                        b3 = min(b3, max(b2, d2))
                        b2 = min(b2, max(b1, d2))
                        b1 = min(b1, max(b0, d2))
                        b0 = min(b0, d2)
                    if k <= 4:
                        bk = b0 if k == 1 else (b1 if k == 2 else (b2 if k == 3 else b3))
                    else:
                        bk = b4 if k == 5 else (b5 if k == 6 else (b6 if k == 7 else b7))
                if bk < bound or bound == np.inf:
                    break
                # fewer than k points under the bound (only float rounding could do that):
                # search again without it
                bound = np.inf
            # the distance to the 27 cells' boundary: one cell plus the nearest own face
            face = max(
                0.0,
                min(
                    min(gxs[0], gxs[2]),
                    min(min(gys[0], gys[2]), min(fz - z_lo, z_lo + cell_m - fz)),
                ),
            )
            g = (cell_m + face) * (1.0 - 1e-9)
            if bk > g * g and g < max_m and full and widen:
                faces[0] = gxs[0]
                faces[1] = gxs[2]
                faces[2] = gys[0]
                faces[3] = gys[2]
                faces[4] = face
                # not settled by its 27 cells: search wider in this grid (rings of cells)
                bk, g = ring_search(
                    m,
                    ixyz[o, 0] - mn0 + 1,
                    ixyz[o, 1] - mn1 + 1,
                    ixyz[o, 2] - mn2 + 1,
                    mx0 - mn0 + 3,
                    sy,
                    sz,
                    ukeys,
                    starts,
                    px,
                    py,
                    pz,
                    k,
                    cell_m,
                    faces,
                    max_m,
                    bk,
                )
            if bk <= g * g:
                prev = m
                prev_bk = bk
                out[i] = np.float32(math.sqrt(bk) * scale) if bk <= max2 else np.float32(-1.0)
            elif g >= max_m:
                out[i] = np.float32(-1.0)
            else:
                continue
            todo[i] = False
            n_done += 1
    return n_done


# --------------------------------------------------------------------------------------
# rendering
# --------------------------------------------------------------------------------------


@intrinsic
def _f32_bits(typingctx, x):  # pragma: no cover - compiled
    """The bits of a float32 as a uint32 (an LLVM bitcast, in registers: no store and reload
    through a scratch array)."""
    sig = _nbt.uint32(_nbt.float32)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], context.get_value_type(_nbt.uint32))

    return sig, codegen


@intrinsic
def _bits_f32(typingctx, x):  # pragma: no cover - compiled
    """The float32 whose bits are the uint32 ``x`` (the inverse of ``_f32_bits``)."""
    sig = _nbt.float32(_nbt.uint32)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], context.get_value_type(_nbt.float32))

    return sig, codegen


_NO_KEY = np.uint64(0xFFFFFFFFFFFFFFFF)  # an empty pixel's z-buffer key
SPLAT_BATCH = 64  # points projected together by splat_keys
KEY_PAD = 4  # the z-buffer has this many spare columns and rows (a 4x4 splat never leaves it)


@njit(cache=True, error_model="numpy", nogil=True)
def splat_keys(
    xyz,
    radius_m,
    starts,
    stops,
    n_ranges,
    R,
    eye,
    fx,
    fy,
    cx,
    cy,
    near_m,
    max_half_px,
    width,
    height,
    code0,
    code_sign,
    keys,
    codes,
    seq0,
    cover,
):  # pragma: no cover - compiled
    """Z-buffer the points ``starts[r]:stops[r]`` for r < ``n_ranges`` into ``keys`` (in
    place), in that order; returns the next free sequence number (``seq0`` plus the points
    drawn).

    A point at optical depth z >= near_m projects to (u, v) = (fx x/z + cx, fy y/z + cy)
    and covers a screen-aligned square of half-size min(fx r / z, max_half_px) pixels: every
    pixel whose centre lies in the square, and always the pixel containing (u, v).

    The z-buffer holds one uint64 key per pixel, row-major with row stride width + KEY_PAD:
    the float32 depth's bits (depths are > 0, so their bits order like the depths) above
    the point's drawing sequence number. The smallest key wins, so the nearer point wins
    and on an exact float32 tie the first drawn: the same result as a strict depth test in
    drawing order, computed with a branch-free min. ``codes[seq]`` records which point a
    sequence number is (``code0 + code_sign * i``). ``cover`` (flat like ``keys``, uint8) is set
    to 1 on every pixel a splat covers whether or not it wins; ``cover=None`` marks nothing
    (numba compiles that case apart).
    """
    stride = width + KEY_PAD
    e0 = eye[0]
    e1 = eye[1]
    e2 = eye[2]
    # the rotation in scalars: stores into the buffers would otherwise force reloads
    r00, r01, r02 = R[0, 0], R[0, 1], R[0, 2]
    r10, r11, r12 = R[1, 0], R[1, 1], R[1, 2]
    r20, r21, r22 = R[2, 0], R[2, 1], R[2, 2]
    seq = seq0
    zb = np.empty(SPLAT_BATCH)
    ub = np.empty(SPLAT_BATCH)
    vb = np.empty(SPLAT_BATCH)
    hb = np.empty(SPLAT_BATCH)
    xb = np.empty(SPLAT_BATCH)
    yb = np.empty(SPLAT_BATCH)
    wb = np.empty(SPLAT_BATCH)
    rb = np.empty(SPLAT_BATCH)
    c0b = np.empty(SPLAT_BATCH)
    c1b = np.empty(SPLAT_BATCH)
    r0b = np.empty(SPLAT_BATCH)
    r1b = np.empty(SPLAT_BATCH)
    okb = np.empty(SPLAT_BATCH, np.bool_)
    fw = np.float64(width)
    fh = np.float64(height)
    wm1 = np.float64(width - 1)
    hm1 = np.float64(height - 1)
    for rg in range(n_ranges):
        for i0 in range(starts[rg], stops[rg], SPLAT_BATCH):
            nb = min(SPLAT_BATCH, stops[rg] - i0)
            # a batch in four loops: the points' coordinates and radii into contiguous
            # float64 buffers (the (P, 3) layout keeps the compiler from vectorising the
            # next loop), the projections and the splat bounds and tests (branch-free
            # loops it vectorises: the same IEEE operations per point as a scalar loop, so
            # the same bits), then the z-buffer point by point for those that pass
            for j in range(nb):
                i = i0 + j
                xb[j] = np.float64(xyz[i, 0])
                yb[j] = np.float64(xyz[i, 1])
                wb[j] = np.float64(xyz[i, 2])
                rb[j] = np.float64(radius_m[i])
            for j in range(nb):
                dx = xb[j] - e0
                dy = yb[j] - e1
                dz = wb[j] - e2
                z = r02 * dx + r12 * dy + r22 * dz
                x = r00 * dx + r10 * dy + r20 * dz
                y = r01 * dx + r11 * dy + r21 * dz
                iz = 1.0 / z
                zb[j] = z
                ub[j] = fx * x * iz + cx
                vb[j] = fy * y * iz + cy
                hb[j] = min(fx * rb[j] * iz, max_half_px)
            for j in range(nb):
                z = zb[j]
                u = ub[j]
                v = vb[j]
                half = hb[j]
                fu = np.floor(u)
                fv = np.floor(v)
                c0 = max(min(fu, np.ceil(u - half - 0.5)), 0.0)
                c1 = min(max(fu, np.floor(u + half - 0.5)), wm1)
                r0 = max(min(fv, np.ceil(v - half - 0.5)), 0.0)
                r1 = min(max(fv, np.floor(v + half - 0.5)), hm1)
                ok = (
                    (z >= near_m)
                    & (u + half >= 0.0)
                    & (v + half >= 0.0)
                    & (u - half < fw)
                    & (v - half < fh)
                    & (c0 <= c1)
                    & (r0 <= r1)
                )
                c0b[j] = c0
                c1b[j] = c1
                r0b[j] = r0
                r1b[j] = r1
                okb[j] = ok
            for j in range(nb):
                if not okb[j]:
                    continue
                i = i0 + j
                z = zb[j]
                c0 = np.int64(c0b[j])
                c1 = np.int64(c1b[j])
                r0 = np.int64(r0b[j])
                r1 = np.int64(r1b[j])
                codes[seq] = code0 + code_sign * i
                zhi = _f32_bits(np.float32(z))  # type: ignore[call-arg,var-annotated]  # intrinsic
                key = (np.uint64(zhi) << np.uint64(32)) | np.uint64(seq)
                seq += 1
                nr = r1 - r0 + 1
                nc = c1 - c0 + 1
                base = r0 * stride + c0
                if cover is not None and nr == 1 and nc == 1:  # nearly every actor point
                    keys[base] = min(keys[base], key)
                    cover[base] = 1
                    continue
                # most map splats, 1x1 included: a fixed 2x2 block, masked (one path, no
                # branch to mispredict between the two sizes; a min with _NO_KEY is a no-op
                # and the padded buffer holds the spare column and row)
                if nr <= 2 and nc <= 2:
                    k01 = key if nc > 1 else _NO_KEY
                    k10 = key if nr > 1 else _NO_KEY
                    k11 = k01 if nr > 1 else _NO_KEY
                    keys[base] = min(keys[base], key)
                    keys[base + 1] = min(keys[base + 1], k01)
                    keys[base + stride] = min(keys[base + stride], k10)
                    keys[base + stride + 1] = min(keys[base + stride + 1], k11)
                    if cover is not None:
                        m01 = np.uint8(nc > 1)
                        m10 = np.uint8(nr > 1)
                        cover[base] = 1
                        cover[base + 1] |= m01
                        cover[base + stride] |= m10
                        cover[base + stride + 1] |= m01 & m10
                    continue
                if cover is None and nr <= 3 and nc <= 3:  # a fixed 3x3 block, masked
                    for a in range(3):
                        kr = key if a < nr else _NO_KEY
                        for b in range(3):
                            kb = kr if b < nc else _NO_KEY
                            q = base + a * stride + b
                            keys[q] = min(keys[q], kb)
                    continue
                if cover is None and nr <= 4 and nc <= 4:  # a fixed 4x4 block, masked
                    for a in range(4):
                        kr = key if a < nr else _NO_KEY
                        for b in range(4):
                            kb = kr if b < nc else _NO_KEY
                            q = base + a * stride + b
                            keys[q] = min(keys[q], kb)
                    continue
                for rr in range(r0, r1 + 1):
                    row = rr * stride
                    for q in range(row + c0, row + c1 + 1):
                        if cover is not None:
                            cover[q] = 1
                        keys[q] = min(keys[q], key)
    return seq


@njit(cache=True, error_model="numpy", nogil=True)
def resolve_keys(keys, codes, bg_rgb, act_rgb, depth, img, label):  # pragma: no cover - compiled
    """Turn a z-buffer of ``splat_keys`` into ``depth`` (H, W) float32 (inf where empty),
    ``img`` (H, W, 3) uint8 and ``label`` (H, W) uint8. A code >= 0 is a background point
    (``bg_rgb`` row), a code c <= -2 the actor point -2 - c (``act_rgb`` row). Returns the
    number of actor pixels."""
    H = label.shape[0]
    W = label.shape[1]
    stride = W + KEY_PAD
    n_actor = 0
    for r in range(H):
        for c in range(W):
            k = keys[r * stride + c]
            if k == _NO_KEY:
                depth[r, c] = np.inf
                img[r, c, 0] = 0
                img[r, c, 1] = 0
                img[r, c, 2] = 0
                label[r, c] = _EMPTY
                continue
            depth[r, c] = _bits_f32(np.uint32(k >> np.uint64(32)))  # type: ignore[call-arg]
            w = codes[np.int64(k & np.uint64(0xFFFFFFFF))]
            if w >= 0:
                img[r, c, 0] = bg_rgb[w, 0]
                img[r, c, 1] = bg_rgb[w, 1]
                img[r, c, 2] = bg_rgb[w, 2]
                label[r, c] = _BACKGROUND
            else:
                j = -2 - w
                img[r, c, 0] = act_rgb[j, 0]
                img[r, c, 1] = act_rgb[j, 1]
                img[r, c, 2] = act_rgb[j, 2]
                label[r, c] = _ACTOR
                n_actor += 1
    return n_actor


@njit(cache=True, error_model="numpy", nogil=True)
def block_geometry(box_min, box_max, box_pad):  # pragma: no cover - compiled
    """(B, 8) float64 per block: centre (3), edges (3), half diagonal and culling radius
    (half diagonal + largest splat radius ``box_pad``), as ``visible_ranges`` reads them
    (computed once per call of ``render_views``, not once per view)."""
    n = box_min.shape[0]
    geom = np.empty((n, 8))
    for b in range(n):
        e0 = box_max[b, 0] - box_min[b, 0]
        e1 = box_max[b, 1] - box_min[b, 1]
        e2 = box_max[b, 2] - box_min[b, 2]
        half_diag = 0.5 * math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        geom[b, 0] = 0.5 * (box_min[b, 0] + box_max[b, 0])
        geom[b, 1] = 0.5 * (box_min[b, 1] + box_max[b, 1])
        geom[b, 2] = 0.5 * (box_min[b, 2] + box_max[b, 2])
        geom[b, 3] = e0
        geom[b, 4] = e1
        geom[b, 5] = e2
        geom[b, 6] = half_diag
        geom[b, 7] = half_diag + box_pad[b]
    return geom


@njit(cache=True, error_model="numpy", nogil=True)
def visible_ranges(
    geom,
    box_min,
    box_max,
    offsets,
    chunk_offsets,
    chunk_start,
    sphere,
    R,
    eye,
    tan_h,
    tan_v,
    near_m,
    max_range_m,
    fx,
    level_voxel_m,
    lod,
    starts,
    stops,
):  # pragma: no cover - compiled
    """The point ranges ``starts[j]:stops[j]`` (j < the returned count, in block order) one
    view draws: every block not culled, at its LOD level (numba twin of
    ``render.select_blocks_numpy``). ``geom`` is ``block_geometry``'s.

    Culling: the block's bounding sphere, grown by its largest splat radius, lies wholly
    behind the near plane or outside one of the four side planes of the frustum, or the box
    is farther than ``max_range_m``. ``lod`` = (lod_factor, points_per_px,
    max_extra_levels, n_pixels). Distance rule: the coarsest level whose voxel is <=
    lod_factor * (distance to the box) / fx, i.e. at most ``lod_factor`` pixels at the
    box's nearest point. Density rule (points_per_px > 0): up to ``max_extra_levels``
    coarser while the level still has at least points_per_px points per pixel of the box's
    projected area (faces weighted by their obliquity, at most the whole image), which thins
    surfaces seen at grazing angles. Empty ranges are left out.

    Within a block drawn in part, each chunk (``chunk_spheres``) whose sphere lies wholly
    behind the near plane or outside a side plane is left out too: every point in it has
    its splat sphere outside that plane, so its square misses the image (the per-point
    test of ``splat_keys`` would skip it; the principal point is the image centre), and
    leaving it out changes no sequence number. Ranges that touch are merged.
    """
    nh = 1.0 / math.sqrt(1.0 + tan_h * tan_h)
    nv = 1.0 / math.sqrt(1.0 + tan_v * tan_v)
    r00, r01, r02 = R[0, 0], R[0, 1], R[0, 2]
    r10, r11, r12 = R[1, 0], R[1, 1], R[1, 2]
    r20, r21, r22 = R[2, 0], R[2, 1], R[2, 2]
    ex = eye[0]
    ey = eye[1]
    ez = eye[2]
    n_levels = level_voxel_m.shape[0]
    n = 0
    for b in range(geom.shape[0]):
        rad = geom[b, 7]
        dx = geom[b, 0] - ex
        dy = geom[b, 1] - ey
        dz = geom[b, 2] - ez
        z = r02 * dx + r12 * dy + r22 * dz
        if z < near_m - rad:
            continue
        x = r00 * dx + r10 * dy + r20 * dz
        if (x - z * tan_h) * nh > rad or (-x - z * tan_h) * nh > rad:
            continue
        y = r01 * dx + r11 * dy + r21 * dz
        if (y - z * tan_v) * nv > rad or (-y - z * tan_v) * nv > rad:
            continue
        # distance from the eye to the box
        qx = max(box_min[b, 0] - ex, 0.0, ex - box_max[b, 0])
        qy = max(box_min[b, 1] - ey, 0.0, ey - box_max[b, 1])
        qz = max(box_min[b, 2] - ez, 0.0, ez - box_max[b, 2])
        dmin = math.sqrt(qx * qx + qy * qy + qz * qz)
        if dmin > max_range_m:
            continue
        allowed = lod[0] * dmin / fx
        level = 0
        while level + 1 < n_levels and level_voxel_m[level + 1] <= allowed:
            level += 1
        half_diag = geom[b, 6]
        if lod[1] > 0.0 and z > half_diag:
            e0 = geom[b, 3]
            e1 = geom[b, 4]
            e2 = geom[b, 5]
            area_px = (
                (e1 * e2 * abs(dx) + e0 * e2 * abs(dy) + e0 * e1 * abs(dz)) * fx * fx / (z * z * z)
            )
            area_px = min(area_px, lod[3])
            top = min(n_levels - 1, level + int(lod[2]))
            while (
                level < top
                and offsets[level + 1, b + 1] - offsets[level + 1, b] >= lod[1] * area_px
            ):
                level += 1
        a = offsets[level, b]
        e = offsets[level, b + 1]
        if e == a:
            continue
        if (
            z >= near_m + rad
            and (x - z * tan_h) * nh < -rad
            and (-x - z * tan_h) * nh < -rad
            and (y - z * tan_v) * nv < -rad
            and (-y - z * tan_v) * nv < -rad
        ):
            starts[n] = a  # the whole block inside the frustum: every chunk drawn
            stops[n] = e
            n += 1
            continue
        for j in range(chunk_offsets[level, b], chunk_offsets[level, b + 1]):
            cr = sphere[j, 3]
            dx = sphere[j, 0] - ex
            dy = sphere[j, 1] - ey
            dz = sphere[j, 2] - ez
            cz = r02 * dx + r12 * dy + r22 * dz
            if cz < near_m - cr:
                continue
            cxx = r00 * dx + r10 * dy + r20 * dz
            if (cxx - cz * tan_h) * nh > cr or (-cxx - cz * tan_h) * nh > cr:
                continue
            cy = r01 * dx + r11 * dy + r21 * dz
            if (cy - cz * tan_v) * nv > cr or (-cy - cz * tan_v) * nv > cr:
                continue
            s0 = chunk_start[j]
            if n > 0 and stops[n - 1] == s0:
                stops[n - 1] = chunk_start[j + 1]
            else:
                starts[n] = s0
                stops[n] = chunk_start[j + 1]
                n += 1
    return n


@njit(cache=True, error_model="numpy", nogil=True)
def max_drawn(offsets, n_actor):  # pragma: no cover - compiled
    """An upper bound on the points one view draws: every block at its largest level, plus
    ``n_actor`` (the size of a ``codes`` array for ``render_one``)."""
    n = n_actor
    for b in range(offsets.shape[1] - 1):
        m = 0
        for lv in range(offsets.shape[0]):
            m = max(m, offsets[lv, b + 1] - offsets[lv, b])
        n += m
    return n


@njit(cache=True, error_model="numpy", nogil=True)
def draw_view(
    bg_xyz,
    bg_radius,
    offsets,
    box_min,
    box_max,
    geom,
    chunk_offsets,
    chunk_start,
    sphere,
    level_voxel_m,
    act_xyz,
    act_radius,
    a0,
    a1,
    R,
    eye,
    width,
    height,
    fx,
    fy,
    cx,
    cy,
    tan_h,
    tan_v,
    near_m,
    max_range_m,
    lod,
    max_half_px,
    draw_background,
    keys,
    codes,
    cover,
    ranges,
):  # pragma: no cover - compiled
    """Z-buffer one view from scratch into ``keys`` / ``codes`` / ``cover``: every visible
    block of the prepared background at its LOD level (unless ``draw_background`` is
    False), then the actor points ``act_xyz[a0:a1]`` (marking their footprint in ``cover``).
    Arguments as ``render_one``'s; returns the points drawn. ``resolve_keys`` turns the
    z-buffer into an image, ``score_keys`` scores it straight from the z-buffer."""
    keys[:] = _NO_KEY
    cover[:] = 0
    starts = ranges[0]
    stops = ranges[1]
    seq = 0
    if draw_background:
        n = visible_ranges(
            geom,
            box_min,
            box_max,
            offsets,
            chunk_offsets,
            chunk_start,
            sphere,
            R,
            eye,
            tan_h,
            tan_v,
            near_m,
            max_range_m,
            fx,
            level_voxel_m,
            lod,
            starts,
            stops,
        )
        seq = splat_keys(
            bg_xyz,
            bg_radius,
            starts,
            stops,
            n,
            R,
            eye,
            fx,
            fy,
            cx,
            cy,
            near_m,
            max_half_px,
            width,
            height,
            0,
            1,
            keys,
            codes,
            seq,
            None,
        )
    starts[0] = 0
    stops[0] = a1 - a0
    return splat_keys(
        act_xyz[a0:a1],
        act_radius,
        starts,
        stops,
        1,
        R,
        eye,
        fx,
        fy,
        cx,
        cy,
        near_m,
        max_half_px,
        width,
        height,
        -2,
        -1,
        keys,
        codes,
        seq,
        cover,
    )


@njit(cache=True, error_model="numpy", nogil=True)
def render_one(
    bg_xyz,
    bg_rgb,
    bg_radius,
    offsets,
    box_min,
    box_max,
    geom,
    chunk_offsets,
    chunk_start,
    sphere,
    level_voxel_m,
    act_xyz,
    act_rgb,
    act_radius,
    a0,
    a1,
    R,
    eye,
    fx,
    fy,
    cx,
    cy,
    tan_h,
    tan_v,
    near_m,
    max_range_m,
    lod,
    max_half_px,
    draw_background,
    keys,
    codes,
    cover,
    ranges,
    depth,
    img,
    label,
):  # pragma: no cover - compiled
    """Render one view from scratch: every visible block of the prepared background at its
    LOD level (unless ``draw_background`` is False), then the actor points
    ``act_xyz[a0:a1]`` (marking their footprint in ``cover``), into
    ``depth``/``img``/``label`` (H, W); ``act_rgb`` and ``act_radius`` (a1 - a0 rows) are
    those points' colours and radii (the same at every pose).
    ``geom`` is ``block_geometry(box_min, box_max, box_pad)``, the chunks those of
    ``chunk_spheres``. Work arrays: ``keys`` ((H + KEY_PAD) * (W + KEY_PAD),) uint64,
    ``codes`` (``max_drawn``,) int64, ``cover`` like ``keys`` but
    uint8, ``ranges`` (2, K + 1) int64 (K chunks). Returns
    (points drawn, actor pixels visible, actor pixels covered)."""
    H = label.shape[0]
    W = label.shape[1]
    seq = draw_view(
        bg_xyz,
        bg_radius,
        offsets,
        box_min,
        box_max,
        geom,
        chunk_offsets,
        chunk_start,
        sphere,
        level_voxel_m,
        act_xyz,
        act_radius,
        a0,
        a1,
        R,
        eye,
        W,
        H,
        fx,
        fy,
        cx,
        cy,
        tan_h,
        tan_v,
        near_m,
        max_range_m,
        lod,
        max_half_px,
        draw_background,
        keys,
        codes,
        cover,
        ranges,
    )
    n_vis = resolve_keys(keys, codes, bg_rgb, act_rgb, depth, img, label)
    n_cov = 0
    stride = W + KEY_PAD
    for r in range(H):
        for c in range(W):
            n_cov += cover[r * stride + c]
    return seq, n_vis, n_cov


# --------------------------------------------------------------------------------------
# detectability (variance ratio) of a rendered view
# --------------------------------------------------------------------------------------


@njit(cache=True, error_model="numpy", nogil=True)
def score_keys(
    keys,
    codes,
    cover,
    bg_rgb,
    act_rgb,
    width,
    height,
    bins,
    eps,
    w_max,
    d_c_px,
    n_llr,
    weighted,
    var_floor,
    min_actor_px,
    window_factor,
    d_c_actor_factor,
    work,
    hist_a,
    hist_b,
):  # pragma: no cover - compiled
    """Variance ratio of the view a z-buffer of ``draw_view`` holds, read straight from it:
    the numba twin of ``detectability.variance_ratio`` on the resolved view, with no image,
    label or depth written. ``keys``, ``codes`` and ``cover`` as ``draw_view`` leaves them
    (a code >= 0 is the background point of colour ``bg_rgb[code]``, a code c <= -2 the
    actor point of colour ``act_rgb[-2 - c]``).

    One pass over the pixels counts the RGB bins of the actor and background pixels
    (integers), the actor's centroid and box, and lists the background pixels in row-major
    order; I_l and its histogram bin are computed once per occupied colour bin; the actor's
    I_l histogram is then a sum over colour bins (whole numbers: exact in any order) and
    the background's weighted histogram one pass over the listed pixels in row-major order
    (each bin's float sum in the order of the pixel pass, so the same bits; a pixel
    farther than d_c, by a squared distance clear of rounding, weighs 1 without a square
    root). ``window_factor`` > 0 restricts the background to the window of that many
    actor-box sides around the box centre; ``d_c_actor_factor`` > 0 makes d_c that many
    box heights (else ``d_c_px``).

    Work arrays (overwritten): ``work`` (``score_work_size``,) int64; ``hist_a``,
    ``hist_b`` (n_llr,) float64. Returns (score, actor pixels visible, actor pixels
    covered): score -1.0 when fewer than ``min_actor_px`` actor pixels, -2.0 when no
    background pixel.
    """
    stride = width + KEY_PAD
    nq = bins * bins * bins
    bb = bins * bins
    count_a = work[:nq]
    count_b = work[nq : 2 * nq]
    k_of = work[2 * nq : 3 * nq]
    touched = work[3 * nq : 4 * nq]
    bg_px = work[4 * nq : 4 * nq + width * height]  # q | row << 20 | col << 40
    count_a[:] = 0
    count_b[:] = 0
    n_t = 0
    n_a = 0
    n_b = 0
    n_cov = 0
    su = 0
    sv = 0
    r0 = height
    r1 = -1
    c0 = width
    c1 = -1
    for r in range(height):
        row = r * stride
        for c in range(width):
            n_cov += cover[row + c]
            key = keys[row + c]
            if key == _NO_KEY:
                continue
            q = codes[np.int64(key & np.uint64(0xFFFFFFFF))]
            if q >= 0:
                q = (
                    ((bg_rgb[q, 0] * bins) >> 8) * bb
                    + ((bg_rgb[q, 1] * bins) >> 8) * bins
                    + ((bg_rgb[q, 2] * bins) >> 8)
                )
                if count_b[q] == 0 and count_a[q] == 0:
                    touched[n_t] = q
                    n_t += 1
                count_b[q] += 1
                bg_px[n_b] = q | (r << 20) | (c << 40)
                n_b += 1
            else:
                j = -2 - q
                q = (
                    ((act_rgb[j, 0] * bins) >> 8) * bb
                    + ((act_rgb[j, 1] * bins) >> 8) * bins
                    + ((act_rgb[j, 2] * bins) >> 8)
                )
                if count_a[q] == 0 and count_b[q] == 0:
                    touched[n_t] = q
                    n_t += 1
                count_a[q] += 1
                n_a += 1
                su += c
                sv += r
                r0 = min(r0, r)
                r1 = max(r1, r)
                c0 = min(c0, c)
                c1 = max(c1, c)
    if n_a < min_actor_px or n_a == 0:
        return -1.0, n_a, n_cov
    if d_c_actor_factor > 0.0:
        d_c_px = d_c_actor_factor * (r1 - r0 + 1)
    mask20 = (1 << 20) - 1
    if window_factor > 0.0:  # keep the window's background pixels, in order
        rc = 0.5 * (r0 + r1)
        cc = 0.5 * (c0 + c1)
        hr = 0.5 * window_factor * (r1 - r0 + 1)
        hc = 0.5 * window_factor * (c1 - c0 + 1)
        m = 0
        for i in range(n_b):
            e = bg_px[i]
            r = (e >> 20) & mask20
            c = e >> 40
            if abs(r - rc) > hr or abs(c - cc) > hc:
                count_b[e & mask20] -= 1
                continue
            bg_px[m] = e
            m += 1
        n_b = m
    if n_b == 0:
        return -2.0, n_a, n_cov
    ua = su / n_a
    va = sv / n_a
    hmax = math.log(1.0 / eps)
    for j in range(n_llr):
        hist_a[j] = 0.0
        hist_b[j] = 0.0
    # I_l and its histogram bin once per occupied colour bin
    for t in range(n_t):
        q = touched[t]
        if count_a[q] > 0 or count_b[q] > 0:
            pa = max(count_a[q] / n_a, eps)
            pb = max(count_b[q] / n_b, eps)
            h = math.log(pa / pb)
            k = int(math.floor((h + hmax) / (2.0 * hmax) * n_llr))
            k = min(max(k, 0), n_llr - 1)
            k_of[q] = k
            hist_a[k] += np.float64(count_a[q])
    # beyond this squared distance the distance rounds above d_c (a relative margin of
    # 1e-12 over the rounding of the square and the root)
    far2 = d_c_px * d_c_px * (1.0 + 1e-12)
    wsum = 0.0
    kp = -1
    acc = 0.0  # hist_b[kp], held while the pixels stay in one bin
    for i in range(n_b):
        e = bg_px[i]
        k = k_of[e & mask20]
        w = 1.0
        if weighted:
            du = (e >> 40) - ua
            dv = ((e >> 20) & mask20) - va
            d2 = du * du + dv * dv
            if not d2 > far2:
                d = math.sqrt(d2)
                if d <= d_c_px:
                    w = w_max * (1.0 - d / d_c_px) + d / d_c_px
        if k != kp:
            if kp >= 0:
                hist_b[kp] = acc
            kp = k
            acc = hist_b[k]
        acc += w
        wsum += w
    hist_b[kp] = acc
    # moments with respect to bin centres
    step = 2.0 * hmax / n_llr
    ma = 0.0
    mb = 0.0
    for j in range(n_llr):
        hj = -hmax + (j + 0.5) * step
        hist_a[j] /= n_a
        hist_b[j] /= wsum
        ma += hist_a[j] * hj
        mb += hist_b[j] * hj
    mm = 0.5 * (ma + mb)
    va_ = 0.0
    vb_ = 0.0
    vm_ = 0.0
    for j in range(n_llr):
        hj = -hmax + (j + 0.5) * step
        va_ += hist_a[j] * (hj - ma) ** 2
        vb_ += hist_b[j] * (hj - mb) ** 2
        vm_ += 0.5 * (hist_a[j] + hist_b[j]) * (hj - mm) ** 2
    return vm_ / (va_ + vb_ + var_floor), n_a, n_cov


def score_work_size(bins: int, width: int, height: int) -> int:
    """Length of ``score_keys``'s int64 work array for ``bins`` per channel and a
    ``width`` x ``height`` view."""
    return 4 * bins**3 + width * height


@njit(cache=True, error_model="numpy", nogil=True)
def look_at_rotations(eyes, targets):  # pragma: no cover - compiled
    """R_world_cam (V, 3, 3) of cameras at ``eyes`` (V, 3) looking at ``targets`` (V, 3)
    (numba twin of ``detectability.look_at_rotations_numpy``: the same products, sums and
    divisions per element, so the same bits). Returns (ok, R); ok False when an eye
    coincides with its target (|d| <= 1e-9 m)."""
    v = eyes.shape[0]
    out = np.empty((v, 3, 3))
    for i in range(v):
        d0 = targets[i, 0] - eyes[i, 0]
        d1 = targets[i, 1] - eyes[i, 1]
        d2 = targets[i, 2] - eyes[i, 2]
        n = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        if not n > 1e-9:
            return False, out
        z0 = d0 / n
        z1 = d1 / n
        z2 = d2 / n
        # x = z x up, y = z x x, as np.cross computes them
        x0 = z1 * 1.0 - z2 * 0.0
        x1 = z2 * 0.0 - z0 * 1.0
        x2 = z0 * 0.0 - z1 * 0.0
        nx = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
        if nx < 1e-9:  # looking straight up or down: image x is east
            x0, x1, x2 = 1.0, 0.0, 0.0
        else:
            x0 = x0 / nx
            x1 = x1 / nx
            x2 = x2 / nx
        out[i, 0, 0] = x0
        out[i, 1, 0] = x1
        out[i, 2, 0] = x2
        out[i, 0, 1] = z1 * x2 - z2 * x1
        out[i, 1, 1] = z2 * x0 - z0 * x2
        out[i, 2, 1] = z0 * x1 - z1 * x0
        out[i, 0, 2] = z0
        out[i, 1, 2] = z1
        out[i, 2, 2] = z2
    return True, out


@njit(cache=True, error_model="numpy", nogil=True)
def rotations_t_f32(q_wxyz):  # pragma: no cover - compiled
    """The float32 transposes of the rotations of N unit quaternions (N, 4) side by side:
    (3, 3N) float32, columns 3i..3i+2 holding R_i^T (``geometry.quat_to_rot``'s float64
    entries, the same operations, then rounded to float32 as ``astype`` does)."""
    n = q_wxyz.shape[0]
    out = np.empty((3, 3 * n), np.float32)
    for i in range(n):
        w = q_wxyz[i, 0]
        x = q_wxyz[i, 1]
        y = q_wxyz[i, 2]
        z = q_wxyz[i, 3]
        c = 3 * i
        # out[k, c + j] = R[j, k]
        out[0, c + 0] = np.float32(1 - 2 * (y * y + z * z))
        out[1, c + 0] = np.float32(2 * (x * y - w * z))
        out[2, c + 0] = np.float32(2 * (x * z + w * y))
        out[0, c + 1] = np.float32(2 * (x * y + w * z))
        out[1, c + 1] = np.float32(1 - 2 * (x * x + z * z))
        out[2, c + 1] = np.float32(2 * (y * z - w * x))
        out[0, c + 2] = np.float32(2 * (x * z - w * y))
        out[1, c + 2] = np.float32(2 * (y * z + w * x))
        out[2, c + 2] = np.float32(1 - 2 * (x * x + y * y))
    return out


@njit(cache=True, error_model="numpy", nogil=True)
def offset_poses(prod, p_enu_m):  # pragma: no cover - compiled
    """(N * P, 3) float32: row i * P + p is ``prod[p, 3i:3i + 3]`` (float32, P rows) plus
    the float32 rounding of ``p_enu_m[i]`` (N, 3) float64, a float32 addition each."""
    m = prod.shape[0]
    n = p_enu_m.shape[0]
    out = np.empty((n * m, 3), np.float32)
    for i in range(n):
        o0 = np.float32(p_enu_m[i, 0])
        o1 = np.float32(p_enu_m[i, 1])
        o2 = np.float32(p_enu_m[i, 2])
        c = 3 * i
        for p in range(m):
            r = i * m + p
            out[r, 0] = prod[p, c] + o0
            out[r, 1] = prod[p, c + 1] + o1
            out[r, 2] = prod[p, c + 2] + o2
    return out


@njit(cache=True, error_model="numpy", nogil=True)
def view_setup(eyes, centres, counts):  # pragma: no cover - compiled
    """Per view of a replan (``counts[i]`` views, in order, look at ``centres[i]``): its
    target (V, 3) (``np.repeat(centres, counts, axis=0)``), rotation (V, 3, 3)
    (``look_at_rotations``), distance to the target (V,) (as ``np.linalg.norm(targets -
    eyes, axis=1)`` computes it: ((d0 d0 + d1 d1) + d2 d2) then the root) and actor pose
    (V,) int64. Returns (ok, targets, R, distances, pose index); ok False when an eye
    coincides with its target."""
    n = eyes.shape[0]
    targets = np.empty((n, 3))
    pose = np.empty(n, np.int64)
    dist = np.empty(n)
    v = 0
    for i in range(counts.shape[0]):
        for _ in range(counts[i]):
            targets[v, 0] = centres[i, 0]
            targets[v, 1] = centres[i, 1]
            targets[v, 2] = centres[i, 2]
            pose[v] = i
            v += 1
    for v in range(n):
        d0 = targets[v, 0] - eyes[v, 0]
        d1 = targets[v, 1] - eyes[v, 1]
        d2 = targets[v, 2] - eyes[v, 2]
        dist[v] = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    ok, R = look_at_rotations(eyes, targets)
    return ok, targets, R, dist, pose


@njit(cache=True, error_model="numpy", nogil=True)
def finish_views(
    scores, actor_px, unoccluded_px, crop, min_px, visible_frac, min_actor_px
):  # pragma: no cover - compiled
    """The scores (V,) float64 after the crop's hidden test and the visible fractions
    (V,) float64 (``actor_px / unoccluded_px``, NaN where nothing is covered), both new
    arrays. With ``crop``, a view keeps its score only with ``actor_px`` at least
    max(min(``min_px``, ceil(``visible_frac`` x ``unoccluded_px``)), ``min_actor_px``)
    (``detectability.crop_hidden_threshold``, the same float64 operations), else 0."""
    n = scores.shape[0]
    out = np.empty(n)
    frac = np.empty(n)
    for v in range(n):
        u = unoccluded_px[v]
        frac[v] = actor_px[v] / u if u > 0 else np.nan
        s = scores[v]
        if crop:
            thr = max(min(min_px, np.ceil(visible_frac * np.float64(u))), min_actor_px)
            if not actor_px[v] >= thr:
                s = 0.0
        out[v] = s
    return out, frac


@njit(cache=True, error_model="numpy", nogil=True)
def score_views(
    bg_xyz,
    bg_rgb,
    bg_radius,
    offsets,
    box_min,
    box_max,
    box_pad,
    chunk_offsets,
    chunk_start,
    sphere,
    level_voxel_m,
    act_xyz,
    act_rgb,
    act_radius,
    act_offsets,
    view_actor,
    Rs,
    eyes,
    width,
    height,
    fx,
    fy,
    cx,
    cy,
    tan_h,
    tan_v,
    near_m,
    max_range_m,
    lod,
    max_half_px,
    bins,
    eps,
    w_max,
    d_c_px,
    n_llr,
    weighted,
    var_floor,
    min_actor_px,
    window_factor,
    d_c_actor_factor,
):  # pragma: no cover - compiled
    """Render and score V views in one call: per view ``draw_view`` then ``score_keys`` on
    the same z-buffer (every work array allocated once for all views; no image is written).

    ``act_xyz`` holds the actor cloud at every predicted pose, concatenated; pose ``i``
    occupies ``act_offsets[i]:act_offsets[i + 1]`` (``act_rgb`` and ``act_radius``: one
    pose's colours and radii, the same at every pose). View ``v`` looks from ``eyes[v]``
    with rotation ``Rs[v]`` at the actor pose ``view_actor[v]``. Returns (scores (V,)
    float64, points drawn (V,), actor_px (V,), unoccluded_px (V,) int64): actor_px counts
    the pixels the actor wins in the z-test against the background, unoccluded_px the
    pixels its splats cover at all (what a render without background would label actor),
    from the same splat pass. A view with fewer than ``min_actor_px`` actor pixels, or no
    background pixel, scores 0.
    """
    n_views = Rs.shape[0]
    scores = np.zeros(n_views, np.float64)
    drawn = np.zeros(n_views, np.int64)
    actor_px = np.zeros(n_views, np.int64)
    unoccluded_px = np.zeros(n_views, np.int64)
    n_keys = (height + KEY_PAD) * (width + KEY_PAD)
    keys = np.empty(n_keys, np.uint64)
    cover = np.empty(n_keys, np.uint8)
    n_act = 0
    for a in range(act_offsets.shape[0] - 1):
        n_act = max(n_act, act_offsets[a + 1] - act_offsets[a])
    codes = np.empty(max_drawn(offsets, n_act), np.int64)
    geom = block_geometry(box_min, box_max, box_pad)
    ranges = np.empty((2, sphere.shape[0] + 1), np.int64)
    work = np.empty(4 * bins * bins * bins + width * height, np.int64)
    hist_a = np.empty(n_llr, np.float64)
    hist_b = np.empty(n_llr, np.float64)
    for v in range(n_views):
        a = view_actor[v]
        drawn[v] = draw_view(
            bg_xyz,
            bg_radius,
            offsets,
            box_min,
            box_max,
            geom,
            chunk_offsets,
            chunk_start,
            sphere,
            level_voxel_m,
            act_xyz,
            act_radius,
            act_offsets[a],
            act_offsets[a + 1],
            Rs[v],
            eyes[v],
            width,
            height,
            fx,
            fy,
            cx,
            cy,
            tan_h,
            tan_v,
            near_m,
            max_range_m,
            lod,
            max_half_px,
            True,
            keys,
            codes,
            cover,
            ranges,
        )
        s, actor_px[v], unoccluded_px[v] = score_keys(
            keys,
            codes,
            cover,
            bg_rgb,
            act_rgb,
            width,
            height,
            bins,
            eps,
            w_max,
            d_c_px,
            n_llr,
            weighted,
            var_floor,
            min_actor_px,
            window_factor,
            d_c_actor_factor,
            work,
            hist_a,
            hist_b,
        )
        scores[v] = s if s >= 0.0 else 0.0
    return scores, drawn, actor_px, unoccluded_px
