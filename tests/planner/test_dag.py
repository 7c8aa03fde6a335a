"""planner.dag: layered DAG search against brute-force enumeration."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from darhp.planner.dag import shortest_path
from darhp.planner.errors import InputError, NoFeasiblePath


def brute_force(root, layers, costs, r_max, weight):
    """Minimum cost over every sequence (one node per layer) and the set of optimal sequences.

    Feasibility uses the same squared-distance test as the DP (documented in planner.dag) so
    that lattice instances with edges of length exactly r_max are decided identically.
    """
    best = np.inf
    best_seqs = []
    for seq in itertools.product(*(range(len(p)) for p in layers)):
        prev = np.asarray(root, float)
        total = 0.0
        ok = True
        for i, j in enumerate(seq):
            q = layers[i][j]
            d2 = float(np.sum((prev - q) ** 2))
            if d2 > r_max**2:
                ok = False
                break
            total += np.sqrt(d2) + weight * costs[i][j]
            prev = q
        if not ok:
            continue
        if total < best - 1e-12:
            best, best_seqs = total, [seq]
        elif abs(total - best) <= 1e-12:
            best_seqs.append(seq)
    return best, best_seqs


def path_cost(root, layers, costs, weight, seq):
    pts = [np.asarray(root, float)] + [layers[i][j] for i, j in enumerate(seq)]
    return sum(np.linalg.norm(pts[i + 1] - pts[i]) for i in range(len(seq))) + weight * sum(
        costs[i][j] for i, j in enumerate(seq)
    )


def random_instance(rng, n_layers, max_nodes, spread):
    root = rng.uniform(-1, 1, 3)
    layers, costs = [], []
    centre = root.copy()
    for _ in range(n_layers):
        centre = centre + rng.normal(0, 1.5, 3)
        n = int(rng.integers(1, max_nodes + 1))
        layers.append(centre + rng.uniform(-spread, spread, (n, 3)))
        costs.append(rng.uniform(0, 1, n))
    return root, layers, costs


def test_matches_brute_force_on_random_instances():
    rng = np.random.default_rng(1234)
    n_feasible = n_infeasible = 0
    for _ in range(300):
        n_layers = int(rng.integers(1, 5))
        root, layers, costs = random_instance(rng, n_layers, 5, 2.0)
        r_max = float(rng.uniform(1.0, 6.0))
        weight = float(rng.choice([0.0, 0.5, 20.0]))
        best, seqs = brute_force(root, layers, costs, r_max, weight)
        if not np.isfinite(best):
            n_infeasible += 1
            with pytest.raises(NoFeasiblePath, match="layer"):
                shortest_path(root, layers, costs, r_max, weight)
            continue
        n_feasible += 1
        res = shortest_path(root, layers, costs, r_max, weight)
        # 1e-9: both sum the same few float64 terms in different orders.
        assert res.cost == pytest.approx(best, abs=1e-9)
        assert res.indices in seqs
        assert path_cost(root, layers, costs, weight, res.indices) == pytest.approx(
            res.cost, abs=1e-9
        )
        np.testing.assert_array_equal(
            res.points, np.stack([layers[i][j] for i, j in enumerate(res.indices)])
        )
        assert len(res.indices) == len(layers)
    # the generator must really exercise both outcomes
    assert n_feasible > 100 and n_infeasible > 20


def test_ties_on_a_lattice_are_optimal_and_deterministic():
    """Integer lattice points: many equal-cost paths and edges of length exactly r_max."""
    rng = np.random.default_rng(7)
    for _ in range(100):
        root = np.zeros(3)
        layers = [rng.integers(-2, 3, (int(rng.integers(1, 6)), 3)).astype(float) for _ in range(3)]
        costs = [rng.integers(0, 2, len(p)).astype(float) for p in layers]
        r_max = float(rng.integers(1, 4))
        best, seqs = brute_force(root, layers, costs, r_max, 1.0)
        if not np.isfinite(best):
            with pytest.raises(NoFeasiblePath):
                shortest_path(root, layers, costs, r_max, 1.0)
            continue
        res = shortest_path(root, layers, costs, r_max, 1.0)
        assert res.cost == pytest.approx(best, abs=1e-9)
        assert res.indices in seqs
        assert shortest_path(root, layers, costs, r_max, 1.0).indices == res.indices


def test_edge_of_length_exactly_r_max_exists():
    res = shortest_path(np.zeros(3), [np.array([[3.0, 4.0, 0.0]])], [np.zeros(1)], 5.0, 1.0)
    assert res.cost == 5.0 and res.indices == (0,)
    with pytest.raises(NoFeasiblePath, match="layer 1 of 1 is unreachable"):
        shortest_path(np.zeros(3), [np.array([[3.0, 4.0, 0.0]])], [np.zeros(1)], 4.999, 1.0)


def test_detectability_weight_trades_against_distance():
    # near node costs 1, far node (2 m further) costs 0: lambda decides
    layer = np.array([[1.0, 0, 0], [3.0, 0, 0]])
    cost = np.array([1.0, 0.0])
    assert shortest_path(np.zeros(3), [layer], [cost], 10.0, 1.0).indices == (0,)
    assert shortest_path(np.zeros(3), [layer], [cost], 10.0, 3.0).indices == (1,)


def test_unreachable_nodes_are_pruned_not_used():
    # layer 1: node 0 reachable, node 1 far away (unreachable) but would be a perfect bridge
    layers = [np.array([[1.0, 0, 0], [50.0, 0, 0]]), np.array([[2.0, 0, 0], [51.0, 0, 0]])]
    costs = [np.array([0.0, 0.0]), np.array([5.0, 0.0])]
    res = shortest_path(np.zeros(3), layers, costs, 2.0, 1.0)
    assert res.indices == (0, 0)
    assert res.reachable_counts == (1, 1)
    assert res.cost == pytest.approx(2.0 + 5.0)


def test_error_names_the_layer_that_became_unreachable():
    layers = [np.array([[1.0, 0, 0]]), np.array([[2.0, 0, 0]]), np.array([[10.0, 0, 0]])]
    costs = [np.zeros(1)] * 3
    with pytest.raises(NoFeasiblePath, match=r"layer 3 of 3 is unreachable.*8\.000 m"):
        shortest_path(np.zeros(3), layers, costs, 2.0, 1.0)
    with pytest.raises(NoFeasiblePath, match="layer 2 of 2 has no candidate"):
        shortest_path(
            np.zeros(3), [np.ones((1, 3)), np.zeros((0, 3))], [np.zeros(1), np.zeros(0)], 2.0, 1.0
        )


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"root": np.zeros(2)}, r"root has shape \(2,\)"),
        ({"root": np.array([0.0, np.nan, 0.0])}, "root contains NaN"),
        ({"layers": []}, "layers is empty"),
        ({"layers": [np.zeros((2, 2))]}, r"layers\[0\] has shape \(2, 2\)"),
        ({"layers": [np.array([[0.0, 0.0, np.inf], [0, 0, 0]])]}, r"layers\[0\] contains NaN"),
        ({"node_costs": [np.zeros(3)]}, r"node_costs\[0\] has shape \(3,\)"),
        ({"node_costs": [np.array([0.0, -1.0])]}, "negative"),
        ({"node_costs": [np.array([0.0, np.nan])]}, r"node_costs\[0\] contains NaN"),
        ({"node_costs": []}, "one per layer"),
        ({"r_max": 0.0}, "r_max must be a positive"),
        ({"r_max": float("nan")}, "r_max must be a positive"),
        ({"weight": -1.0}, "weight must be finite and >= 0"),
    ],
)
def test_input_validation(kwargs, match):
    args = {
        "root": np.zeros(3),
        "layers": [np.array([[1.0, 0, 0], [0, 1.0, 0]])],
        "node_costs": [np.array([0.0, 1.0])],
        "r_max": 2.0,
        "weight": 1.0,
    }
    args.update(kwargs)
    with pytest.raises(InputError, match=match):
        shortest_path(**args)


def test_paper_sized_instance():
    """8 viewpoints x 4 layers on view spheres of radius 5 m around a moving actor."""
    rng = np.random.default_rng(3)
    az = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    ring = np.stack([5 * np.cos(az), 5 * np.sin(az), np.full(8, 2.0)], axis=1)
    layers = [ring + np.array([1.5 * (i + 1), 0.0, 0.0]) for i in range(4)]
    costs = [rng.uniform(0, 1, 8) for _ in range(4)]
    root = np.array([-5.0, 0.0, 2.0])
    best, seqs = brute_force(root, layers, costs, 6.0, 20.0)
    res = shortest_path(root, layers, costs, 6.0, 20.0)
    assert res.cost == pytest.approx(best, abs=1e-9) and res.indices in seqs
    assert not res.points.flags.writeable


def test_agrees_with_scipy_and_networkx_on_a_larger_graph():
    """Independent references beyond brute-force sizes (the bench's graph builder)."""
    pytest.importorskip("scipy")
    pytest.importorskip("networkx")
    import networkx
    import scipy

    from darhp.bench.dag import make_instance, run_size

    inst = make_instance(np.random.default_rng(11), 40, 4)
    entry = run_size(inst, 1, 1e5, {"scipy": scipy, "networkx": networkx})
    assert entry["all_agree"]
    assert set(entry["others"]) == {"scipy_dijkstra", "networkx_dijkstra", "networkx_bellman_ford"}
    assert entry["edges"] > 1000


def brute_force_masked(root, layers, costs, r_max, weight, masks):
    """As ``brute_force``, with edge (prev j -> node k of layer i) allowed only where
    ``masks[i][j, k]`` (the root is row 0 of masks[0])."""
    best = np.inf
    best_seqs = []
    for seq in itertools.product(*(range(len(p)) for p in layers)):
        prev = np.asarray(root, float)
        prev_j = 0
        total = 0.0
        ok = True
        for i, j in enumerate(seq):
            q = layers[i][j]
            d2 = float(np.sum((prev - q) ** 2))
            if d2 > r_max**2 or not masks[i][prev_j, j]:
                ok = False
                break
            total += np.sqrt(d2) + weight * costs[i][j]
            prev, prev_j = q, j
        if not ok:
            continue
        if total < best - 1e-12:
            best, best_seqs = total, [seq]
        elif abs(total - best) <= 1e-12:
            best_seqs.append(seq)
    return best, best_seqs


def test_edge_masks_match_brute_force_on_random_instances():
    rng = np.random.default_rng(4321)
    n_feasible = n_infeasible = n_changed = 0
    for _ in range(300):
        n_layers = int(rng.integers(1, 5))
        root, layers, costs = random_instance(rng, n_layers, 5, 2.0)
        r_max = float(rng.uniform(2.0, 8.0))
        weight = float(rng.choice([0.0, 0.5, 20.0]))
        sizes = [1] + [len(p) for p in layers]
        keep = float(rng.uniform(0.3, 1.0))
        masks = [rng.random((sizes[i], sizes[i + 1])) < keep for i in range(n_layers)]
        best, seqs = brute_force_masked(root, layers, costs, r_max, weight, masks)
        unmasked, _ = brute_force(root, layers, costs, r_max, weight)
        n_changed += int(best != unmasked)
        if not np.isfinite(best):
            n_infeasible += 1
            with pytest.raises(NoFeasiblePath, match="layer"):
                shortest_path(root, layers, costs, r_max, weight, edge_mask=masks)
            continue
        n_feasible += 1
        res = shortest_path(root, layers, costs, r_max, weight, edge_mask=masks)
        assert res.cost == pytest.approx(best, abs=1e-9)  # same few float64 terms, other order
        assert res.indices in seqs
        # the chosen path uses allowed edges only
        prev_j = 0
        for i, j in enumerate(res.indices):
            assert masks[i][prev_j, j]
            prev_j = j
    assert n_feasible > 50 and n_infeasible > 20 and n_changed > 50  # both branches exercised


def test_all_true_mask_is_the_unmasked_search_and_masked_out_layer_is_named():
    rng = np.random.default_rng(7)
    root, layers, costs = random_instance(rng, 4, 6, 1.0)
    sizes = [1] + [len(p) for p in layers]
    full = [np.ones((sizes[i], sizes[i + 1]), bool) for i in range(4)]
    a = shortest_path(root, layers, costs, 50.0, 1.0)
    b = shortest_path(root, layers, costs, 50.0, 1.0, edge_mask=full)
    assert a.indices == b.indices and a.cost == b.cost
    blocked = [m.copy() for m in full]
    blocked[2][:] = False  # nothing enters layer 3
    with pytest.raises(NoFeasiblePath, match="layer 3 of 4 .* masked out"):
        shortest_path(root, layers, costs, 50.0, 1.0, edge_mask=blocked)


def test_edge_mask_validation():
    root = np.zeros(3)
    layers = [np.ones((2, 3)), np.ones((3, 3))]
    costs = [np.zeros(2), np.zeros(3)]
    with pytest.raises(InputError, match="one per layer"):
        shortest_path(root, layers, costs, 5.0, 1.0, edge_mask=[np.ones((1, 2), bool)])
    with pytest.raises(InputError, match=r"edge_mask\[1\] has shape \(3, 2\); expected \(2, 3\)"):
        shortest_path(
            root, layers, costs, 5.0, 1.0, edge_mask=[np.ones((1, 2), bool), np.ones((3, 2), bool)]
        )
    with pytest.raises(InputError, match="dtype"):
        shortest_path(
            root, layers, costs, 5.0, 1.0, edge_mask=[np.ones((1, 2)), np.ones((2, 3), bool)]
        )


def test_compiled_search_is_bit_identical_to_the_numpy_relaxation():
    """The compiled loop (``planner._stage_kernels``) against the numpy relaxation it replaced
    (``dag._relax``): the same indices, the same cost to the last bit, the same reachable
    counts, with and without masks, on lattices full of ties and on random instances; where
    the numpy one raises, the compiled one raises the same message."""
    from darhp.planner.dag import _relax

    rng = np.random.default_rng(99)
    n_same = n_fail = 0
    for trial in range(400):
        n_layers = int(rng.integers(1, 6))
        if trial % 4 == 0:  # a lattice: many equal-cost paths, the tie-breaks decide
            root = np.zeros(3)
            layers = [
                np.column_stack([np.full(4, i + 1.0), np.arange(4.0) - 1.5, np.zeros(4)])
                for i in range(n_layers)
            ]
            costs = [np.zeros(4) for _ in range(n_layers)]
        else:
            root, layers, costs = random_instance(rng, n_layers, 7, 2.0)
        r_max = float(rng.uniform(1.5, 8.0))
        weight = float(rng.choice([0.0, 0.5, 20.0]))
        masks = None
        if trial % 2:
            sizes = [1] + [len(p) for p in layers]
            masks = [rng.random((sizes[i], sizes[i + 1])) < 0.7 for i in range(n_layers)]
        try:
            ref = _relax(root, layers, costs, r_max, weight, masks)
        except NoFeasiblePath as exc:
            n_fail += 1
            with pytest.raises(NoFeasiblePath) as got:
                shortest_path(root, layers, costs, r_max, weight, edge_mask=masks)
            assert str(got.value) == str(exc)
            continue
        res = shortest_path(root, layers, costs, r_max, weight, edge_mask=masks)
        assert res.indices == ref.indices
        assert res.cost == ref.cost  # bit-identical: the same sums in the same order
        assert res.reachable_counts == ref.reachable_counts
        np.testing.assert_array_equal(res.points, ref.points)
        n_same += 1
    assert n_same > 150 and n_fail > 30


def test_stacked_search_equals_the_checked_one_and_defers_its_failures():
    """``shortest_path_stacked`` (the planner's call on layers it keeps stacked) gives
    ``shortest_path``'s result bit for bit on random layered graphs with and without masks,
    and None where ``shortest_path`` raises (unreachable layer, bad values)."""
    import itertools as it

    from darhp.planner.dag import shortest_path_stacked

    rng = np.random.default_rng(5)
    n_none = n_ok = 0
    for trial in range(120):
        sizes = rng.integers(1, 9, int(rng.integers(1, 6)))
        root = rng.normal(0, 2, 3)
        layers = [rng.normal(0, 4, (int(n), 3)) for n in sizes]
        costs = [rng.uniform(0, 1, int(n)) for n in sizes]
        if trial % 10 == 0:
            costs[0][0] = -1.0  # a bad value
        masks = None
        if trial % 2:
            prev = [1, *sizes[:-1].tolist()]
            masks = [rng.random((int(a), int(b))) < 0.7 for a, b in zip(prev, sizes)]
        r_max = float(rng.choice([4.0, 8.0, 30.0]))
        w = float(rng.choice([0.0, 1.0, 7.5]))
        offsets = np.array([0, *it.accumulate(int(n) for n in sizes)], np.int64)
        flat_masks = None if masks is None else np.concatenate([m.ravel() for m in masks])
        m_off = (
            None
            if masks is None
            else np.array([0, *it.accumulate(m.size for m in masks)], np.int64)
        )
        got = shortest_path_stacked(
            root.copy(), np.concatenate(layers), offsets, np.concatenate(costs), flat_masks,
            m_off, r_max, w,
        )  # fmt: skip
        try:
            want = shortest_path(root, layers, costs, r_max, w, masks)
        except (NoFeasiblePath, InputError):
            assert got is None
            n_none += 1
            continue
        assert got is not None
        assert got.indices == want.indices and got.cost == want.cost
        assert got.reachable_counts == want.reachable_counts
        np.testing.assert_array_equal(got.points, want.points)
        n_ok += 1
    assert n_ok > 40 and n_none > 10
