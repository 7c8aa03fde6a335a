"""Layered-DAG viewpoint search (paper section IV-A, "Computation of optimal viewpoints").

The graph has a root (the chaser's current position, layer 0) and one layer of candidate
viewpoints per prediction step. An edge joins node ``j`` of layer ``i-1`` to node ``k`` of
layer ``i`` iff their distance is at most ``r_max``; its weight is that distance plus
``weight * node_costs[i][k]`` (the paper's w_i = ||x_{i-1} - x_i|| + lambda L(x_i|T_i)).
An optional ``edge_mask`` removes further edges (the planner's obstacle clearance: a
viewpoint too close to the map, or a straight step through an obstacle).

The layer order *is* a topological order (paper eq. for S_T), so no DFS/topological sort
is run: one dynamic-programming relaxation per layer computes the cheapest path to every
node (a compiled loop over the layers stacked into one array, ``planner._stage_kernels``;
the numpy version with one (n_{i-1}, n_i) distance matrix per layer is kept as its
reference and explains failures). Nodes that cannot be reached
from the root keep an infinite cost and are pruned from the next relaxation; if a whole
layer becomes unreachable, :class:`~planner.errors.NoFeasiblePath` names it.

Ties between equal-cost predecessors or end nodes go to the lowest index (``argmin``), so
the result is deterministic.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from . import _stage_kernels as _k
from .errors import InputError, NoFeasiblePath

__all__ = ["DagResult", "shortest_path"]

_NO_MASKS = np.ones(0, np.bool_)


@dataclass(frozen=True, slots=True)
class DagResult:
    """Optimal viewpoint sequence through the layered DAG.

    Attributes
    ----------
    indices : tuple[int, ...]
        Chosen node index in each layer, ``len(indices) == len(layers)``.
    cost : float
        Total path cost: sum of edge lengths (m) plus ``weight`` times the chosen nodes' costs.
    points : np.ndarray, shape (N, 3)
        The chosen viewpoints, ENU metres (row ``i`` is ``layers[i][indices[i]]``).
    reachable_counts : tuple[int, ...]
        How many nodes of each layer are reachable from the root within ``r_max`` hops.
    """

    indices: tuple[int, ...]
    cost: float
    points: np.ndarray
    reachable_counts: tuple[int, ...]


def _check_inputs(
    root: np.ndarray,
    layers: Sequence[np.ndarray],
    node_costs: Sequence[np.ndarray],
    r_max: float,
    weight: float,
) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]:
    """Shapes and scalars checked, arrays as float64 (the values, NaN, inf and negative
    costs, are checked by the compiled search; ``_check_values`` names the offender)."""
    root_a = np.asarray(root, dtype=np.float64)
    if root_a.shape != (3,):
        raise InputError(f"root has shape {root_a.shape}; expected (3,) ENU metres")
    if len(layers) == 0:
        raise InputError("layers is empty; expected at least one layer of candidate viewpoints")
    if len(node_costs) != len(layers):
        raise InputError(
            f"got {len(layers)} layers but {len(node_costs)} node_costs arrays; expected one per layer"
        )
    if not (math.isfinite(r_max) and r_max > 0):
        raise InputError(f"r_max must be a positive finite distance in metres, got {r_max!r}")
    if not (math.isfinite(weight) and weight >= 0):
        raise InputError(f"weight must be finite and >= 0, got {weight!r}")
    pts_out: list[np.ndarray] = []
    cost_out: list[np.ndarray] = []
    for i, (pts, cst) in enumerate(zip(layers, node_costs)):
        p = np.asarray(pts, dtype=np.float64)
        c = np.asarray(cst, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise InputError(f"layers[{i}] has shape {p.shape}; expected (n_i, 3) ENU metres")
        if c.shape != (p.shape[0],):
            raise InputError(
                f"node_costs[{i}] has shape {c.shape}; expected ({p.shape[0]},) to match layers[{i}]"
            )
        pts_out.append(p)
        cost_out.append(c)
    return root_a, pts_out, cost_out


def _check_values(root: np.ndarray, pts: list[np.ndarray], costs: list[np.ndarray]) -> None:
    """Raise for the first NaN or inf (root, then each layer's points and costs) or negative
    cost (the compiled search found one and says so by its status)."""
    if not np.isfinite(root).all():
        raise InputError(f"root contains NaN or inf: {root}")
    for i, (p, c) in enumerate(zip(pts, costs)):
        if not np.isfinite(p).all():
            raise InputError(f"layers[{i}] contains NaN or inf")
        if not np.isfinite(c).all():
            raise InputError(f"node_costs[{i}] contains NaN or inf")
        if (c < 0).any():
            raise InputError(
                f"node_costs[{i}] has negative entries (min {c.min():.3g}); costs must be >= 0"
            )


def _check_masks(
    edge_mask: Sequence[np.ndarray] | None, pts: list[np.ndarray]
) -> list[np.ndarray] | None:
    if edge_mask is None:
        return None
    if len(edge_mask) != len(pts):
        raise InputError(
            f"got {len(edge_mask)} edge masks for {len(pts)} layers; expected one per layer"
        )
    out: list[np.ndarray] = []
    prev_n = 1
    for i, (mk, p) in enumerate(zip(edge_mask, pts)):
        a = np.asarray(mk)
        if a.dtype != np.bool_:
            raise InputError(f"edge_mask[{i}] has dtype {a.dtype}; expected bool")
        if a.shape != (prev_n, p.shape[0]):
            raise InputError(
                f"edge_mask[{i}] has shape {a.shape}; expected ({prev_n}, {p.shape[0]}) "
                f"(nodes of layer {i} x nodes of layer {i + 1})"
            )
        out.append(a)
        prev_n = p.shape[0]
    return out


def shortest_path(
    root: np.ndarray,
    layers: Sequence[np.ndarray],
    node_costs: Sequence[np.ndarray],
    r_max: float,
    weight: float,
    edge_mask: Sequence[np.ndarray] | None = None,
) -> DagResult:
    """Cheapest root-to-last-layer viewpoint sequence in the layered DAG.

    Parameters
    ----------
    root : np.ndarray, shape (3,)
        Chaser position at t_0, ENU metres (layer 0, the single source).
    layers : sequence of np.ndarray, each shape (n_i, 3)
        Candidate viewpoints of prediction steps 1..N, ENU metres. ``n_i`` may differ.
    node_costs : sequence of np.ndarray, each shape (n_i,)
        Non-negative detectability cost L(x | T_i) of every candidate.
    r_max : float
        Maximum distance (m) between consecutive viewpoints; an edge exists iff
        ``||x_{i-1} - x_i|| <= r_max``.
    weight : float
        lambda >= 0, importance of the detectability cost against travel distance.
    edge_mask : sequence of np.ndarray, each shape (n_{i-1}, n_i) bool, optional
        One per layer (``n_0 = 1``: the root's row). An edge exists iff it is within
        ``r_max`` *and* its mask entry is True. None: every edge within r_max.

    Returns
    -------
    DagResult

    Raises
    ------
    InputError
        Malformed shapes, NaN/inf, negative costs, ``r_max <= 0``, ``weight < 0`` or a
        mask of the wrong shape or dtype.
    NoFeasiblePath
        Some layer has no node within ``r_max`` of a reachable node of the previous layer
        (the message names the layer and the nearest miss).
    """
    root_a, pts, costs = _check_inputs(root, layers, node_costs, r_max, weight)
    masks = _check_masks(edge_mask, pts)
    # fresh C-contiguous writable arrays: the kernel's one signature (a read-only or strided
    # argument would compile another)
    all_pts = np.concatenate(pts)
    all_costs = np.concatenate(costs)
    offsets = np.array([0, *itertools.accumulate(p.shape[0] for p in pts)], np.int64)
    if masks is None:
        flat_masks, mask_offsets = _NO_MASKS, offsets  # not read
    else:
        flat_masks = np.concatenate([m.ravel() for m in masks])
        mask_offsets = np.array([0, *itertools.accumulate(m.size for m in masks)], np.int64)
    status, _, idx, total_cost, reach = _k.layered_shortest_path(
        root_a.copy(),
        all_pts,
        all_costs,
        offsets,
        flat_masks,
        mask_offsets,
        masks is not None,
        float(r_max) ** 2,
        float(weight),
    )
    if status == _k.DAG_BAD_VALUES:
        _check_values(root_a, pts, costs)
    if status != _k.DAG_OK:  # the numpy relaxation names the layer and the nearest miss
        _relax(root_a, pts, costs, float(r_max), float(weight), masks)
        raise AssertionError("the compiled and the numpy DAG search disagree")  # pragma: no cover
    return _result(all_pts, offsets, idx, total_cost, reach)


def shortest_path_stacked(
    root: np.ndarray,
    pts: np.ndarray,
    offsets: np.ndarray,
    costs: np.ndarray,
    flat_masks: np.ndarray | None,
    mask_offsets: np.ndarray | None,
    r_max: float,
    weight: float,
) -> DagResult | None:
    """``shortest_path`` on layers already stacked as its kernel takes them, for a caller
    that keeps them so (the planner): ``root`` (3,), ``pts`` (M, 3) and ``costs`` (M,) fresh
    float64 C arrays, layer i rows ``offsets[i]:offsets[i + 1]`` ((L + 1,) int64), the edge
    masks raveled and stacked (layer i's block at ``mask_offsets[i]``; None: every edge).
    No validation: None whenever the search does not succeed (bad values, an empty or
    unreachable layer), and the caller asks ``shortest_path`` on the same layers, which
    raises the error that names the cause. Otherwise the same ``DagResult`` as
    ``shortest_path``, bit for bit."""
    use = flat_masks is not None and mask_offsets is not None
    status, _, idx, total_cost, reach = _k.layered_shortest_path(
        root,
        pts,
        costs,
        offsets,
        flat_masks if use else _NO_MASKS,
        mask_offsets if use else offsets,
        use,
        float(r_max) ** 2,
        float(weight),
    )
    if status != _k.DAG_OK:
        return None
    return _result(pts, offsets, idx, total_cost, reach)


def _result(
    pts: np.ndarray, offsets: np.ndarray, idx: np.ndarray, total_cost: float, reach: np.ndarray
) -> DagResult:
    """The ``DagResult`` of the search kernel's answer on stacked layers ``pts``."""
    points = pts[offsets[:-1] + idx]
    points.setflags(write=False)
    return DagResult(
        indices=tuple(idx.tolist()),
        cost=float(total_cost),
        points=points,
        reachable_counts=tuple(reach.tolist()),
    )


def _relax(
    root_a: np.ndarray,
    pts: list[np.ndarray],
    costs: list[np.ndarray],
    r_max: float,
    weight: float,
    masks: list[np.ndarray] | None,
) -> DagResult:
    """The same dynamic programme on numpy arrays, one (n_{i-1}, n_i) matrix per layer: the
    reference of the compiled one (identical results, tested) and what explains a failure
    (``NoFeasiblePath`` naming the layer and the nearest miss)."""
    r2 = float(r_max) ** 2
    prev_pts = root_a[None, :]
    prev_cost = np.zeros(1)
    back: list[np.ndarray] = []  # back[i][k]: predecessor index (in layer i-1) of node k in layer i
    reach: list[int] = []
    for i, (p, c) in enumerate(zip(pts, costs)):
        if p.shape[0] == 0:
            raise NoFeasiblePath(f"layer {i + 1} of {len(pts)} has no candidate viewpoints")
        alive = np.flatnonzero(np.isfinite(prev_cost))  # prune unreachable predecessors
        q = prev_pts[alive]
        d2 = (q[:, 0, None] - p[None, :, 0]) ** 2  # (n_alive, n_i), coordinate by coordinate:
        d2 += (q[:, 1, None] - p[None, :, 1]) ** 2  # no (n_alive, n_i, 3) temporary
        d2 += (q[:, 2, None] - p[None, :, 2]) ** 2
        total = np.sqrt(d2)
        total += prev_cost[alive, None]
        total[d2 > r2] = np.inf
        if masks is not None:
            total[~masks[i][alive]] = np.inf
        best = np.argmin(total, axis=0)  # (n_i,) position within `alive`
        new_cost = total[best, np.arange(p.shape[0])]
        if not np.isfinite(new_cost).any():
            nearest = float(np.sqrt(d2.min()))
            if masks is not None and nearest <= r_max:
                within = d2 <= r2
                raise NoFeasiblePath(
                    f"layer {i + 1} of {len(pts)} is unreachable: all {int(within.sum())} edge(s) "
                    f"within r_max = {r_max:.3f} m from reachable nodes of layer {i} are masked out"
                )
            raise NoFeasiblePath(
                f"layer {i + 1} of {len(pts)} is unreachable: its nearest candidate is {nearest:.3f} m "
                f"from a reachable node of layer {i}, more than r_max = {r_max:.3f} m"
            )
        new_cost = new_cost + weight * c  # node cost is added on the edge into the node
        back.append(alive[best])
        reach.append(int(np.count_nonzero(np.isfinite(new_cost))))
        prev_pts, prev_cost = p, new_cost
    k = int(np.argmin(prev_cost))
    total_cost = float(prev_cost[k])
    idx = [k]
    for i in range(len(pts) - 1, 0, -1):
        k = int(back[i][k])
        idx.append(k)
    idx.reverse()
    points = np.stack([pts[i][j] for i, j in enumerate(idx)])
    points.setflags(write=False)
    return DagResult(
        indices=tuple(idx), cost=total_cost, points=points, reachable_counts=tuple(reach)
    )
