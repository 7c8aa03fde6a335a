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

_EMPTY = 0
_BACKGROUND = 1
_ACTOR = 2


# --------------------------------------------------------------------------------------
# point spacing (splat size) estimation
# --------------------------------------------------------------------------------------


@njit(cache=True, error_model="numpy", nogil=True)
def knn_spacing(xyz, query, cell_m, k):  # pragma: no cover - compiled
    """Local surface point spacing (P,) float32 of the points of ``xyz`` (P, 3) where
    ``query`` (P,) bool is set (NaN elsewhere).

    For points sampled on a surface with spacing s, the k-th nearest neighbour lies at
    about r_k = s * sqrt(k / pi); we return r_k / sqrt(k / pi), searching the 27 grid cells
    of edge ``cell_m`` around each point, and -1 when fewer than k neighbours lie within
    ``cell_m`` (the caller retries those with a larger cell).

    The points are sorted by cell (x, y, then z) into a contiguous copy, so a cell and the
    two above and below it are one run of that copy; the runs of the nine neighbouring
    columns are found with one forward-only pointer per column offset (the cells are
    visited in key order, so every target key only grows): no search per cell, and the
    distance loops read memory in order. The own column is searched first; a neighbour
    column is skipped when the point's distance to it (with a margin for float32 rounding)
    is already no less than the k-th nearest distance found.
    """
    n = xyz.shape[0]
    out = np.full(n, np.nan, np.float32)
    if n == 0:
        return out
    inv = 1.0 / cell_m
    keys = np.empty(n, np.int64)
    ix = np.empty(n, np.int64)
    iy = np.empty(n, np.int64)
    iz = np.empty(n, np.int64)
    mx = np.int64(1 << 62)
    my = mx
    mz = mx
    for i in range(n):
        ix[i] = np.int64(math.floor(xyz[i, 0] * inv))
        iy[i] = np.int64(math.floor(xyz[i, 1] * inv))
        iz[i] = np.int64(math.floor(xyz[i, 2] * inv))
        mx = min(mx, ix[i])
        my = min(my, iy[i])
        mz = min(mz, iz[i])
    # keys with a one-cell margin so that neighbour offsets stay non-negative
    sy = np.int64(1 << 21)
    sz = np.int64(1 << 21)
    for i in range(n):
        ix[i] -= mx - 1
        iy[i] -= my - 1
        iz[i] -= mz - 1
        keys[i] = (ix[i] * sy + iy[i]) * sz + iz[i]
    order = np.argsort(keys)
    sk = keys[order]
    pts = np.empty((n, 3), xyz.dtype)  # the points in cell order
    for m in range(n):
        pts[m, 0] = xyz[order[m], 0]
        pts[m, 1] = xyz[order[m], 1]
        pts[m, 2] = xyz[order[m], 2]
    # occupied cells: unique keys and the start of each run in sorted order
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
    best = np.empty(k, np.float64)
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
    cell2 = cell_m * cell_m
    visit = np.array([4, 1, 3, 5, 7, 0, 2, 6, 8])  # own column, then its edge and corner neighbours
    for c in range(n_cells):
        any_query = False
        for m in range(starts[c], starts[c + 1]):
            if query[order[m]]:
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
        for m in range(starts[c], starts[c + 1]):
            i = order[m]
            if not query[i]:
                continue
            for j in range(k):
                best[j] = np.inf
            px = pts[m, 0]
            py = pts[m, 1]
            pz = pts[m, 2]
            # the point's distance to its own cell's x and y faces: a neighbour column whose
            # nearest possible point is no nearer than the k-th best so far is skipped
            x_lo = (ix[i] + mx - 1) * cell_m
            y_lo = (iy[i] + my - 1) * cell_m
            gap_x0 = max(px - x_lo - 1e-9, 0.0)
            gap_x1 = max(x_lo + cell_m - px - 1e-9, 0.0)
            gap_y0 = max(py - y_lo - 1e-9, 0.0)
            gap_y1 = max(y_lo + cell_m - py - 1e-9, 0.0)
            for rank in range(9):
                r = visit[rank]
                if rank > 0:
                    ox = r // 3 - 1
                    oy = r % 3 - 1
                    gx = gap_x0 if ox < 0 else (gap_x1 if ox > 0 else 0.0)
                    gy = gap_y0 if oy < 0 else (gap_y1 if oy > 0 else 0.0)
                    if (gx * gx + gy * gy) * (1.0 - 1e-5) >= best[k - 1]:
                        continue
                for mm in range(lo[r], hi[r]):
                    if mm == m:
                        continue
                    dx = pts[mm, 0] - px
                    dy = pts[mm, 1] - py
                    dz = pts[mm, 2] - pz
                    d2 = dx * dx + dy * dy + dz * dz
                    if d2 < best[k - 1]:
                        u = k - 1
                        while u > 0 and best[u - 1] > d2:
                            best[u] = best[u - 1]
                            u -= 1
                        best[u] = d2
            if best[k - 1] > cell2:
                out[i] = -1.0
            else:
                out[i] = math.sqrt(best[k - 1]) * scale
    return out


# --------------------------------------------------------------------------------------
# rendering
# --------------------------------------------------------------------------------------


_NO_KEY = np.uint64(0xFFFFFFFFFFFFFFFF)  # an empty pixel's z-buffer key
KEY_PAD = 4  # the z-buffer has this many spare columns and rows (a 4x4 splat never leaves it)


@njit(cache=True, error_model="numpy", nogil=True)
def splat_keys(
    xyz,
    radius_m,
    start,
    stop,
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
    n_drawn,
    zbits,
    cover,
):  # pragma: no cover - compiled
    """Z-buffer the points ``start:stop`` into ``keys`` (in place).

    A point at optical depth z >= near_m projects to (u, v) = (fx x/z + cx, fy y/z + cy)
    and covers a screen-aligned square of half-size min(fx r / z, max_half_px) pixels: every
    pixel whose centre lies in the square, and always the pixel containing (u, v).

    The z-buffer holds one uint64 key per pixel, row-major with row stride width + KEY_PAD:
    the float32 depth's bits (depths are > 0, so their bits order like the depths) above
    the point's drawing sequence number. The smallest key wins, so the nearer point wins
    and on an exact float32 tie the first drawn: the same result as a strict depth test in
    drawing order, computed with a branch-free min. ``codes[seq]`` records which point a
    sequence number is (``code0 + code_sign * i``); ``n_drawn[0]`` counts them.
    ``zbits`` is a (1,) float32 scratch cell (its bits are the key's high half). ``cover``
    (flat like ``keys``, uint8) is set to 1 on every pixel a splat covers whether or not it
    wins; ``cover=None`` marks nothing (numba compiles that case apart).
    """
    stride = width + KEY_PAD
    e0 = eye[0]
    e1 = eye[1]
    e2 = eye[2]
    # the rotation in scalars: stores into the buffers would otherwise force reloads
    r00, r01, r02 = R[0, 0], R[0, 1], R[0, 2]
    r10, r11, r12 = R[1, 0], R[1, 1], R[1, 2]
    r20, r21, r22 = R[2, 0], R[2, 1], R[2, 2]
    bits = zbits.view(np.uint32)
    for i in range(start, stop):
        dx = np.float64(xyz[i, 0]) - e0
        dy = np.float64(xyz[i, 1]) - e1
        dz = np.float64(xyz[i, 2]) - e2
        z = r02 * dx + r12 * dy + r22 * dz
        if z < near_m:
            continue
        x = r00 * dx + r10 * dy + r20 * dz
        y = r01 * dx + r11 * dy + r21 * dz
        iz = 1.0 / z
        u = fx * x * iz + cx
        v = fy * y * iz + cy
        half = fx * np.float64(radius_m[i]) * iz
        if half > max_half_px:
            half = max_half_px
        if u + half < 0.0 or v + half < 0.0 or u - half >= width or v - half >= height:
            continue
        fu = math.floor(u)
        fv = math.floor(v)
        c0 = min(fu, math.ceil(u - half - 0.5))
        c1 = max(fu, math.floor(u + half - 0.5))
        r0 = min(fv, math.ceil(v - half - 0.5))
        r1 = max(fv, math.floor(v + half - 0.5))
        c0 = max(c0, 0)
        r0 = max(r0, 0)
        c1 = min(c1, width - 1)
        r1 = min(r1, height - 1)
        if c0 > c1 or r0 > r1:
            continue
        seq = n_drawn[0]
        n_drawn[0] = seq + 1
        codes[seq] = code0 + code_sign * i
        zbits[0] = np.float32(z)
        key = (np.uint64(bits[0]) << np.uint64(32)) | np.uint64(seq)
        nr = r1 - r0 + 1
        nc = c1 - c0 + 1
        base = r0 * stride + c0
        if cover is None and nr <= 2 and nc <= 2:  # most splats: a fixed 2x2 block, masked
            k01 = key if nc > 1 else _NO_KEY
            k10 = key if nr > 1 else _NO_KEY
            k11 = k01 if nr > 1 else _NO_KEY
            keys[base] = min(keys[base], key)
            keys[base + 1] = min(keys[base + 1], k01)
            keys[base + stride] = min(keys[base + stride], k10)
            keys[base + stride + 1] = min(keys[base + stride + 1], k11)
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


@njit(cache=True, error_model="numpy", nogil=True)
def resolve_keys(
    keys, codes, zbits, bg_rgb, act_rgb, depth, img, label
):  # pragma: no cover - compiled
    """Turn a z-buffer of ``splat_keys`` into ``depth`` (H, W) float32 (inf where empty),
    ``img`` (H, W, 3) uint8 and ``label`` (H, W) uint8. A code >= 0 is a background point
    (``bg_rgb`` row), a code c <= -2 the actor point -2 - c (``act_rgb`` row). Returns the
    number of actor pixels."""
    H = label.shape[0]
    W = label.shape[1]
    stride = W + KEY_PAD
    bits = zbits.view(np.uint32)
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
            bits[0] = np.uint32(k >> np.uint64(32))
            depth[r, c] = zbits[0]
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
def block_level(
    box_min,
    box_max,
    box_pad,
    offsets,
    b,
    R,
    eye,
    tan_h,
    tan_v,
    near_m,
    max_range_m,
    fx,
    level_voxel_m,
    lod,
):  # pragma: no cover - compiled
    """LOD level of block ``b`` for this view, or -1 when the block is culled.

    Culling: the block's bounding sphere, grown by its largest splat radius ``box_pad[b]``,
    lies wholly behind the near plane or outside one of the four side planes of the
    frustum, or the box is farther than ``max_range_m``.
    ``lod`` = (lod_factor, points_per_px, max_extra_levels, n_pixels).
    Distance rule: the coarsest level whose voxel is <= lod_factor * (distance to the box)
    / fx, i.e. at most ``lod_factor`` pixels at the box's nearest point. Density rule
    (points_per_px > 0): up to ``max_extra_levels`` coarser while the level still has at
    least points_per_px points per pixel of the box's projected area (faces weighted by
    their obliquity, at most the whole image), which thins surfaces seen at grazing angles.
    """
    c0 = 0.5 * (box_min[b, 0] + box_max[b, 0])
    c1 = 0.5 * (box_min[b, 1] + box_max[b, 1])
    c2 = 0.5 * (box_min[b, 2] + box_max[b, 2])
    e0 = box_max[b, 0] - box_min[b, 0]
    e1 = box_max[b, 1] - box_min[b, 1]
    e2 = box_max[b, 2] - box_min[b, 2]
    half_diag = 0.5 * math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    rad = half_diag + box_pad[b]
    dx = c0 - eye[0]
    dy = c1 - eye[1]
    dz = c2 - eye[2]
    z = R[0, 2] * dx + R[1, 2] * dy + R[2, 2] * dz
    if z < near_m - rad:
        return -1
    x = R[0, 0] * dx + R[1, 0] * dy + R[2, 0] * dz
    y = R[0, 1] * dx + R[1, 1] * dy + R[2, 1] * dz
    nh = 1.0 / math.sqrt(1.0 + tan_h * tan_h)
    nv = 1.0 / math.sqrt(1.0 + tan_v * tan_v)
    if (x - z * tan_h) * nh > rad or (-x - z * tan_h) * nh > rad:
        return -1
    if (y - z * tan_v) * nv > rad or (-y - z * tan_v) * nv > rad:
        return -1
    # distance from the eye to the box
    qx = max(box_min[b, 0] - eye[0], 0.0, eye[0] - box_max[b, 0])
    qy = max(box_min[b, 1] - eye[1], 0.0, eye[1] - box_max[b, 1])
    qz = max(box_min[b, 2] - eye[2], 0.0, eye[2] - box_max[b, 2])
    dmin = math.sqrt(qx * qx + qy * qy + qz * qz)
    if dmin > max_range_m:
        return -1
    allowed = lod[0] * dmin / fx
    level = 0
    n_levels = level_voxel_m.shape[0]
    while level + 1 < n_levels and level_voxel_m[level + 1] <= allowed:
        level += 1
    if lod[1] > 0.0 and z > half_diag:
        area_px = (
            (e1 * e2 * abs(dx) + e0 * e2 * abs(dy) + e0 * e1 * abs(dz)) * fx * fx / (z * z * z)
        )
        area_px = min(area_px, lod[3])
        top = min(n_levels - 1, level + int(lod[2]))
        while level < top and offsets[level + 1, b + 1] - offsets[level + 1, b] >= lod[1] * area_px:
            level += 1
    return level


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
def render_one(
    bg_xyz,
    bg_rgb,
    bg_radius,
    offsets,
    box_min,
    box_max,
    box_pad,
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
    zbits,
    cover,
    depth,
    img,
    label,
):  # pragma: no cover - compiled
    """Render one view from scratch: every visible block of the prepared background at its
    LOD level (unless ``draw_background`` is False), then the actor points ``a0:a1``
    (marking their footprint in ``cover``), into ``depth``/``img``/``label`` (H, W).
    Work arrays: ``keys`` ((H + KEY_PAD) * (W + KEY_PAD),) uint64, ``codes`` (``max_drawn``,)
    int64, ``zbits`` (1,) float32, ``cover`` like ``keys`` but uint8. Returns (points
    drawn, actor pixels visible, actor pixels covered)."""
    H = label.shape[0]
    W = label.shape[1]
    keys[:] = _NO_KEY
    cover[:] = 0
    n_drawn = np.zeros(1, np.int64)
    if draw_background:
        for b in range(box_min.shape[0]):
            lv = block_level(
                box_min,
                box_max,
                box_pad,
                offsets,
                b,
                R,
                eye,
                tan_h,
                tan_v,
                near_m,
                max_range_m,
                fx,
                level_voxel_m,
                lod,
            )
            if lv < 0:
                continue
            splat_keys(
                bg_xyz,
                bg_radius,
                offsets[lv, b],
                offsets[lv, b + 1],
                R,
                eye,
                fx,
                fy,
                cx,
                cy,
                near_m,
                max_half_px,
                W,
                H,
                0,
                1,
                keys,
                codes,
                n_drawn,
                zbits,
                None,
            )
    splat_keys(
        act_xyz,
        act_radius,
        a0,
        a1,
        R,
        eye,
        fx,
        fy,
        cx,
        cy,
        near_m,
        max_half_px,
        W,
        H,
        -2,
        -1,
        keys,
        codes,
        n_drawn,
        zbits,
        cover,
    )
    n_vis = resolve_keys(keys, codes, zbits, bg_rgb, act_rgb, depth, img, label)
    n_cov = 0
    stride = W + KEY_PAD
    for r in range(H):
        for c in range(W):
            n_cov += cover[r * stride + c]
    return n_drawn[0], n_vis, n_cov


@njit(cache=True, error_model="numpy", nogil=True)
def render_views(
    bg_xyz,
    bg_rgb,
    bg_radius,
    offsets,
    box_min,
    box_max,
    box_pad,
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
):  # pragma: no cover - compiled
    """Render V views in one call, the shared pass behind every score of the views.

    ``act_xyz`` holds the actor cloud at every predicted pose, concatenated; pose ``i``
    occupies ``act_offsets[i]:act_offsets[i + 1]`` (with ``act_rgb`` and ``act_radius``
    alike). View ``v`` looks from ``eyes[v]`` with rotation ``Rs[v]`` at the actor pose
    ``view_actor[v]``. Returns (img (V, H, W, 3) uint8, label (V, H, W) uint8, points drawn
    (V,), actor_px (V,), unoccluded_px (V,) int64): actor_px counts the pixels the actor
    wins in the z-test against the background, unoccluded_px the pixels its splats cover
    at all (what a render without background would label actor), from the same splat pass.
    """
    n_views = Rs.shape[0]
    imgs = np.zeros((n_views, height, width, 3), np.uint8)
    labels = np.zeros((n_views, height, width), np.uint8)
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
    zbits = np.zeros(1, np.float32)
    depth = np.empty((height, width), np.float32)
    for v in range(n_views):
        a = view_actor[v]
        drawn[v], actor_px[v], unoccluded_px[v] = render_one(
            bg_xyz,
            bg_rgb,
            bg_radius,
            offsets,
            box_min,
            box_max,
            box_pad,
            level_voxel_m,
            act_xyz,
            act_rgb,
            act_radius,
            act_offsets[a],
            act_offsets[a + 1],
            Rs[v],
            eyes[v],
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
            zbits,
            cover,
            depth,
            imgs[v],
            labels[v],
        )
    return imgs, labels, drawn, actor_px, unoccluded_px


# --------------------------------------------------------------------------------------
# detectability (variance ratio) of a rendered view
# --------------------------------------------------------------------------------------


@njit(cache=True, error_model="numpy", nogil=True)
def variance_ratio_image(
    img,
    label,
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
    count_a,
    count_b,
    bin_of,
    hist_a,
    hist_b,
):  # pragma: no cover - compiled
    """Variance ratio of a labelled image (numba twin of ``detectability.variance_ratio``).

    ``window_factor`` > 0 restricts the background to the window of that many actor-box
    sides around the box centre; ``d_c_actor_factor`` > 0 makes d_c that many box heights
    (else ``d_c_px``). Returns the score, -1.0 when fewer than ``min_actor_px`` actor
    pixels, -2.0 when no background pixel. Work arrays (overwritten): count_a, count_b
    (bins**3,) float64; bin_of (H*W,) int64; hist_a, hist_b (n_llr,) float64.
    """
    H = label.shape[0]
    W = label.shape[1]
    for j in range(count_a.shape[0]):
        count_a[j] = 0.0
        count_b[j] = 0.0
    n_a = 0
    n_b = 0
    su = 0.0
    sv = 0.0
    r0 = H
    r1 = -1
    c0 = W
    c1 = -1
    for r in range(H):
        for c in range(W):
            lab = label[r, c]
            p = r * W + c
            if lab == _EMPTY:
                bin_of[p] = -1
                continue
            q = (
                ((img[r, c, 0] * bins) >> 8) * bins * bins
                + ((img[r, c, 1] * bins) >> 8) * bins
                + ((img[r, c, 2] * bins) >> 8)
            )
            bin_of[p] = q
            if lab == _ACTOR:
                count_a[q] += 1.0
                n_a += 1
                su += c
                sv += r
                r0 = min(r0, r)
                r1 = max(r1, r)
                c0 = min(c0, c)
                c1 = max(c1, c)
    if n_a < min_actor_px or n_a == 0:
        return -1.0
    rc = 0.5 * (r0 + r1)
    cc = 0.5 * (c0 + c1)
    hr = 0.5 * window_factor * (r1 - r0 + 1)
    hc = 0.5 * window_factor * (c1 - c0 + 1)
    if d_c_actor_factor > 0.0:
        d_c_px = d_c_actor_factor * (r1 - r0 + 1)
    for r in range(H):
        for c in range(W):
            p = r * W + c
            q = bin_of[p]
            if q < 0 or label[r, c] == _ACTOR:
                continue
            if window_factor > 0.0 and (abs(r - rc) > hr or abs(c - cc) > hc):
                bin_of[p] = -1
                continue
            count_b[q] += 1.0
            n_b += 1
    if n_b == 0:
        return -2.0
    ua = su / n_a
    va = sv / n_a
    hmax = math.log(1.0 / eps)
    for j in range(n_llr):
        hist_a[j] = 0.0
        hist_b[j] = 0.0
    # I_l and its histogram bin once per occupied colour bin (stored over count_a)
    for q in range(count_a.shape[0]):
        if count_a[q] > 0.0 or count_b[q] > 0.0:
            pa = max(count_a[q] / n_a, eps)
            pb = max(count_b[q] / n_b, eps)
            h = math.log(pa / pb)
            k = int(math.floor((h + hmax) / (2.0 * hmax) * n_llr))
            count_a[q] = min(max(k, 0), n_llr - 1)
    wsum = 0.0
    for r in range(H):
        for c in range(W):
            p = r * W + c
            q = bin_of[p]
            if q < 0:
                continue
            k = int(count_a[q])
            if label[r, c] == _ACTOR:
                hist_a[k] += 1.0
            else:
                w = 1.0
                if weighted:
                    du = c - ua
                    dv = r - va
                    d = math.sqrt(du * du + dv * dv)
                    if d <= d_c_px:
                        w = w_max * (1.0 - d / d_c_px) + d / d_c_px
                hist_b[k] += w
                wsum += w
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
    return vm_ / (va_ + vb_ + var_floor)


@njit(cache=True, error_model="numpy", nogil=True)
def score_views(
    bg_xyz,
    bg_rgb,
    bg_radius,
    offsets,
    box_min,
    box_max,
    box_pad,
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
    """Render (``render_views``) and score V views in one call (the score's window and d_c
    as in ``variance_ratio_image``).

    ``act_xyz`` holds the actor cloud at every predicted pose, concatenated; pose ``i``
    occupies ``act_offsets[i]:act_offsets[i + 1]`` (with radii ``act_radius`` repeated).
    View ``v`` looks from ``eyes[v]`` with rotation ``Rs[v]`` at the actor pose
    ``view_actor[v]``. Returns (scores (V,) float64, points drawn (V,), actor_px (V,),
    unoccluded_px (V,) int64): actor_px counts the pixels the actor wins in the z-test
    against the background, unoccluded_px the pixels its splats cover at all (what a render
    without background would label actor), from the same splat pass. A view with fewer
    than ``min_actor_px`` actor pixels, or no background pixel, scores 0.
    """
    imgs, labels, drawn, actor_px, unoccluded_px = render_views(
        bg_xyz,
        bg_rgb,
        bg_radius,
        offsets,
        box_min,
        box_max,
        box_pad,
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
    )
    n_views = Rs.shape[0]
    scores = np.zeros(n_views, np.float64)
    count_a = np.empty(bins * bins * bins, np.float64)
    count_b = np.empty(bins * bins * bins, np.float64)
    bin_of = np.empty(height * width, np.int64)
    hist_a = np.empty(n_llr, np.float64)
    hist_b = np.empty(n_llr, np.float64)
    for v in range(n_views):
        s = variance_ratio_image(
            imgs[v],
            labels[v],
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
            count_a,
            count_b,
            bin_of,
            hist_a,
            hist_b,
        )
        scores[v] = s if s >= 0.0 else 0.0
    return scores, drawn, actor_px, unoccluded_px
