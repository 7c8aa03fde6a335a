"""planner.rhp's compiled helpers (reach, clearance masks, blocked steps, the window's
geometry) against the numpy code they replaced, on random layered graphs around a real
clearance field and random fits.

The references below are the numpy versions the planner ran before the compiled kernels of
``planner._stage_kernels``: the same squared distances (x, y, z summed in that order), the
same comparisons, so the masks and counts must be equal, not close.
"""

from __future__ import annotations

import math

import numpy as np

from darhp.planner.clearance import (
    build_clearance_field,
    pairs_clear,
    points_clear,
    segments_clear,
)
from darhp.planner.rhp import _count_blocked_steps, _edge_masks, _reach_sq, _reachable


def _sq_dists(a, b):
    d = a[:, None, :] - b[None, :, :]
    return np.einsum("ijk,ijk->ij", d, d)


def reachable_ref(root, layers, r_m, edge_mask=None):
    r2 = _reach_sq(r_m)
    prev = np.asarray(root, dtype=np.float64)[None, :]
    rows = np.zeros(1, np.int64)
    out = []
    for i, layer in enumerate(layers):
        if len(prev) == 0 or len(layer) == 0:
            mask = np.zeros(len(layer), bool)
        else:
            ok = _sq_dists(prev, layer) <= r2
            if edge_mask is not None:
                ok &= edge_mask[i][rows]
            mask = np.any(ok, axis=0)
        out.append(mask)
        rows = np.flatnonzero(mask)
        prev = layer[mask]
    return out


def edge_masks_ref(field, clearance_m, root, layers, r_m=math.inf):
    sizes = [len(layer) for layer in layers]
    ok_all = (
        points_clear(field, np.concatenate(layers), clearance_m)
        if sum(sizes)
        else np.zeros(0, bool)
    )
    node_ok = list(np.split(ok_all, np.cumsum(sizes)[:-1]))
    masks = []
    prev = np.asarray(root, dtype=np.float64)[None, :]
    prev_ok = np.ones(1, bool)
    r2 = _reach_sq(r_m)
    for i, layer in enumerate(layers):
        m = np.zeros((len(prev), len(layer)), bool)
        if prev_ok.any() and node_ok[i].any():
            j, k = np.nonzero(
                prev_ok[:, None] & node_ok[i][None, :] & (_sq_dists(prev, layer) <= r2)
            )
            if i == 0 and len(k):
                m[0, k] = segments_clear(
                    field, prev[:1], layer[k], clearance_m, skip_blocked_start=True
                )[0]
            elif len(k):
                m[j, k] = pairs_clear(field, prev[j], layer[k], clearance_m)
        masks.append(m)
        prev, prev_ok = layer, node_ok[i]
    return masks, node_ok


def count_blocked_ref(root, layers, masks, node_ok, r_m):
    r2 = r_m * r_m
    n = 0
    prev = np.asarray(root, dtype=np.float64)[None, :]
    prev_ok = np.ones(1, bool)
    for layer, m, ok in zip(layers, masks, node_ok):
        within = (_sq_dists(prev, layer) <= r2) & prev_ok[:, None] & ok[None, :]
        n += int(np.count_nonzero(within & ~m))
        prev, prev_ok = layer, ok
    return n


def _scene(rng):
    """A ground and a few random blocks, as points, and its clearance field."""
    gx, gy = np.meshgrid(np.arange(-12, 12, 0.3), np.arange(-12, 12, 0.3))
    parts = [np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])]
    for _ in range(4):
        c = rng.uniform(-8, 8, 2)
        h = rng.uniform(1.0, 5.0)
        bx, by, bz = np.meshgrid(
            np.arange(-1.0, 1.0, 0.25), np.arange(-1.0, 1.0, 0.25), np.arange(0.0, h, 0.25)
        )
        parts.append(np.column_stack([bx.ravel() + c[0], by.ravel() + c[1], bz.ravel()]))
    return build_clearance_field(np.concatenate(parts), voxel_m=0.25)


def test_graph_helpers_equal_the_numpy_code_they_replaced():
    rng = np.random.default_rng(2024)
    field = _scene(rng)
    n_blocked_nodes = n_blocked_steps = n_unreached = 0
    for trial in range(60):
        n_layers = int(rng.integers(1, 6))
        root = np.array([*rng.uniform(-6, 6, 2), rng.uniform(0.5, 4.0)])
        layers = []
        centre = root.copy()
        for _ in range(n_layers):
            centre = centre + np.array([*rng.normal(0, 2.0, 2), rng.normal(0, 0.5)])
            n = int(rng.integers(0 if trial % 7 == 0 else 1, 10))
            layers.append(centre + rng.uniform(-3, 3, (n, 3)) * np.array([1.0, 1.0, 0.5]))
        r_m = float(rng.choice([2.5, 5.0, 7.5, math.inf]))
        clearance = float(rng.choice([0.5, 1.0]))

        masks, node_ok = _edge_masks(field, clearance, root, layers, r_m)
        ref_masks, ref_ok = edge_masks_ref(field, clearance, root, layers, r_m)
        assert len(masks) == len(ref_masks) and len(node_ok) == len(ref_ok)
        for m, rm in zip(masks, ref_masks):
            assert m.dtype == np.bool_ and m.shape == rm.shape
            np.testing.assert_array_equal(m, rm)
        for ok, rok in zip(node_ok, ref_ok):
            np.testing.assert_array_equal(ok, rok)

        for mask_arg in (None, masks):
            got = _reachable(root, layers, r_m, mask_arg)
            ref = reachable_ref(root, layers, r_m, mask_arg)
            for g, rf in zip(got, ref):
                np.testing.assert_array_equal(g, rf)
            n_unreached += sum(int((~g).sum()) for g in got)

        r_used = 5.0 if math.isinf(r_m) else r_m
        blocked = _count_blocked_steps(root, layers, masks, node_ok, r_used)
        assert blocked == count_blocked_ref(root, layers, masks, node_ok, r_used)
        n_blocked_steps += blocked
        n_blocked_nodes += sum(int((~ok).sum()) for ok in node_ok)
    # the blocks, the ground and the reach all removed something
    assert n_blocked_nodes > 20 and n_blocked_steps > 20 and n_unreached > 20


def test_window_geometry_equals_the_numpy_code_it_replaced():
    """The replan's knots, predicted origins and centres and the view spheres in one
    compiled pass: bit for bit ``np.arange`` knots, ``MotionFit.position_at`` and
    ``view_spheres_at`` (simple rings), on random fits and sphere settings."""
    from darhp.planner import _stage_kernels as sk
    from darhp.planner.prediction import MotionFit
    from darhp.planner.viewsphere import ViewSphereParams, _rings, view_spheres_at

    rng = np.random.default_rng(31)
    for _ in range(100):
        fit = MotionFit(
            t_ref_s=float(rng.uniform(0, 1e4)),
            p_ref_enu_m=rng.normal(0, 50, 3),
            v_enu_m_s=rng.normal(0, 2, 3),
            q_wxyz=np.array([1.0, 0.0, 0.0, 0.0]),
            n_used=10,
            n_outliers=0,
            n_duplicates=0,
            n_out_of_order=0,
            stale=False,
            age_s=0.0,
        )
        now = fit.t_ref_s + float(rng.uniform(0, 0.5))
        n_steps = int(rng.integers(1, 9))
        horizon = float(rng.uniform(1.0, 8.0))
        vs = ViewSphereParams(
            n_azimuth=int(rng.integers(1, 33)),
            elevations_deg=tuple(float(e) for e in rng.uniform(-30, 60, int(rng.integers(1, 3)))),
            azimuth_offset_deg=float(rng.uniform(0, 360)),
            min_altitude_m=-1e3,
            target_height_m=float(rng.uniform(0, 2)),
        )
        ring, _, _ = _rings(vs)
        times, feet, centres, spheres, z_min = sk.window_geometry(
            fit.p_ref_enu_m,
            fit.v_enu_m_s,
            fit.t_ref_s,
            now,
            n_steps,
            horizon,
            vs.target_height_m,
            ring,
        )
        ref_times = now + np.arange(n_steps + 1, dtype=np.float64) * (horizon / n_steps)
        np.testing.assert_array_equal(times, ref_times)
        ref_feet = fit.position_at(ref_times[1:])
        np.testing.assert_array_equal(feet, ref_feet)
        ref_centres = ref_feet + np.array([0.0, 0.0, vs.target_height_m])
        np.testing.assert_array_equal(centres, ref_centres)
        assert z_min == ref_centres[:, 2].min()
        for got, ref in zip(spheres, view_spheres_at(ref_centres, vs)):
            np.testing.assert_array_equal(got, ref)


def test_consistency_costs_equal_the_numpy_code_they_replaced():
    """The consistency term of the node costs in one compiled pass against the numpy loop
    it replaced (``np.interp`` per axis, the offset's distance, times kappa), with step
    times before, between, on and after the previous plan's knots: the interpolated
    offsets bit for bit, the distances to rounding (numpy's einsum may fuse a
    multiply-add; the kernel sums x, y, z in plain order)."""
    from darhp.planner import _stage_kernels as sk

    rng = np.random.default_rng(47)
    for trial in range(200):
        k = int(rng.integers(1, 6))
        t_prev = np.cumsum(rng.uniform(0.2, 1.5, k)) + 100.0
        off_prev = rng.normal(0, 5, (k, 3))
        n_steps = int(rng.integers(1, 6))
        times = np.sort(rng.uniform(t_prev[0] - 1.0, t_prev[-1] + 1.0, n_steps))
        if trial % 3 == 0:  # exactly on the previous knots
            times = rng.choice(t_prev, n_steps)
        centres = rng.normal(0, 10, (n_steps, 3))
        layers = [c + rng.normal(0, 5, (int(rng.integers(0, 9)), 3)) for c in centres]
        kappa = float(rng.uniform(0, 2))
        ref = []
        for t, centre, layer in zip(times, centres, layers):
            want = np.array([np.interp(t, t_prev, off_prev[:, a]) for a in range(3)])
            dev = layer - centre - want
            ref.append(kappa * np.sqrt(np.einsum("ij,ij->i", dev, dev)))
        pts = np.concatenate(layers)
        offsets = np.array([0, *np.cumsum([len(layer) for layer in layers])], np.int64)
        got = sk.consistency_costs(t_prev, off_prev, times, centres, pts, offsets, kappa)
        np.testing.assert_allclose(got, np.concatenate(ref), rtol=1e-14, atol=1e-14)
        # the interpolation itself is np.interp's to the bit: a candidate at its centre (0)
        # costs |want|, which both sides sum in plain order here
        for t in times:
            w = [float(np.interp(t, t_prev, off_prev[:, a])) for a in range(3)]
            one = sk.consistency_costs(
                t_prev,
                off_prev,
                np.array([t]),
                np.zeros((1, 3)),
                np.zeros((1, 3)),
                np.array([0, 1], np.int64),
                1.0,
            )
            assert one[0] == math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])


def test_fused_edge_mask_kernel_equals_the_checked_queries_and_refuses_bad_points():
    """``_sk.edge_masks`` (one compiled call for the node, root and step queries) against the
    checked public queries it fuses (``_edge_masks_checked``), bit for bit, on random graphs;
    points the checked queries refuse make it return not-ok, and the planner's helper then
    raises their error."""
    import pytest

    from darhp.planner import _stage_kernels as sk
    from darhp.planner.clearance import MAX_COORD_M, kernel_args
    from darhp.planner.errors import InputError
    from darhp.planner.rhp import _edge_masks_checked, _edge_masks_flat, _stack

    rng = np.random.default_rng(77)
    field = _scene(rng)
    n_false = 0
    for _ in range(40):
        root = np.array([*rng.uniform(-6, 6, 2), rng.uniform(0.3, 4.0)])
        layers = [
            root + np.array([*rng.normal(0, 3.0, 2), 0.0]) + rng.uniform(-3, 3, (int(n), 3))
            for n in rng.integers(1, 10, int(rng.integers(1, 6)))
        ]
        stack = _stack(root, layers)
        r_m = float(rng.choice([3.0, 5.0, math.inf]))
        c = float(rng.choice([0.5, 1.0, 1.5]))
        ok, clear, node_ok, m_off = sk.edge_masks(
            *stack, _reach_sq(r_m), c, MAX_COORD_M, *kernel_args(field)
        )
        assert ok
        ref = _edge_masks_checked(field, c, stack, r_m)
        for got, want in zip((clear, node_ok, m_off), ref):
            assert got.dtype == want.dtype
            np.testing.assert_array_equal(got, want)
        n_false += int((~clear).sum())
    assert n_false > 20
    root = np.array([0.0, 0.0, 2.0])
    for bad in (np.nan, 2 * MAX_COORD_M):
        layer = np.array([[1.0, 1.0, 2.0], [bad, 0.0, 2.0]])
        stack = _stack(root, [layer])
        assert not sk.edge_masks(*stack, _reach_sq(5.0), 1.0, MAX_COORD_M, *kernel_args(field))[0]
        with pytest.raises(InputError):
            _edge_masks_flat(field, 1.0, stack, 5.0)
    # an empty map: every node and step clear, through the checked queries
    empty = build_clearance_field(np.zeros((0, 3)), voxel_m=0.25)
    clear, node_ok, _ = _edge_masks_flat(empty, 1.0, _stack(root, [root + np.eye(3)]), 5.0)
    assert clear.all() and node_ok.all()


def test_replan_start_equals_the_fit_the_window_and_the_plan_start_apart():
    """``_sk.replan_start`` (a replan's start in one compiled call) against ``_fit``, then
    ``window_geometry`` on its fit and ``plan_start`` on a plan, bit for bit, on random noisy,
    disordered, stale and single-observation histories, with and without a plan (one knot:
    skipped, an infinite distance)."""
    import dataclasses

    from darhp.planner import _stage_kernels as sk
    from darhp.planner.geometry import Pose, StampedPose
    from darhp.planner.prediction import PredictionParams, _fit, _observations
    from darhp.planner.rhp import _NO_PLAN
    from darhp.planner.viewsphere import ViewSphereParams, _rings

    rng = np.random.default_rng(8)
    for trial in range(150):
        n = int(rng.integers(1, 40))
        stamps = np.sort(rng.uniform(0, 2.0, n)) + 100.0
        if trial % 4 == 0:
            stamps = rng.permutation(stamps)  # out of order
        if trial % 5 == 0 and n > 2:
            stamps[1] = stamps[0]  # a duplicate
        v = rng.normal(0, 2, 3) * (0.0 if trial % 7 == 0 else 1.0)  # some at rest
        hist = [
            StampedPose(
                float(s),
                Pose.from_xyz_yaw(
                    v * (s - 100.0) + rng.normal(0, 0.05, 3), float(rng.uniform(-3, 3))
                ),
            )
            for s in stamps
        ]
        params = dataclasses.replace(
            PredictionParams(), fit_vertical=bool(trial % 2), max_speed_m_s=float(rng.uniform(1, 6))
        )
        now = float(stamps.max() + rng.choice([0.05, 0.5, 3.0]))  # 3 s: stale
        vs = ViewSphereParams(n_azimuth=int(rng.integers(1, 17)))
        ring, _, _ = _rings(vs)
        n_steps, horizon = int(rng.integers(1, 9)), float(rng.uniform(1, 8))
        if trial % 3:
            knots = np.cumsum(np.r_[now - 1.0, rng.uniform(0.2, 1.5, 4)])
            coeffs = rng.normal(0, 1, (4, 6, 3))
            yaw_t = np.linspace(knots[0], knots[-1], 9)
            plan = (knots, coeffs, yaw_t, rng.normal(0, 3, 9))
        else:
            plan = _NO_PLAN
        veh = rng.normal(0, 5, 3)
        obs = _observations(hist, params, now)
        got = sk.replan_start(
            *obs.kernel_args(params),
            params.min_speed_m_s,
            *obs.newest.pose.q_wxyz.tolist(),
            now,
            n_steps,
            horizon,
            vs.target_height_m,
            ring,
            *plan,
            now,
            *veh.tolist(),
        )
        p_ref, v_fit, q, n_out, times, feet, centres, spheres, z_min = got[:9]
        pva, dist, yaw, unscored = got[9:]
        ref = _fit(hist, params, now)
        np.testing.assert_array_equal(p_ref, ref.p_ref_enu_m)
        np.testing.assert_array_equal(v_fit, ref.v_enu_m_s)
        np.testing.assert_array_equal(q, ref.q_wxyz)
        assert n_out == ref.n_outliers
        want = sk.window_geometry(
            ref.p_ref_enu_m,
            ref.v_enu_m_s,
            ref.t_ref_s,
            now,
            n_steps,
            horizon,
            vs.target_height_m,
            ring,
        )
        for g, w in zip((times, feet, centres, spheres), want[:4]):
            np.testing.assert_array_equal(g, w)
        assert z_min == want[4]
        if plan is _NO_PLAN:
            assert dist == math.inf
        else:
            w_pva, w_dist, w_yaw = sk.plan_start(*plan, now, *veh.tolist())
            np.testing.assert_array_equal(pva, w_pva)
            assert (dist, yaw) == (w_dist, w_yaw)
        assert unscored.shape == (2, n_steps, len(ring)) and np.isnan(unscored).all()


def test_plan_start_equals_the_plan_state_and_yaw_apart():
    """``_sk.plan_start`` (a replan's start on the current plan in one compiled call) against
    ``PolyTrajectory.state``, the distance from the vehicle and ``YawTrajectory.yaw``, bit for
    bit, at times before, on, between and after the knots, and for a one-sample yaw."""
    from darhp.planner import _stage_kernels as sk
    from darhp.planner.trajectory import PolyTrajectory
    from darhp.planner.yaw import YawTrajectory

    rng = np.random.default_rng(21)
    for trial in range(200):
        n_seg = int(rng.integers(1, 6))
        knots = np.cumsum(np.r_[rng.uniform(0, 10), rng.uniform(0.2, 1.5, n_seg)])
        traj = PolyTrajectory(times=knots, coefficients=rng.normal(0, 1, (n_seg, 6, 3)))
        m = 1 if trial % 10 == 0 else int(rng.integers(2, 30))
        yt = np.sort(rng.uniform(knots[0], knots[-1], m))
        yt = yt if len(np.unique(yt)) == m else np.arange(m) * 0.1 + knots[0]
        yaw = YawTrajectory(times=yt, yaw_rad=rng.normal(0, 3, m), bearing_rad=np.zeros(m))
        choices = [
            knots[0] - 1.0,  # before the plan
            knots[int(rng.integers(len(knots)))],  # on a knot
            yt[int(rng.integers(m))],  # on a yaw sample
            rng.uniform(knots[0], knots[-1] + 1.0),  # between, or after the end
        ]
        t = float(choices[trial % 4])
        veh = rng.normal(0, 5, 3)
        pva, dist, y = sk.plan_start(
            traj.times, traj.coefficients, yaw.times, yaw.yaw_rad, t, *veh.tolist()
        )
        p, v, a = traj.state(t)
        for got, want in zip(pva, (p, v, a)):
            np.testing.assert_array_equal(got, want)
        dx, dy, dz = (p - veh).tolist()
        assert dist == math.sqrt(dx * dx + dy * dy + dz * dz)
        assert y == yaw.yaw(t)
