"""The replan's detection cost (``detectability_costs``) and what lambda means: the range
cost against its formula, invariance to the scene's score scale (scenes whose scores
differ tenfold plan the same), and lambda as metres of travel for the worst-to-best view."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from darhp.planner.dag import shortest_path
from darhp.planner.detectability import DetectabilityParams, detectability_cost, detectability_costs
from darhp.planner.viewsphere import ViewSphereParams, view_sphere

RANGE = DetectabilityParams(cost="range")
INVERSE = DetectabilityParams(cost="inverse")


def _random_scores(rng, n_steps=4, m=8, scale=1.0):
    out = []
    for _ in range(n_steps):
        s = rng.uniform(0.5, 3.0, m) * scale
        s[rng.random(m) < 0.15] = 0.0  # hidden
        s[rng.random(m) < 0.15] = np.nan  # not scored
        out.append(s)
    return out


@pytest.mark.parametrize("seed", range(5))
def test_range_cost_equals_its_formula(seed):
    rng = np.random.default_rng(seed)
    scores = _random_scores(rng)
    vis = [v for s in scores for v in s if np.isfinite(v) and v > 0]
    best, worst = max(vis), min(vis)
    span = max(best - worst, RANGE.cost_span_floor_fraction * best)
    got = detectability_costs(scores, RANGE)
    for s, c in zip(scores, got):
        for v, cv in zip(s, c):
            want = (best - v) / span if np.isfinite(v) and v > 0 else RANGE.hidden_cost_factor
            assert cv == pytest.approx(want, abs=1e-12)
    inv = detectability_costs(scores, INVERSE)
    for s, c in zip(scores, inv):
        assert np.array_equal(c, detectability_cost(np.nan_to_num(s, nan=0.0)))


def test_range_cost_of_a_flat_replan_is_not_stretched_and_all_hidden_is_hidden():
    flat = [np.array([2.0, 2.05, 2.1])]
    c = detectability_costs(flat, RANGE)[0]
    assert c.max() == pytest.approx(0.1 / (0.25 * 2.1))  # the floor, not 1
    assert np.all(
        detectability_costs([np.zeros(3), np.full(2, np.nan)], RANGE)[0] == RANGE.hidden_cost_factor
    )


def _ring_layers(n_steps=4, walk=(1.3, 0.0, 0.0)):
    vs = ViewSphereParams()
    return [
        view_sphere(np.array([walk[0] * (i + 1), walk[1] * (i + 1), 0.9]), vs)
        for i in range(n_steps)
    ]


def test_scenes_whose_scores_differ_tenfold_plan_the_same_with_the_range_cost():
    """Same geometry, scores x 1 and x 10 (e.g. a low-contrast and a high-contrast scene
    with the same ranking): the range cost plans identically in every instance; the
    paper's 1 / (1 + R) does not, because its spread (what lambda buys) shrinks as the
    scores grow."""
    rng = np.random.default_rng(7)
    layers = _ring_layers()
    root = layers[0][4] + np.array([-1.3, 0.0, 0.0])
    differ_inverse = 0
    for _ in range(60):
        s = _random_scores(rng, len(layers), len(layers[0]))
        s10 = [10.0 * x for x in s]
        lam = float(rng.choice([2.0, 4.0, 8.0]))
        a = shortest_path(root, layers, detectability_costs(s, RANGE), 5.0, lam)
        b = shortest_path(root, layers, detectability_costs(s10, RANGE), 5.0, lam)
        assert np.array_equal(a.indices, b.indices) and a.cost == pytest.approx(b.cost)
        inv_lam = 20.0
        ia = shortest_path(root, layers, detectability_costs(s, INVERSE), 5.0, inv_lam)
        ib = shortest_path(root, layers, detectability_costs(s10, INVERSE), 5.0, inv_lam)
        differ_inverse += not np.array_equal(ia.indices, ib.indices)
    assert differ_inverse >= 10


@pytest.mark.parametrize("scale", [0.3, 3.0])
def test_lambda_is_the_travel_worth_the_worst_to_best_view(scale):
    """One step, two candidates: the worst view A straight ahead and the best view B
    ``extra`` metres further. The planner takes B exactly when extra < lambda, whatever
    the scores' scale."""
    root = np.zeros(3)
    lam = 4.0
    for extra in (3.5, 3.99, 4.01, 4.5):
        layer = [np.array([[2.0, 0.0, 0.0], [0.0, 2.0 + extra, 0.0]])]
        scores = [np.array([1.0, 2.0]) * scale]  # span 1 >= floor 0.25 x 2
        costs = detectability_costs(
            scores, dataclasses.replace(RANGE, cost_span_floor_fraction=0.25)
        )
        res = shortest_path(root, layer, costs, 20.0, lam)
        assert int(res.indices[0]) == (1 if extra < lam else 0)


def test_range_costs_equal_the_per_step_code_they_replaced():
    """All steps at once, then a view per step: the same costs, to the bit, as the per-step
    loop it replaced, including steps with nothing visible, inf scores and empty steps."""

    def per_step(scores, params):
        arrs = [np.asarray(s, dtype=np.float64).reshape(-1) for s in scores]
        vis = [np.isfinite(a) & (a > 0) for a in arrs]
        vals = np.concatenate([a[v] for a, v in zip(arrs, vis)])
        if vals.size == 0:
            return [np.full(a.shape, params.hidden_cost_factor) for a in arrs]
        best, worst = float(vals.max()), float(vals.min())
        span = max(best - worst, params.cost_span_floor_fraction * best)
        out = []
        for a, v in zip(arrs, vis):
            c = np.full(a.shape, params.hidden_cost_factor)
            c[v] = np.clip((best - a[v]) / span, 0.0, 1.0)
            out.append(c)
        return out

    rng = np.random.default_rng(12)
    for trial in range(200):
        scores = _random_scores(rng, n_steps=int(rng.integers(1, 6)), m=int(rng.integers(0, 9)))
        if trial % 10 == 0:
            scores = [np.where(np.isnan(s), np.nan, 0.0) for s in scores]  # nothing visible
        if trial % 7 == 0 and len(scores[0]):
            scores[0][0] = np.inf
        got = detectability_costs(scores, RANGE)
        ref = per_step(scores, RANGE)
        assert len(got) == len(ref)
        for g, r in zip(got, ref):
            np.testing.assert_array_equal(g, r)
