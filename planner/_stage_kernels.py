"""Compiled (numba) kernels for the small per-replan problems.

Private module. A replan's DAG has a few dozen nodes, its spline four segments and its yaw
profile a few dozen samples: problems that numpy handles with a dozen tiny-array calls each
(microseconds of overhead apiece, most of a stage's time), and that a loop does in a
fraction of that. Each kernel here does exactly the arithmetic of the numpy code it
replaced, in the same order, so that results are bit-identical where the callers promise it
(``planner.dag.shortest_path``: same floating-point sums, same lowest-index tie-breaks); the
tests compare every kernel with the reference it replaced on random inputs.

The callers validate their inputs (or let a kernel report what it found wrong through a
status code, then explain in Python). Every kernel is ``nogil`` and cached; the service's
warm-up reaches each one through a real replan.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# status codes of ``layered_shortest_path``
DAG_OK = 0
DAG_EMPTY_LAYER = 1  # a layer without nodes
DAG_UNREACHABLE = 2  # a layer with no node reachable from the previous one
DAG_BAD_VALUES = 3  # NaN or inf in the root, the points or the costs, or a negative cost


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


# ---------------------------------------------------------------------------------------------
# the planner's layered graph: layers stacked as in ``layered_shortest_path`` (rows
# ``offsets[i]:offsets[i + 1]`` of ``pts``), the root the single node before layer 0, edge
# masks raveled and stacked (layer i's (n_{i-1}, n_i) block at ``mask_offsets[i]``)


@njit(cache=True, nogil=True, inline="always")
def _sq_dist(ax, ay, az, bx, by, bz):  # pragma: no cover - compiled
    """(a - b) . (a - b) summed x, y, z in that order (as the einsum it replaced)."""
    dx = ax - bx
    dy = ay - by
    dz = az - bz
    return dx * dx + dy * dy + dz * dz


@njit(cache=True, nogil=True)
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
def reachable(root, pts, offsets, masks, m_off, use_masks, r2):  # pragma: no cover - compiled
    """(M,) bool: the node is reachable from the root through the layers with steps of at most
    sqrt(r2) over edges the masks allow (all, unless ``use_masks``)."""
    n_layers = offsets.shape[0] - 1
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
def count_blocked(root, pts, offsets, node_ok, masks, m_off, r2):  # pragma: no cover - compiled
    """Steps of at most sqrt(r2) between clear nodes (the root counts as clear) whose mask
    entry is False."""
    n_layers = offsets.shape[0] - 1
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
