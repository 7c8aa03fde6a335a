"""``darhp bench dag --json``: our layered-DAG search against networkx and scipy.

Graphs have the structure of the paper's G: a root and ``--layers`` layers of candidate
viewpoints, each layer a cloud of points 5 m further along x than the previous; an edge joins
consecutive layers when the points are within ``r_max`` (10 m), weighted by distance plus
``lambda`` (20) times a random node cost. Layer sizes are chosen so the edge count hits each
``--edges`` target (default 10^3 .. 10^6).

Timed for every size (median of ``--repeats`` runs, single core):

- ``ours``: :func:`planner.dag.shortest_path` from the raw points (distances, r_max test,
  DP relaxation and back-tracking all included);
- ``scipy_dijkstra``: ``scipy.sparse.csgraph.dijkstra`` from the root on a CSR matrix of the
  precomputed edge weights (CSR construction timed separately as ``build_ms``), and
  ``from_points_ms``: the same from the raw points (edge list by numpy, CSR, Dijkstra), the
  like-for-like comparison with ours;
- ``networkx_dijkstra``: ``networkx.single_source_dijkstra_path_length`` on a ``DiGraph``
  (graph construction timed separately), and ``networkx_bellman_ford`` up to
  ``--max-bellman-ford-edges``.

Every competitor's optimum (minimum over the last layer) is checked against ours; the run
fails (exit 1) on disagreement. ``speedup`` is competitor solve time / our time (our time
includes computing the edge weights, theirs does not). Also times the paper's case
(8 viewpoints x 4 layers). networkx and scipy come with the ``test`` extra; a missing one is
skipped with a note. Timings are wall-clock and noisy when the machine is shared: the JSON
records the load average at start and end.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from .util import load_average, pin_one_core

LAMBDA = 20.0
R_MAX_M = 10.0
LAYER_STEP_M = 5.0
CUBE_M = 10.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print JSON (the only output format)")
    parser.add_argument(
        "--edges",
        type=float,
        action="append",
        default=None,
        help="target edge count (repeatable; default 1e3 1e4 1e5 1e6)",
    )
    parser.add_argument(
        "--layers", type=int, default=4, help="layers after the root (paper: N = 4)"
    )
    parser.add_argument(
        "--repeats", type=int, default=7, help="timed runs per method and size (median)"
    )
    parser.add_argument(
        "--max-bellman-ford-edges",
        type=float,
        default=1e5,
        help="skip networkx Bellman-Ford above this many edges (it is slow)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-pin", action="store_true", help="do not pin to one core")


def make_instance(rng: np.random.Generator, n_per_layer: int, n_layers: int) -> dict[str, Any]:
    root = np.array([0.0, 0.0, 0.0])
    layers = [
        np.array([LAYER_STEP_M * (i + 1), 0.0, 0.0])
        + rng.uniform(-CUBE_M / 2, CUBE_M / 2, (n_per_layer, 3))
        for i in range(n_layers)
    ]
    costs = [rng.uniform(0.0, 1.0, n_per_layer) for _ in range(n_layers)]
    return {"root": root, "layers": layers, "costs": costs}


def edge_list(inst: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, np.ndarray]:
    """(src, dst, weight, n_vertices, last-layer vertex ids); vertex ids follow the paper's S_T
    (root 0, then layer by layer). Edges out of unreachable nodes are kept: a general solver
    does not know they are unreachable."""
    pts = [inst["root"][None, :], *inst["layers"]]
    offsets = np.cumsum([0] + [len(p) for p in pts])
    src, dst, w = [], [], []
    for i in range(1, len(pts)):
        d = np.linalg.norm(pts[i - 1][:, None, :] - pts[i][None, :, :], axis=2)
        a, b = np.nonzero(d <= R_MAX_M)
        src.append(a + offsets[i - 1])
        dst.append(b + offsets[i])
        w.append(d[a, b] + LAMBDA * inst["costs"][i - 1][b])
    last = np.arange(offsets[-2], offsets[-1])
    return np.concatenate(src), np.concatenate(dst), np.concatenate(w), int(offsets[-1]), last


def sized_instance(rng: np.random.Generator, target_edges: int, n_layers: int) -> dict[str, Any]:
    """An instance whose edge count is close to ``target_edges`` (two rounds of rescaling n)."""
    n = max(2, int(np.sqrt(target_edges / max(n_layers - 1, 1))))
    for _ in range(3):
        inst = make_instance(rng, n, n_layers)
        m = len(edge_list(inst)[0])
        n = max(2, int(round(n * np.sqrt(target_edges / max(m, 1)))))
    return make_instance(rng, n, n_layers)


def _median_ms(fn: Callable[[], Any], repeats: int) -> tuple[float, Any]:
    out = None
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(1e3 * (time.perf_counter() - t0))
    return statistics.median(times), out


def _agree(a: float, b: float) -> bool:
    return abs(a - b) <= 1e-9 * max(1.0, abs(a))


def run_size(
    inst: dict[str, Any], repeats: int, max_bf_edges: float, libs: dict[str, Any]
) -> dict[str, Any]:
    from ..planner.dag import shortest_path

    src, dst, w, n_v, last = edge_list(inst)
    entry: dict[str, Any] = {
        "edges": int(len(src)),
        "vertices": n_v,
        "nodes_per_layer": len(inst["layers"][0]),
        "layers": len(inst["layers"]),
    }
    ours_ms, res = _median_ms(
        lambda: shortest_path(inst["root"], inst["layers"], inst["costs"], R_MAX_M, LAMBDA), repeats
    )
    entry["ours"] = {"solve_ms": round(ours_ms, 4), "cost": res.cost}
    methods: dict[str, Any] = {}
    all_agree = True
    sp = libs.get("scipy")
    if sp is not None:
        t0 = time.perf_counter()
        csr = sp.sparse.csr_matrix((w, (src, dst)), shape=(n_v, n_v))
        build_ms = 1e3 * (time.perf_counter() - t0)
        ms, dist = _median_ms(
            lambda: sp.sparse.csgraph.dijkstra(csr, directed=True, indices=0), repeats
        )
        cost = float(np.min(dist[last]))
        ok = _agree(cost, res.cost)
        all_agree &= ok

        def scipy_from_points() -> float:
            s_, d_, w_, n_, last_ = edge_list(inst)
            m = sp.sparse.csr_matrix((w_, (s_, d_)), shape=(n_, n_))
            return float(np.min(sp.sparse.csgraph.dijkstra(m, directed=True, indices=0)[last_]))

        e2e_ms, _ = _median_ms(scipy_from_points, repeats)
        methods["scipy_dijkstra"] = {
            "build_ms": round(build_ms, 3),
            "solve_ms": round(ms, 4),
            "cost": cost,
            "agrees": ok,
            "speedup": round(ms / ours_ms, 2),
            "from_points_ms": round(e2e_ms, 3),
            "speedup_from_points": round(e2e_ms / ours_ms, 2),
        }
    nx = libs.get("networkx")
    if nx is not None:
        t0 = time.perf_counter()
        g = nx.DiGraph()
        g.add_weighted_edges_from(zip(src.tolist(), dst.tolist(), w.tolist()))
        build_ms = 1e3 * (time.perf_counter() - t0)
        last_set = set(last.tolist())
        reps = max(1, min(repeats, 3)) if len(src) > 1e5 else repeats

        def nx_min(d: dict[int, float]) -> float:
            return min((v for k, v in d.items() if k in last_set), default=float("inf"))

        ms, d = _median_ms(lambda: nx.single_source_dijkstra_path_length(g, 0), reps)
        cost = nx_min(d)
        ok = _agree(cost, res.cost)
        all_agree &= ok
        methods["networkx_dijkstra"] = {
            "build_ms": round(build_ms, 3),
            "solve_ms": round(ms, 3),
            "cost": cost,
            "agrees": ok,
            "speedup": round(ms / ours_ms, 1),
        }
        if len(src) <= max_bf_edges:
            ms, d = _median_ms(lambda: nx.single_source_bellman_ford_path_length(g, 0), reps)
            cost = nx_min(d)
            ok = _agree(cost, res.cost)
            all_agree &= ok
            methods["networkx_bellman_ford"] = {
                "solve_ms": round(ms, 3),
                "cost": cost,
                "agrees": ok,
                "speedup": round(ms / ours_ms, 1),
            }
        del g
    entry["others"] = methods
    entry["all_agree"] = all_agree
    return entry


def main(args: argparse.Namespace) -> int:
    libs: dict[str, Any] = {}
    notes: list[str] = []
    try:
        import scipy.sparse
        import scipy.sparse.csgraph

        libs["scipy"] = scipy
    except ImportError:
        notes.append("scipy not installed: scipy.sparse.csgraph skipped (pip install -e '.[test]')")
    try:
        import networkx

        libs["networkx"] = networkx
    except ImportError:
        notes.append("networkx not installed: networkx skipped (pip install -e '.[test]')")
    for n in notes:
        print(f"darhp bench dag: {n}", file=sys.stderr)
    if args.layers < 1 or args.repeats < 1:
        print("darhp bench dag: --layers and --repeats must be >= 1", file=sys.stderr)
        return 2
    cpus = None if args.no_pin else pin_one_core()
    load_start = load_average()
    rng = np.random.default_rng(args.seed)
    targets = [int(e) for e in (args.edges or [1e3, 1e4, 1e5, 1e6])]

    # the paper's case: 8 viewpoints x 4 layers on 5 m view spheres around a walking actor
    from ..planner.dag import shortest_path

    az = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    ring = np.stack([5 * np.cos(az), 5 * np.sin(az), np.full(8, 2.0)], axis=1)
    root = np.array([-5.0, 0.0, 2.0])
    layers = [ring + np.array([1.3 * (i + 1), 0.0, 0.0]) for i in range(4)]
    costs = [rng.uniform(0, 1, 8) for _ in range(4)]
    for _ in range(20):  # warm caches
        shortest_path(root, layers, costs, 6.0, LAMBDA)
    times = []
    for _ in range(1000):
        t0 = time.perf_counter()
        shortest_path(root, layers, costs, 6.0, LAMBDA)
        times.append(1e3 * (time.perf_counter() - t0))
    times.sort()
    paper_case = {
        "nodes": "8 x 4",
        "r_max_m": 6.0,
        "runs": len(times),
        "median_ms": round(statistics.median(times), 4),
        "p95_ms": round(times[int(0.95 * len(times))], 4),
    }

    sizes = []
    for target in targets:
        inst = sized_instance(rng, target, args.layers)
        entry = run_size(inst, args.repeats, args.max_bellman_ford_edges, libs)
        entry["target_edges"] = target
        sizes.append(entry)
    report = {
        "benchmark": "dag",
        "lambda": LAMBDA,
        "r_max_m": R_MAX_M,
        "cpus": cpus,
        "loadavg_start": load_start,
        "loadavg_end": load_average(),
        "notes": notes,
        "paper_case": paper_case,
        "sizes": sizes,
        "all_agree": all(s["all_agree"] for s in sizes),
    }
    print(json.dumps(report, indent=2))
    return 0 if report["all_agree"] else 1
