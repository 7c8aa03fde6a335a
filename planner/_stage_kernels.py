"""Compiled (numba) kernels for the small per-replan problems.

Private module. A replan's DAG has a few dozen nodes, its spline four segments, its yaw
profile a few dozen samples and its fit 10-30 observations: problems that numpy handles
with a dozen tiny-array calls each (microseconds of overhead apiece, several times that
after the render has evicted the caches: most of a stage's time), and that one loop does
in a fraction of it. Fewer calls matter as much as faster ones, so each stage makes one or
two.

Each kernel does the arithmetic of the numpy code it replaced. Where that code was
element-wise or summed in a fixed order (the DAG search, the window geometry, the range
costs, the check's interval bounds) the operations are the same in the same order and the
results bit-identical, tie-breaks included. Where numpy left the order to BLAS or
``einsum`` (which may fuse a multiply-add) the kernels sum in plain order and agree to
rounding: the closed form's products, polynomial sums, the fit's means, the consistency
costs; the graph's reach, steps and blocked counts compare such squared distances with
bounds, and give the same masks and counts (an ulp moves no comparison unless a distance
sits within an ulp of its bound). The tests compare every kernel with the numpy code it
replaced on random inputs.

``edge_masks`` compiles the clearance kernels of ``_clearance_kernels`` into itself, and
numba's cache sees edits to this file only: after editing ``_clearance_kernels.py``, clear
the numba cache (or touch this file), else ``edge_masks`` keeps the old code. The test
comparing it with the checked queries (``tests/planner/test_rhp_graph.py``) fails when the
two disagree.

The callers validate their inputs (or let a kernel report what it found wrong through a
status code, then explain in Python) and pass fresh float64 C arrays and Python scalars, so
each kernel has one signature. Every kernel is ``nogil`` and cached; the service's warm-up
reaches each one through a real replan.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._clearance_kernels import pairs_kernel, points_clear_kernel, segments_kernel

# status codes of ``layered_shortest_path``
DAG_OK = 0
DAG_EMPTY_LAYER = 1  # a layer without nodes
DAG_UNREACHABLE = 2  # a layer with no node reachable from the previous one
DAG_BAD_VALUES = 3  # NaN or inf in the root, the points or the costs, or a negative cost


# ---------------------------------------------------------------------------------------------
# the layered DAG (``planner.dag``) and the planner's graph (``planner.rhp``): layers stacked
# as in ``layered_shortest_path`` (rows ``offsets[i]:offsets[i + 1]`` of ``pts``), the root the
# single node before layer 0, edge masks raveled and stacked (layer i's (n_{i-1}, n_i) block
# at ``mask_offsets[i]``)


@njit(cache=True, nogil=True)
def layered_shortest_path(
    root, pts, costs, offsets, masks, mask_offsets, use_masks, r2, weight
):  # pragma: no cover - compiled
    """The layered-DAG dynamic programme of ``planner.dag.shortest_path``.

    ``pts`` (M, 3) and ``costs`` (M,) are the layers stacked, layer i being rows
    ``offsets[i]:offsets[i + 1]``; ``masks`` the edge masks raveled and stacked (layer i's
    (n_{i-1}, n_i) block at ``mask_offsets[i]``), read only if ``use_masks``.

    Returns (status, failing layer (0-based), indices (L,), cost, reachable counts (L,)); the
    values are checked first (``DAG_BAD_VALUES``: the caller names the offender).
    Edge lengths are ``sqrt(dx^2 + dy^2 + dz^2)`` summed in that order and added to the
    predecessor's cost, as the numpy version did; ties go to the lowest predecessor index
    and the lowest end node.
    """
    n_layers = offsets.shape[0] - 1
    m_total = pts.shape[0]
    cost = np.full(m_total, np.inf)
    back = np.zeros(m_total, np.int64)
    reach = np.zeros(n_layers, np.int64)
    idx = np.zeros(n_layers, np.int64)
    for a in range(3):
        if not math.isfinite(root[a]):
            return DAG_BAD_VALUES, -1, idx, np.inf, reach
    for m in range(m_total):
        if not (
            math.isfinite(pts[m, 0] + pts[m, 1] + pts[m, 2])
            and math.isfinite(costs[m])
            and costs[m] >= 0.0
        ):
            return DAG_BAD_VALUES, -1, idx, np.inf, reach
    for i in range(n_layers):
        lo = offsets[i]
        hi = offsets[i + 1]
        if hi == lo:
            return DAG_EMPTY_LAYER, i, idx, np.inf, reach
        if i == 0:
            p_lo = 0
            p_hi = 1
        else:
            p_lo = offsets[i - 1]
            p_hi = lo
        n_prev = p_hi - p_lo
        n_here = hi - lo
        any_finite = False
        count = 0
        for k in range(n_here):
            px = pts[lo + k, 0]
            py = pts[lo + k, 1]
            pz = pts[lo + k, 2]
            best = np.inf
            best_j = -1
            for j in range(n_prev):
                if i == 0:
                    qc = 0.0
                    qx = root[0]
                    qy = root[1]
                    qz = root[2]
                else:
                    qc = cost[p_lo + j]
                    if not qc < np.inf:  # unreachable predecessor: pruned
                        continue
                    qx = pts[p_lo + j, 0]
                    qy = pts[p_lo + j, 1]
                    qz = pts[p_lo + j, 2]
                if best_j < 0:
                    best_j = j  # argmin over the alive predecessors of an all-inf column
                dx = qx - px
                d2 = dx * dx
                dy = qy - py
                d2 += dy * dy
                dz = qz - pz
                d2 += dz * dz
                if d2 > r2:
                    continue
                if use_masks and not masks[mask_offsets[i] + j * n_here + k]:
                    continue
                t = math.sqrt(d2) + qc
                if t < best:
                    best = t
                    best_j = j
            if best < np.inf:
                any_finite = True
                count += 1
            cost[lo + k] = best + weight * costs[lo + k]
            back[lo + k] = best_j
        if not any_finite:
            return DAG_UNREACHABLE, i, idx, np.inf, reach
        reach[i] = count
    last = n_layers - 1
    lo = offsets[last]
    k_best = 0
    c_best = cost[lo]
    for k in range(1, offsets[last + 1] - lo):
        if cost[lo + k] < c_best:
            c_best = cost[lo + k]
            k_best = k
    idx[last] = k_best
    k = k_best
    for i in range(last, 0, -1):
        k = back[offsets[i] + k]
        idx[i - 1] = k
    return DAG_OK, -1, idx, c_best, reach


@njit(cache=True, nogil=True, inline="always")
def _sq_dist(ax, ay, az, bx, by, bz):  # pragma: no cover - compiled
    """(a - b) . (a - b) summed x, y, z in that order."""
    dx = ax - bx
    dy = ay - by
    dz = az - bz
    return dx * dx + dy * dy + dz * dz


@njit(cache=True, nogil=True, inline="always")
def mask_offsets(offsets):  # pragma: no cover - compiled
    """(L + 1,) start of each layer's (n_{i-1}, n_i) block in the stacked masks (n_{-1} = 1)."""
    n_layers = offsets.shape[0] - 1
    out = np.zeros(n_layers + 1, np.int64)
    n_prev = 1
    for i in range(n_layers):
        n_here = offsets[i + 1] - offsets[i]
        out[i + 1] = out[i] + n_prev * n_here
        n_prev = n_here
    return out


@njit(cache=True, nogil=True)
def candidate_steps(root, pts, offsets, node_ok, r2):  # pragma: no cover - compiled
    """Every step the clearance must decide: from the root (always allowed to start) or a
    clear node of layer i-1 to a clear node of layer i, no longer than sqrt(r2).

    Returns (mask offsets (L + 1,), flat mask index (K,), source row in ``pts`` (K,), -1
    for the root, target row (K,), number of root steps (they come first))."""
    n_layers = offsets.shape[0] - 1
    m_off = mask_offsets(offsets)
    n_max = m_off[n_layers]
    flat = np.empty(n_max, np.int64)
    src = np.empty(n_max, np.int64)
    dst = np.empty(n_max, np.int64)
    n = 0
    n_root = 0
    for i in range(n_layers):
        lo = offsets[i]
        n_here = offsets[i + 1] - lo
        p_lo = 0 if i == 0 else offsets[i - 1]
        n_prev = 1 if i == 0 else lo - p_lo
        for j in range(n_prev):
            if i == 0:
                qx, qy, qz = root[0], root[1], root[2]
            else:
                if not node_ok[p_lo + j]:
                    continue
                qx, qy, qz = pts[p_lo + j, 0], pts[p_lo + j, 1], pts[p_lo + j, 2]
            for k in range(n_here):
                if not node_ok[lo + k]:
                    continue
                if _sq_dist(qx, qy, qz, pts[lo + k, 0], pts[lo + k, 1], pts[lo + k, 2]) <= r2:
                    flat[n] = m_off[i] + j * n_here + k
                    src[n] = -1 if i == 0 else p_lo + j
                    dst[n] = lo + k
                    n += 1
        if i == 0:
            n_root = n
    return m_off, flat[:n].copy(), src[:n].copy(), dst[:n].copy(), n_root


@njit(cache=True, nogil=True)
def edge_masks(
    root,
    pts,
    offsets,
    r2,
    c,
    max_coord,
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
    """The planner's clearance graph in one call (``rhp._edge_masks``): which candidates keep
    clearance ``c`` of the field (``points_clear_kernel``), which steps no longer than
    sqrt(r2) between clear nodes do (``candidate_steps``; the root's by ``segments_kernel``
    with ``skip_blocked_start``, the others by ``pairs_kernel``), the same kernels on the
    same arrays as ``clearance.points_clear`` / ``segments_clear`` / ``pairs_clear``.

    Returns (ok, stacked edge masks (``mask_offsets``) bool, node mask (M,) bool, mask
    offsets (L + 1,)); ok False (nothing computed) when the root or a point is not finite
    or lies beyond ``max_coord`` metres, which the checked functions refuse."""
    fine = True
    for ax in range(3):
        fine = fine and abs(root[ax]) <= max_coord  # NaN fails the comparison
    for i in range(pts.shape[0]):
        for ax in range(3):
            fine = fine and abs(pts[i, ax]) <= max_coord
    m_off = mask_offsets(offsets)
    clear = np.zeros(m_off[offsets.shape[0] - 1], np.bool_)
    if not fine:
        return False, clear, np.zeros(pts.shape[0], np.bool_), m_off
    node_ok = points_clear_kernel(
        pts, c, origin, s, shape, edt, points, col_start, col_zlo, col_zhi, run_start, runs,
        block_z, ob_lo, ob_hi,
    )  # fmt: skip
    _, flat, src, dst, n_root = candidate_steps(root, pts, offsets, node_ok, r2)
    if n_root > 0:
        a = np.empty((1, 3))
        a[0] = root
        b = np.empty((n_root, 3))
        for q in range(n_root):
            b[q] = pts[dst[q]]
        seg = segments_kernel(
            a, b, c, True, origin, s, shape, edt, points, col_start, col_zlo, col_zhi,
            run_start, runs, block_z, ob_lo, ob_hi,
        )  # fmt: skip
        for q in range(n_root):
            clear[flat[q]] = seg[0, q]
    n_rest = flat.shape[0] - n_root
    if n_rest > 0:
        a = np.empty((n_rest, 3))
        b = np.empty((n_rest, 3))
        for q in range(n_rest):
            a[q] = pts[src[n_root + q]]
            b[q] = pts[dst[n_root + q]]
        ok = pairs_kernel(
            a, b, c, origin, s, shape, edt, points, col_start, col_zlo, col_zhi, run_start,
            runs, block_z, ob_lo, ob_hi,
        )  # fmt: skip
        for q in range(n_rest):
            clear[flat[n_root + q]] = ok[q]
    return True, clear, node_ok, m_off


@njit(cache=True, nogil=True)
def reachable(root, pts, offsets, masks, use_masks, r2):  # pragma: no cover - compiled
    """(M,) bool: the node is reachable from the root through the layers with steps of at most
    sqrt(r2) over edges the masks allow (all, unless ``use_masks``)."""
    n_layers = offsets.shape[0] - 1
    m_off = mask_offsets(offsets)
    out = np.zeros(pts.shape[0], np.bool_)
    for i in range(n_layers):
        lo = offsets[i]
        n_here = offsets[i + 1] - lo
        p_lo = 0 if i == 0 else offsets[i - 1]
        n_prev = 1 if i == 0 else lo - p_lo
        for k in range(n_here):
            px, py, pz = pts[lo + k, 0], pts[lo + k, 1], pts[lo + k, 2]
            for j in range(n_prev):
                if i == 0:
                    qx, qy, qz = root[0], root[1], root[2]
                else:
                    if not out[p_lo + j]:
                        continue
                    qx, qy, qz = pts[p_lo + j, 0], pts[p_lo + j, 1], pts[p_lo + j, 2]
                if use_masks and not masks[m_off[i] + j * n_here + k]:
                    continue
                if _sq_dist(qx, qy, qz, px, py, pz) <= r2:
                    out[lo + k] = True
                    break
    return out


@njit(cache=True, nogil=True)
def count_blocked(root, pts, offsets, node_ok, masks, r2):  # pragma: no cover - compiled
    """Steps of at most sqrt(r2) between clear nodes (the root counts as clear) whose mask
    entry is False."""
    n_layers = offsets.shape[0] - 1
    m_off = mask_offsets(offsets)
    n = 0
    for i in range(n_layers):
        lo = offsets[i]
        n_here = offsets[i + 1] - lo
        p_lo = 0 if i == 0 else offsets[i - 1]
        n_prev = 1 if i == 0 else lo - p_lo
        for j in range(n_prev):
            if i == 0:
                qx, qy, qz = root[0], root[1], root[2]
            else:
                if not node_ok[p_lo + j]:
                    continue
                qx, qy, qz = pts[p_lo + j, 0], pts[p_lo + j, 1], pts[p_lo + j, 2]
            for k in range(n_here):
                if (
                    node_ok[lo + k]
                    and not masks[m_off[i] + j * n_here + k]
                    and _sq_dist(qx, qy, qz, pts[lo + k, 0], pts[lo + k, 1], pts[lo + k, 2]) <= r2
                ):
                    n += 1
    return n


# ---------------------------------------------------------------------------------------------
# piecewise polynomials (``planner.trajectory.PolyTrajectory``: knots (N+1,), coefficients
# (N, K, 3) in local time) and the certified check (``planner.safety``)


@njit(cache=True, nogil=True, inline="always")
def _segment(knots, t):  # pragma: no cover - compiled
    """Index of the segment holding ``t`` (clamped to the first and last)."""
    n_seg = knots.shape[0] - 1
    i = 0
    while i < n_seg - 1 and knots[i + 1] <= t:
        i += 1
    return i


@njit(cache=True, nogil=True, inline="always")
def _poly_point(coeffs, i, tau, out, row):  # pragma: no cover - compiled
    """out[row] = sum_k coeffs[i, k] tau^k (k ascending)."""
    n_k = coeffs.shape[1]
    for a in range(3):
        out[row, a] = 0.0
    for k in range(n_k):
        w = math.pow(tau, k)
        for a in range(3):
            out[row, a] += w * coeffs[i, k, a]


@njit(cache=True, nogil=True)
def poly_positions(knots, coeffs, t):  # pragma: no cover - compiled
    """(M, 3) positions at times ``t`` (M,) as ``PolyTrajectory.position``: the start point
    before the first knot, the end point after the last."""
    out = np.empty((t.shape[0], 3))
    t_end = knots[knots.shape[0] - 1]
    last = knots.shape[0] - 2
    for m in range(t.shape[0]):
        tm = t[m]
        if tm > t_end:
            _poly_point(coeffs, last, t_end - knots[last], out, m)
            continue
        tq = max(tm, knots[0])
        i = _segment(knots, tq)
        _poly_point(coeffs, i, tq - knots[i], out, m)
    return out


@njit(cache=True, nogil=True)
def poly_state(knots, coeffs, t):  # pragma: no cover - compiled
    """(3, 3) position, velocity and acceleration at one time ``t`` as
    ``PolyTrajectory.state``: the start state before the first knot, the end point (at
    rest) after the last."""
    out = np.zeros((3, 3))
    last = knots.shape[0] - 2
    t_end = knots[last + 1]
    if t > t_end:  # hover at the end point
        _poly_point(coeffs, last, t_end - knots[last], out, 0)
        return out
    tq = max(t, knots[0])
    i = _segment(knots, tq)
    tau = tq - knots[i]
    for k in range(coeffs.shape[1]):
        w0 = math.pow(tau, k)
        w1 = k * math.pow(tau, k - 1) if k >= 1 else 0.0
        w2 = k * (k - 1) * math.pow(tau, k - 2) if k >= 2 else 0.0
        for a in range(3):
            c = coeffs[i, k, a]
            out[0, a] += w0 * c
            out[1, a] += w1 * c
            out[2, a] += w2 * c
    return out


@njit(cache=True, nogil=True, inline="always")
def _comb(k, j):  # pragma: no cover - compiled
    """C(k, j) as a float (exact for the small k of a spline)."""
    out = 1.0
    for m in range(j):
        out = out * (k - m) / (m + 1)
    return out


@njit(cache=True, nogil=True)
def _speed_bound(coeffs, i, tau0, length, bern):  # pragma: no cover - compiled
    """``planner.safety.speed_bound``: |x'| on local times [tau0, tau0 + length] of segment
    i is at most n / length times the longest step between the Bernstein control points of
    the curve there (``bern`` (K, K): power coefficients on [0, 1] -> control points)."""
    n_k = coeffs.shape[1]
    n = n_k - 1
    if not length > 0 or n == 0:
        return 0.0
    rep = np.zeros((n_k, 3))  # coefficients in u in [0, 1] of the curve at tau0 + length u
    for k in range(n_k):
        for j in range(k + 1):
            w = _comb(k, j) * math.pow(tau0, k - j) * math.pow(length, j)
            for a in range(3):
                rep[j, a] += w * coeffs[i, k, a]
    best = 0.0
    prev = np.zeros(3)
    for j in range(n_k):
        s = 0.0
        for a in range(3):
            p = 0.0
            for k in range(n_k):
                p += bern[j, k] * rep[k, a]
            if j:
                s += (p - prev[a]) ** 2
            prev[a] = p
        if j and s > best:
            best = s
    return n / length * math.sqrt(best)


@njit(cache=True, nogil=True)
def sample_curve(knots, coeffs, bern, t0, t1, spacing, max_samples):  # pragma: no cover - compiled
    """``planner.safety``'s check samples over [t0, t1]: times (S,), the speed bound of each
    interval (S-1,) and the positions (S, 3). Each knot segment clipped to the window gets
    ceil(bound x length / spacing) equal steps (at least one; scaled down to fit
    ``max_samples``); before the curve's start and after its end it is a held point (speed
    0), sampled once at t0 / t1."""
    n_seg = knots.shape[0] - 1
    t_start = knots[0]
    t_end = knots[n_seg]
    a_w = max(t0, t_start)
    b_w = min(t1, t_end)
    if not b_w > a_w:  # the window lies outside the curve's range: a constant point there
        ts = np.array([t0, t1])
        return ts, np.zeros(1), poly_positions(knots, coeffs, ts)
    lo = np.empty(n_seg)
    hi = np.empty(n_seg)
    vb = np.empty(n_seg)
    counts = np.empty(n_seg, np.int64)
    n_p = 0
    total = 0
    for i in range(n_seg):
        a = max(a_w, knots[i])
        b = min(b_w, knots[i + 1])
        if b > a:
            tau0 = a - knots[i]
            v = _speed_bound(coeffs, i, tau0, (b - knots[i]) - tau0, bern)
            lo[n_p] = a
            hi[n_p] = b
            vb[n_p] = v
            # (1 - 1e-9): a bound that is a multiple of the spacing up to rounding needs no
            # extra step
            c = max(1, int(math.ceil(v * (b - a) / spacing * (1 - 1e-9))))
            counts[n_p] = c
            total += c
            n_p += 1
    budget = max_samples - 1 - (1 if a_w > t0 else 0) - (1 if t1 > b_w else 0)
    if total > budget:  # longer steps: a coarser but still certified bound
        scaled = 0
        for p in range(n_p):
            counts[p] = max(1, int(math.floor(counts[p] * (budget - n_p) / total)))
            scaled += counts[p]
        total = scaled
    n_s = total + 1 + (1 if a_w > t0 else 0) + (1 if t1 > b_w else 0)
    ts = np.empty(n_s)
    vs = np.empty(n_s - 1)
    s = 0
    if a_w > t0:  # before t_start the curve holds its start point: zero speed
        ts[0] = t0
        vs[0] = 0.0
        s = 1
    for p in range(n_p):
        m = counts[p]
        step = (hi[p] - lo[p]) / m
        for q in range(m):
            ts[s] = q * step + lo[p]  # numpy.linspace's points
            vs[s] = vb[p]
            s += 1
    ts[s] = b_w
    if t1 > b_w:
        vs[s] = 0.0
        ts[s + 1] = t1
    return ts, vs, poly_positions(knots, coeffs, ts)


@njit(cache=True, nogil=True)
def knot_jumps(knots, coeffs, t):  # pragma: no cover - compiled
    """``planner.safety._knot_jumps``: (S-1,) the position jump at the end of each sample
    interval that ends on an interior knot (0 elsewhere; 0 for a continuous spline)."""
    out = np.zeros(t.shape[0] - 1)
    end = np.empty((1, 3))
    for i in range(1, knots.shape[0] - 1):
        # the first sample at or after the knot (searchsorted, side left)
        j = 0
        while j < t.shape[0] and t[j] < knots[i]:
            j += 1
        j -= 1
        if 0 <= j < out.shape[0] and t[j + 1] == knots[i]:
            _poly_point(coeffs, i - 1, knots[i] - knots[i - 1], end, 0)
            s = 0.0
            for a in range(3):
                s += (end[0, a] - coeffs[i, 0, a]) ** 2
            out[j] = math.sqrt(s)
    return out


@njit(cache=True, nogil=True)
def interval_bounds(
    knots, coeffs, t, v, d_raw, cap, clearance, escape, eps
):  # pragma: no cover - compiled
    """One level of ``planner.safety``'s certified check on samples ``t`` (S,) with speed
    bounds ``v`` (S-1,) and distances ``d_raw`` (S,) (inf beyond the query radius).

    Returns d (S,) (capped at ``cap``), the certified interval bounds lb (S-1,), the
    thresholds of samples (S,) and intervals (S-1,), the violating intervals (S-1,) bool,
    those to halve (both samples fine, the bound not) (S-1,) bool, the lowest bound (d[0]
    when there is no interval) and (first sample with d >= clearance, violating intervals,
    the first of them, intervals to halve, the sample of the smallest ``d_raw``), -1 for
    none. Element by element the same arithmetic as the numpy code
    it replaced (the bound 0.5 (d_j + d_end - V h), d_end the interval's own end point's
    distance: d_{j+1} less any position jump at a knot)."""
    s_n = t.shape[0]
    jumps = knot_jumps(knots, coeffs, t)
    d = np.empty(s_n)
    for j in range(s_n):
        d[j] = min(d_raw[j], cap)
    lb = np.empty(s_n - 1)
    for j in range(s_n - 1):
        d_end = d[j + 1] - jumps[j]
        lb[j] = min(min(d[j], d_end), 0.5 * (d[j] + d_end - v[j] * (t[j + 1] - t[j])))
    first_clear = -1
    for j in range(s_n):
        if d[j] >= clearance:
            first_clear = j
            break
    thr_s = np.full(s_n, clearance)
    thr_i = np.full(s_n - 1, clearance)
    if d[0] < clearance:  # start inside the margin: do not get closer until clear
        stop = first_clear if first_clear >= 0 else s_n
        for j in range(min(stop, s_n)):
            thr_s[j] = d[0] - escape
        for j in range(min(stop, s_n - 1)):
            thr_i[j] = d[0] - escape
    bad = np.empty(s_n - 1, np.bool_)
    split = np.empty(s_n - 1, np.bool_)
    n_bad = 0
    first_bad = -1
    n_split = 0
    for j in range(s_n - 1):
        bad[j] = (lb[j] < thr_i[j] - eps) or (d[j + 1] < thr_s[j + 1] - eps)
        split[j] = bad[j] and d[j] >= thr_s[j] and d[j + 1] >= thr_s[j + 1]
        if bad[j]:
            n_bad += 1
            if first_bad < 0:
                first_bad = j
        if split[j]:
            n_split += 1
    lb_min = d[0] if s_n == 1 else lb.min()
    k_min = int(np.argmin(d_raw))
    stats = (first_clear, n_bad, first_bad, n_split, k_min)
    return d, lb, thr_s, thr_i, bad, split, lb_min, stats


# ---------------------------------------------------------------------------------------------
# prediction (``planner.prediction``) and the replan's window (``planner.rhp``)


@njit(cache=True, nogil=True, inline="always")
def _line(t, p, keep, t_ref, a_out, b_out):  # pragma: no cover - compiled
    """Least squares p ~ a + b (t - t_ref) per axis over the rows with ``keep``."""
    n = 0
    s_dt = 0.0
    s_p = np.zeros(3)
    for i in range(t.shape[0]):
        if keep[i]:
            n += 1
            s_dt += t[i] - t_ref
            for a in range(3):
                s_p[a] += p[i, a]
    dm = s_dt / n
    s_ee = 0.0
    s_ep = np.zeros(3)
    for i in range(t.shape[0]):
        if keep[i]:
            e = (t[i] - t_ref) - dm
            s_ee += e * e
            for a in range(3):
                s_ep[a] += e * (p[i, a] - s_p[a] / n)
    for a in range(3):
        b_out[a] = s_ep[a] / s_ee
        a_out[a] = s_p[a] / n - b_out[a] * dm


@njit(cache=True, nogil=True)
def fit_line(t, p, t_ref, outlier_min, mad_factor):  # pragma: no cover - compiled
    """``planner.prediction``'s robust line through stamps ``t`` (n,) >= 2 distinct and
    positions ``p`` (n, 3): least squares, then (n >= 3) the residuals above
    max(outlier_min, mad_factor x median residual) dropped (the two best always kept) and
    the line refitted once. Returns (p_ref (3,) at t_ref, v (3,), outliers dropped)."""
    n = t.shape[0]
    keep = np.ones(n, np.bool_)
    a_fit = np.empty(3)
    b_fit = np.empty(3)
    _line(t, p, keep, t_ref, a_fit, b_fit)
    if n < 3:
        return a_fit, b_fit, 0
    res = np.empty(n)
    for i in range(n):
        dt = t[i] - t_ref
        s = 0.0
        for a in range(3):
            d = p[i, a] - (a_fit[a] + dt * b_fit[a])
            s += d * d
        res[i] = math.sqrt(s)
    srt = np.sort(res)
    median = 0.5 * (srt[(n - 1) // 2] + srt[n // 2])
    thr = max(outlier_min, mad_factor * median)
    n_keep = 0
    for i in range(n):
        keep[i] = res[i] <= thr
        n_keep += 1 if keep[i] else 0
    if n_keep < 2:  # keep the two best-fitting observations (ties: the earlier)
        order = np.argsort(res, kind="mergesort")
        keep[:] = False
        keep[order[0]] = True
        keep[order[1]] = True
        n_keep = 2
    if n_keep < n:
        _line(t, p, keep, t_ref, a_fit, b_fit)
    return a_fit, b_fit, n - n_keep


@njit(cache=True, nogil=True)
def fit_motion(
    t, p, t_ref, outlier_min, mad_factor, fit_vertical, max_speed, stale
):  # pragma: no cover - compiled
    """``planner.prediction``'s constant-velocity model from stamps ``t`` (n,) (distinct,
    sorted) and positions ``p`` (n, 3): ``fit_line`` (n >= 2; one observation: that
    position, zero velocity), the vertical velocity zeroed unless ``fit_vertical``, the
    speed clipped to ``max_speed``, the velocity zeroed when ``stale``. Returns (p_ref (3,),
    v (3,), outliers dropped)."""
    n = t.shape[0]
    if n >= 2:
        p_ref, v, n_out = fit_line(t, p, t_ref, outlier_min, mad_factor)
    else:
        p_ref = p[n - 1].copy()
        v = np.zeros(3)
        n_out = 0
    if not fit_vertical:
        v[2] = 0.0
    speed = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if speed > max_speed:
        k = max_speed / speed
        for a in range(3):
            v[a] = v[a] * k
    if stale:
        v[:] = 0.0
    return p_ref, v, n_out


@njit(cache=True, nogil=True)
def window_geometry(
    p_ref, v, t_ref, now, n_steps, horizon, target_height, ring
):  # pragma: no cover - compiled
    """A replan's knots and predicted geometry from a constant-velocity fit: the knot times
    t_i = now + i H / N (N+1,), the predicted body origins at t_1..t_N (N, 3), the actor
    centres above them (N, 3), the view spheres centre + ``ring`` (N, M, 3), and the lowest
    sphere centre's z. The same arithmetic as ``np.arange``, ``MotionFit.position_at`` and
    ``view_spheres_at``'s broadcast sum."""
    step = horizon / n_steps
    times = np.empty(n_steps + 1)
    for i in range(n_steps + 1):
        times[i] = now + i * step
    feet = np.empty((n_steps, 3))
    centres = np.empty((n_steps, 3))
    m = ring.shape[0]
    layers = np.empty((n_steps, m, 3))
    z_min = np.inf
    for i in range(n_steps):
        dt = times[i + 1] - t_ref
        for a in range(3):
            feet[i, a] = p_ref[a] + dt * v[a]
            centres[i, a] = feet[i, a]
        centres[i, 2] = feet[i, 2] + target_height
        z_min = min(z_min, centres[i, 2])
        for k in range(m):
            for a in range(3):
                layers[i, k, a] = centres[i, a] + ring[k, a]
    return times, feet, centres, layers, z_min


@njit(cache=True, nogil=True)
def replan_start(
    t,
    p,
    t_ref,
    outlier_min,
    mad_factor,
    fit_vertical,
    max_speed,
    stale,
    min_speed,
    qw,
    qx,
    qy,
    qz,
    now,
    n_steps,
    horizon,
    target_height,
    ring,
    knots,
    coeffs,
    yaw_times,
    yaw_rad,
    t_plan,
    px,
    py,
    pz,
):  # pragma: no cover - compiled
    """A replan's start in one call (``rhp._predict``): ``fit_motion``, the predicted
    orientation (``yaw_to_quat`` of the horizontal velocity's bearing at or above
    ``min_speed``, else the newest observation's (qw, qx, qy, qz)), ``window_geometry`` on the fit, ``plan_start`` at
    ``t_plan`` from (px, py, pz) when ``knots`` has a segment (else a zero state at an infinite distance), and
    the (2, N, M) NaN buffer of the steps' scores and visible fractions. Returns (p_ref, v,
    q, outliers dropped, times, feet, centres, spheres, z_min, pva, distance, yaw,
    unscored)."""
    p_ref, v, n_out = fit_motion(
        t, p, t_ref, outlier_min, mad_factor, fit_vertical, max_speed, stale
    )
    hspeed = math.hypot(v[0], v[1])
    if hspeed >= min_speed and hspeed > 0.0:
        half = 0.5 * math.atan2(v[1], v[0])
        q = np.array([math.cos(half), 0.0, 0.0, math.sin(half)])
    else:
        q = np.array([qw, qx, qy, qz])
    times, feet, centres, spheres, z_min = window_geometry(
        p_ref, v, t_ref, now, n_steps, horizon, target_height, ring
    )
    if knots.shape[0] >= 2:
        pva, dist, yaw = plan_start(knots, coeffs, yaw_times, yaw_rad, t_plan, px, py, pz)
    else:
        pva, dist, yaw = np.zeros((3, 3)), np.inf, 0.0
    unscored = np.full((2, n_steps, ring.shape[0]), np.nan)
    return p_ref, v, q, n_out, times, feet, centres, spheres, z_min, pva, dist, yaw, unscored


@njit(cache=True, nogil=True)
def plan_start(knots, coeffs, yaw_times, yaw_rad, t, px, py, pz):  # pragma: no cover - compiled
    """Where a plan stands at ``t`` (a replan's start, ``rhp._initial_state``): its
    position, velocity and acceleration (3, 3) as ``poly_state``, their distance from
    (px, py, pz), and the yaw profile's yaw at ``t`` as ``YawTrajectory.yaw`` (np.interp)."""
    pva = poly_state(knots, coeffs, t)
    dx = pva[0, 0] - px
    dy = pva[0, 1] - py
    dz = pva[0, 2] - pz
    n = yaw_rad.shape[0]
    yaw = yaw_rad[0] if n == 1 else _interp(t, yaw_times, yaw_rad.reshape((n, 1)), 0)
    return pva, math.sqrt(dx * dx + dy * dy + dz * dz), yaw


# ---------------------------------------------------------------------------------------------
# yaw (``planner.yaw``)


@njit(cache=True, nogil=True)
def yaw_track(t, cam, tgt, yaw0, rate_max, min_range):  # pragma: no cover - compiled
    """``planner.yaw.yaw_profile``'s rate-limited pointing: (yaw (M,), bearing (M,)) from the
    camera positions ``cam`` (M, 3) at the target positions ``tgt`` (M, 3), starting at
    ``yaw0``: each sample turns the shortest way towards the bearing, by at most
    ``rate_max`` times the time step; below ``min_range`` horizontally the last bearing is
    held."""
    m = t.shape[0]
    yaw = np.empty(m)
    bearing = np.empty(m)
    two_pi = 2.0 * math.pi
    prev = yaw0
    held = prev  # last defined bearing (unwrapped), for the undefined-range case
    for k in range(m):
        dx = tgt[k, 0] - cam[k, 0]
        dy = tgt[k, 1] - cam[k, 1]
        if math.hypot(dx, dy) >= min_range:
            want = prev + ((math.atan2(dy, dx) - prev + math.pi) % two_pi - math.pi)
        else:
            want = held
        held = want
        bearing[k] = want
        if k:
            step = rate_max * (t[k] - t[k - 1])
            prev += min(max(want - prev, -step), step)
        yaw[k] = prev
    return yaw, bearing


@njit(cache=True, nogil=True)
def yaw_on_plan(
    knots, coeffs, n_samples, p_ref, v, t_ref, target_height, yaw0, rate_max, min_range
):  # pragma: no cover - compiled
    """The planner's yaw profile in one call: ``n_samples`` times from the first knot to the
    last (as ``np.linspace``), the spline's positions there, the predicted actor centres
    (p_ref + (t - t_ref) v, raised by ``target_height``) and ``yaw_track`` between them.
    Returns (times (S,), yaw (S,), bearing (S,))."""
    t0 = knots[0]
    t1 = knots[knots.shape[0] - 1]
    ts = np.empty(n_samples)
    step = (t1 - t0) / (n_samples - 1)
    for i in range(n_samples):
        ts[i] = i * step + t0
    ts[n_samples - 1] = t1
    cam = poly_positions(knots, coeffs, ts)
    tgt = np.empty((n_samples, 3))
    for i in range(n_samples):
        dt = ts[i] - t_ref
        for a in range(3):
            tgt[i, a] = p_ref[a] + dt * v[a]
        tgt[i, 2] += target_height
    yaw, bearing = yaw_track(ts, cam, tgt, yaw0, rate_max, min_range)
    return ts, yaw, bearing


# ---------------------------------------------------------------------------------------------
# detection costs (``planner.detectability.detectability_costs``)


@njit(cache=True, nogil=True)
def range_costs(scores, hidden_cost, span_floor_fraction):  # pragma: no cover - compiled
    """The ``"range"`` cost of every candidate of a replan (``scores`` (M,), all steps):
    (R_best - R) / span clipped to [0, 1] for the visible views (0 < R < inf), R_best and
    span = max(R_best - R_worst, floor x R_best) over all of them; ``hidden_cost`` for the
    others (hidden: 0; unscored: NaN)."""
    m = scores.shape[0]
    out = np.full(m, hidden_cost)
    best = -np.inf
    worst = np.inf
    n_vis = 0
    for i in range(m):
        r = scores[i]
        if r > 0 and r < np.inf:
            n_vis += 1
            best = max(best, r)
            worst = min(worst, r)
    if n_vis == 0:
        return out
    span = max(best - worst, span_floor_fraction * best)
    for i in range(m):
        r = scores[i]
        if r > 0 and r < np.inf:
            out[i] = min(max((best - r) / span, 0.0), 1.0)
    return out


# ---------------------------------------------------------------------------------------------
# the smoothing QP's closed form (``planner.smoothing.SplineSmoother.smooth``)


@njit(cache=True, nogil=True, inline="always")
def _matmul(a, b, out):  # pragma: no cover - compiled
    """The product a @ b of small dense matrices, into ``out``."""
    for i in range(a.shape[0]):
        for j in range(b.shape[1]):
            s = 0.0
            for k in range(a.shape[1]):
                s += a[i, k] * b[k, j]
            out[i, j] = s


@njit(cache=True, nogil=True)
def spline_cost(h, e, c, w, rho):  # pragma: no cover - compiled
    """The smoothing cost of coefficients ``c`` (n, 3) through waypoints ``w`` (N, 3):
    c^T H c / 2 - 2 rho w . (E c) + rho w . w (``SplineSmoother._cost``'s formula)."""
    hc = np.empty_like(c)
    _matmul(h, c, hc)
    ec = np.empty((e.shape[0], 3))
    _matmul(e, c, ec)
    quad = 0.0
    for i in range(c.shape[0]):
        for k in range(3):
            quad += c[i, k] * hc[i, k]
    lin = 0.0
    ww = 0.0
    for i in range(w.shape[0]):
        for k in range(3):
            lin += w[i, k] * ec[i, k]
            ww += w[i, k] * w[i, k]
    return 0.5 * quad - 2.0 * rho * lin + rho * ww


@njit(cache=True, nogil=True)
def qp_check(h, g, a, b, c, lo, up, x):  # pragma: no cover - compiled
    """How a QP's solution ``x`` stands (``qp.DenseQpSolver.solve``'s check): (all finite,
    the largest violation max(|A x - b|, l - C x, C x - u, 0), the objective x^T H x / 2 +
    g . x); the violation inf and the objective NaN when ``x`` is not finite."""
    n = x.shape[0]
    for i in range(n):
        if not math.isfinite(x[i]):
            return False, np.inf, np.nan
    viol = 0.0
    for r in range(a.shape[0]):
        s = 0.0
        for i in range(n):
            s += a[r, i] * x[i]
        viol = max(viol, abs(s - b[r]))
    for r in range(c.shape[0]):
        s = 0.0
        for i in range(n):
            s += c[r, i] * x[i]
        viol = max(viol, lo[r] - s, s - up[r])
    quad = 0.0
    lin = 0.0
    for r in range(n):
        s = 0.0
        for i in range(n):
            s += h[r, i] * x[i]
        quad += x[r] * s
        lin += g[r] * x[r]
    return True, viol, 0.5 * quad + lin


@njit(cache=True, nogil=True)
def closed_form(
    x_map, w, state, check_rows, m, h, e, a, rho, v_max, a_max, z_min
):  # pragma: no cover - compiled
    """The smoothing problem without inequalities, all three axes: coefficients c = X [w;
    p0; v0; a0] (n, 3); which axes break a limit at the samples (|v| > v_max, |a| > a_max,
    z < z_min; inf / -inf: no such limit) (3,) bool; the cost c^T H c / 2 - 2 rho w . (E c) +
    rho w . w; and the largest equality residual |A c - b|."""
    n_w = w.shape[0]
    rhs = np.empty((n_w + 3, 3))
    for i in range(n_w):
        for k in range(3):
            rhs[i, k] = w[i, k]
    for i in range(3):
        for k in range(3):
            rhs[n_w + i, k] = state[i, k]
    c = np.empty((x_map.shape[0], 3))
    _matmul(x_map, rhs, c)
    vals = np.empty((check_rows.shape[0], 3))  # velocity, acceleration, position samples
    _matmul(check_rows, c, vals)
    bad = np.zeros(3, np.bool_)
    for k in range(3):
        for i in range(m):
            if abs(vals[i, k]) > v_max or abs(vals[m + i, k]) > a_max:
                bad[k] = True
                break
    for i in range(m):
        if vals[2 * m + i, 2] < z_min:
            bad[2] = True
            break
    cost = spline_cost(h, e, c, w, rho)
    ac = np.empty((a.shape[0], 3))
    _matmul(a, c, ac)
    residual = 0.0
    for i in range(a.shape[0]):
        for k in range(3):
            r = ac[i, k] - (state[i, k] if i < 3 else 0.0)
            residual = max(residual, abs(r))
    return c, bad, cost, residual


# ---------------------------------------------------------------------------------------------
# the consistency term of the DAG's node costs (``planner.rhp``)


@njit(cache=True, nogil=True, inline="always")
def _interp(x, xp, fp, a):  # pragma: no cover - compiled
    """``np.interp(x, xp, fp[:, a])`` for one x, as numpy computes it: the end values
    outside [xp[0], xp[-1]], fp at a sample hit exactly, else slope (x - xp_j) + fp_j."""
    n = xp.shape[0]
    if x < xp[0]:
        return fp[0, a]
    if x > xp[n - 1]:
        return fp[n - 1, a]
    if n == 1:
        return fp[0, a]
    j = 0
    while j < n - 1 and xp[j + 1] <= x:
        j += 1
    if j == n - 1 or xp[j] == x:
        return fp[j, a]
    slope = (fp[j + 1, a] - fp[j, a]) / (xp[j + 1] - xp[j])
    return slope * (x - xp[j]) + fp[j, a]


@njit(cache=True, nogil=True)
def consistency_costs(
    t_prev, off_prev, times, centres, pts, offsets, kappa
):  # pragma: no cover - compiled
    """(M,) kappa times the distance between each candidate's offset from its step's actor
    centre and the previous plan's offset ``off_prev`` (K, 3) at the step's time
    (interpolated between its knot times ``t_prev`` (K,), as ``np.interp``); the layers
    stacked in ``pts`` (rows ``offsets[i]:offsets[i + 1]``), their times (L,) and centres
    (L, 3)."""
    out = np.empty(pts.shape[0])
    want = np.empty(3)
    for i in range(offsets.shape[0] - 1):
        for a in range(3):
            want[a] = _interp(times[i], t_prev, off_prev, a)
        for m in range(offsets[i], offsets[i + 1]):
            s = 0.0
            for a in range(3):
                dev = (pts[m, a] - centres[i, a]) - want[a]
                s += dev * dev
            out[m] = kappa * math.sqrt(s)
    return out


@njit(cache=True, nogil=True)
def _peak_rows(cx, lo, up, tol, skip, out_rows, out_side):  # pragma: no cover - compiled
    """Of each run of consecutive rows above ``up + tol`` (side +1) or below ``lo - tol``
    (side -1), rows with ``skip`` left out, the most violated one: written to ``out_rows`` /
    ``out_side``; returns how many (``qp._peaks``'s rule)."""
    k = 0
    run_side = 0
    best = -1
    best_ex = 0.0
    for r in range(cx.shape[0]):
        side = 0
        ex = 0.0
        if not skip[r]:
            if cx[r] > up[r] + tol:
                side, ex = 1, cx[r] - up[r]
            elif cx[r] < lo[r] - tol:
                side, ex = -1, lo[r] - cx[r]
        if side != run_side:
            if run_side != 0:
                out_rows[k] = best
                out_side[k] = run_side
                k += 1
            run_side = side
            best, best_ex = r, ex
        elif side != 0 and ex > best_ex:
            best, best_ex = r, ex
    if run_side != 0:
        out_rows[k] = best
        out_side[k] = run_side
        k += 1
    return k


@njit(cache=True, nogil=True)
def active_set_rounds(c, lo, up, s, x_start, max_rounds, tol, dual_tol):  # pragma: no cover
    """The rounds of ``qp.ActiveSetSolver.solve`` (see there): from the equality-only optimum
    ``x_start``, working sets of rows held at a bound, each round's multipliers from the
    range-space system ``S_WW z = C_W x_start - bound_W`` (Gaussian elimination with partial
    pivoting). Returns (code, rounds, rows (m,), sides (m,), z (m,), k): code 0 verified
    (rows[:k] at sides[:k] (+1 upper, -1 lower) with multipliers z[:k]), 1 rounds ran out,
    2 a working set repeated, 3 a singular reduced matrix."""
    m, n = c.shape
    cx0 = np.empty(m)
    for r in range(m):
        acc = 0.0
        for i in range(n):
            acc += c[r, i] * x_start[i]
        cx0[r] = acc
    rows = np.empty(m, np.int64)
    sides = np.empty(m, np.int64)
    z = np.zeros(m)
    held = np.zeros(m, np.bool_)
    k = _peak_rows(cx0, lo, up, tol, held, rows, sides)
    hist = np.zeros((max_rounds + 1, m), np.int8)
    for j in range(k):
        hist[0, rows[j]] = sides[j]
    new_rows = np.empty(m, np.int64)
    new_side = np.empty(m, np.int64)
    cx = np.empty(m)
    for rnd in range(1, max_rounds + 1):
        # multipliers: S_WW z = C_W x_start - bound_W
        mat = np.empty((k, k))
        rhs = np.empty(k)
        for a in range(k):
            ra = rows[a]
            for bb in range(k):
                mat[a, bb] = s[ra, rows[bb]]
            rhs[a] = cx0[ra] - (up[ra] if sides[a] > 0 else lo[ra])
        if not _solve_small(mat, rhs, k, z):
            return 3, rnd, rows, sides, z, k
        scale = 1.0
        for a in range(k):
            if not math.isfinite(z[a]):
                return 3, rnd, rows, sides, z, k
            scale = max(scale, abs(z[a]))
        for r in range(m):
            acc = cx0[r]
            for a in range(k):
                acc -= s[r, rows[a]] * z[a]
            cx[r] = acc
        held[:] = False
        for a in range(k):
            held[rows[a]] = True
        n_wrong = 0
        for a in range(k):
            if (sides[a] > 0 and z[a] < -dual_tol * scale) or (
                sides[a] < 0 and z[a] > dual_tol * scale
            ):
                n_wrong += 1
        if n_wrong:  # drop the rows that pull the wrong way
            kk = 0
            for a in range(k):
                if not (
                    (sides[a] > 0 and z[a] < -dual_tol * scale)
                    or (sides[a] < 0 and z[a] > dual_tol * scale)
                ):
                    rows[kk], sides[kk], z[kk] = rows[a], sides[a], z[a]
                    kk += 1
            k = kk
        else:
            n_new = _peak_rows(cx, lo, up, tol, held, new_rows, new_side)
            if n_new == 0:
                return 0, rnd, rows, sides, z, k
            # merge (both sorted by row)
            merged_r = np.empty(k + n_new, np.int64)
            merged_s = np.empty(k + n_new, np.int64)
            a = bb = q = 0
            while a < k or bb < n_new:
                if bb >= n_new or (a < k and rows[a] < new_rows[bb]):
                    merged_r[q], merged_s[q] = rows[a], sides[a]
                    a += 1
                else:
                    merged_r[q], merged_s[q] = new_rows[bb], new_side[bb]
                    bb += 1
                q += 1
            k = k + n_new
            rows[:k] = merged_r
            sides[:k] = merged_s
        hist[rnd, :] = 0
        for a in range(k):
            hist[rnd, rows[a]] = sides[a]
        for h in range(rnd):
            same = True
            for r in range(m):
                if hist[h, r] != hist[rnd, r]:
                    same = False
                    break
            if same:
                return 2, rnd, rows, sides, z, k
    return 1, max_rounds, rows, sides, z, k


@njit(cache=True, nogil=True)
def _solve_small(mat, rhs, k, out):  # pragma: no cover - compiled
    """``mat[:k, :k] out[:k] = rhs[:k]`` by Gaussian elimination with partial pivoting (both
    overwritten); False for a singular (or non-finite) matrix."""
    for col in range(k):
        piv = col
        big = abs(mat[col, col])
        for r in range(col + 1, k):
            if abs(mat[r, col]) > big:
                piv, big = r, abs(mat[r, col])
        if not big > 0.0 or not math.isfinite(big):
            return False
        if piv != col:
            for q in range(k):
                mat[col, q], mat[piv, q] = mat[piv, q], mat[col, q]
            rhs[col], rhs[piv] = rhs[piv], rhs[col]
        for r in range(col + 1, k):
            f = mat[r, col] / mat[col, col]
            if f != 0.0:
                for q in range(col, k):
                    mat[r, q] -= f * mat[col, q]
                rhs[r] -= f * rhs[col]
    for a in range(k - 1, -1, -1):
        acc = rhs[a]
        for q in range(a + 1, k):
            acc -= mat[a, q] * out[q]
        out[a] = acc / mat[a, a]
        if not math.isfinite(out[a]):
            return False
    return True


@njit(cache=True, nogil=True)
def dual_active_set(c, lo, up, s, x_start, max_steps, tol):  # pragma: no cover - compiled
    """Goldfarb and Idnani's dual method in the range-space form of ``qp.ActiveSetSolver``
    (``S = C K^-1 C^T``; with the rows W held, ``C x = C x_start - S[:, W] z_W``): from the
    equality-only optimum, add the most violated row p (beyond ``tol``), raising its
    multiplier while the held rows stay at their bounds; when a held row's multiplier would
    change sign first (a partial step), drop that row and go on with p. Every step raises
    the dual objective, so no working set repeats (no cycling, unlike the rounds of
    ``active_set_rounds``); for a feasible strictly convex problem it ends at the optimum.
    When no row is violated, the held rows' multipliers are solved afresh from S_WW (the
    step-by-step updates drift by rounding over many steps) and the rows looked at again
    from the exact C x before it ends.
    Multipliers use ProxQP's signs (z > 0 at an upper bound, z < 0 at a lower one).
    Returns (code, steps, rows (m,), sides (m,), z (m,), k) as ``active_set_rounds``: code
    0 no row violated (rows[:k] held at sides[:k] with multipliers z[:k]), 1 ``max_steps``
    ran out, 3 a singular reduced matrix, 6 a violated row no step can repair (primal
    infeasible)."""
    m, n = c.shape
    cx0 = np.empty(m)
    for r in range(m):
        acc = 0.0
        for i in range(n):
            acc += c[r, i] * x_start[i]
        cx0[r] = acc
    cx = cx0.copy()
    refreshed = False
    rows = np.empty(m, np.int64)
    sides = np.empty(m, np.int64)
    lam = np.zeros(m)  # the held rows' multipliers, oriented (>= 0)
    held = np.zeros(m, np.bool_)
    mat = np.empty((m, m))
    rhs = np.empty(m)
    rr = np.empty(m)
    k = 0
    steps = 0
    while True:
        p = -1
        side_p = 0
        worst = tol
        for q in range(m):
            if held[q]:
                continue
            if cx[q] - up[q] > worst:
                worst, p, side_p = cx[q] - up[q], q, 1
            if lo[q] - cx[q] > worst:
                worst, p, side_p = lo[q] - cx[q], q, -1
        if p < 0 and not refreshed:
            # the multipliers and C x were updated step by step: solve the held rows'
            # system afresh (as a round does) and look again from the exact C x
            refreshed = True
            for a in range(k):
                ra = rows[a]
                for bb in range(k):
                    mat[a, bb] = s[ra, rows[bb]]
                rhs[a] = cx0[ra] - (up[ra] if sides[a] > 0 else lo[ra])
            if not _solve_small(mat, rhs, k, rr):
                return 3, steps, rows, sides, lam, k
            for a in range(k):
                lam[a] = max(sides[a] * rr[a], 0.0)  # >= 0 but for rounding
            for q in range(m):
                acc = cx0[q]
                for a in range(k):
                    acc -= s[q, rows[a]] * sides[a] * lam[a]
                cx[q] = acc
            continue
        if p < 0:
            z = np.zeros(m)
            for a in range(k):
                z[a] = sides[a] * lam[a]
            return 0, steps, rows, sides, z, k
        refreshed = False
        bound_p = up[p] if side_p > 0 else lo[p]
        lam_p = 0.0
        while True:
            steps += 1
            if steps > max_steps:
                return 1, steps, rows, sides, lam, k
            # the held multipliers' response to a unit force on p: S~_WW r = S~_Wp
            for a in range(k):
                for b in range(k):
                    mat[a, b] = sides[a] * sides[b] * s[rows[a], rows[b]]
                rhs[a] = sides[a] * side_p * s[rows[a], p]
            if not _solve_small(mat, rhs, k, rr):
                return 3, steps, rows, sides, lam, k
            sigma = s[p, p]
            for a in range(k):
                sigma -= side_p * sides[a] * s[p, rows[a]] * rr[a]
            t_part = np.inf
            j = -1
            for a in range(k):
                if rr[a] > 0.0:
                    ta = lam[a] / rr[a]
                    if ta < t_part:
                        t_part, j = ta, a
            t_full = np.inf
            if sigma > 1e-12 * max(1.0, abs(s[p, p])):
                t_full = side_p * (cx[p] - bound_p) / sigma
            t = min(t_full, t_part)
            if not t < np.inf:
                return 6, steps, rows, sides, lam, k
            for q in range(m):
                acc = side_p * s[q, p]
                for a in range(k):
                    acc -= sides[a] * s[q, rows[a]] * rr[a]
                cx[q] -= t * acc
            for a in range(k):
                lam[a] -= t * rr[a]
            lam_p += t
            if t_full <= t_part:  # p reaches its bound: held from now on
                rows[k], sides[k], lam[k] = p, side_p, lam_p
                held[p] = True
                k += 1
                break
            held[rows[j]] = False  # row j's multiplier reached 0 first: released
            for a in range(j, k - 1):
                rows[a], sides[a], lam[a] = rows[a + 1], sides[a + 1], lam[a + 1]
            k -= 1


@njit(cache=True, nogil=True)
def active_set_solve(
    h, a, c, lo, up, s, gmat, ymat, x_start, g, b, max_rounds, tol, dual_tol, stat_tol, max_steps
):  # pragma: no cover - compiled
    """``qp.ActiveSetSolver.solve`` in one call: ``active_set_rounds`` (and, when they cycle
    or run out, ``dual_active_set`` with at most ``max_steps`` steps; 0: never), then the
    answer of the working set W (x = x_start - G_x[:, W] z_W, y = Y [-g; b] - G_y[:, W] z_W, z with
    z_W at W's rows and 0 elsewhere) and its check against the full problem: ``qp_check``'s
    finiteness and largest violation within ``tol``, and the stationarity residual
    max |H x + g + A^T y + C^T z| within ``stat_tol`` max(1, max |H x + g|). Returns (code,
    rounds, x, y, z, violation, objective): code 0 verified, 1-3 and 6 as the rounds or
    the dual method, 4 a violation, 5 not stationary."""
    code, rounds, rows, _, zw, k = active_set_rounds(
        c, lo, up, s, x_start, max_rounds, tol, dual_tol
    )
    if code != 0 and max_steps > 0:  # the rounds cycled or ran out: the dual method
        code, steps, rows, _, zw, k = dual_active_set(c, lo, up, s, x_start, max_steps, tol)
        rounds += steps
    n = x_start.shape[0]
    m_eq = a.shape[0]
    m = c.shape[0]
    x = x_start.copy()
    y = np.zeros(m_eq)
    z = np.zeros(m)
    if code != 0:
        return code, rounds, x, y, z, np.inf, np.nan
    for i in range(n):
        acc = 0.0
        for j in range(k):
            acc += gmat[i, rows[j]] * zw[j]
        x[i] = x_start[i] - acc
    for r in range(m_eq):
        acc = 0.0
        for i in range(n):
            acc += ymat[r, i] * -g[i]
        for i in range(m_eq):
            acc += ymat[r, n + i] * b[i]
        sub = 0.0
        for j in range(k):
            sub += gmat[n + r, rows[j]] * zw[j]
        y[r] = acc - sub
    for j in range(k):
        z[rows[j]] = zw[j]
    finite, viol, obj = qp_check(h, g, a, b, c, lo, up, x)
    if not finite or not viol <= tol:
        return 4, rounds, x, y, z, viol, obj
    big_grad = 1.0
    big_stat = 0.0
    for i in range(n):
        grad = g[i]
        for q in range(n):
            grad += h[i, q] * x[q]
        big_grad = max(big_grad, abs(grad))
        st = grad
        for r in range(m_eq):
            st += a[r, i] * y[r]
        for r in range(m):
            st += c[r, i] * z[r]
        big_stat = max(big_stat, abs(st))
    if big_stat > stat_tol * big_grad:
        return 5, rounds, x, y, z, viol, obj
    return 0, rounds, x, y, z, viol, obj
