"""Constant-velocity prediction and the accumulated prediction error."""

from __future__ import annotations

import numpy as np
import pytest

from darhp.planner.errors import InputError
from darhp.planner.geometry import Pose, StampedPose
from darhp.planner.prediction import (
    AccumulatedError,
    PredictionParams,
    fit_constant_velocity,
    predict_constant_velocity,
)

V = np.array([1.2, -0.5, 0.0])
P0 = np.array([3.0, 4.0, 0.0])


def track(stamps, v=V, p0=P0, yaw=0.3, noise=None):
    out = []
    for i, s in enumerate(stamps):
        p = p0 + v * s
        if noise is not None:
            p = p + noise[i]
        out.append(StampedPose(float(s), Pose.from_xyz_yaw(p, yaw)))
    return out


def test_noise_free_irregular_stamps_recover_velocity_exactly():
    stamps = np.array([0.0, 0.07, 0.21, 0.25, 0.4, 0.61, 0.66, 0.9])
    fit = fit_constant_velocity(track(stamps), PredictionParams())
    np.testing.assert_allclose(fit.v_enu_m_s, V, atol=1e-10)  # exact up to rounding
    np.testing.assert_allclose(fit.p_ref_enu_m, P0 + V * 0.9, atol=1e-10)
    times = np.array([1.0, 2.0, 3.0, 4.0])
    poses = predict_constant_velocity(track(stamps), times, PredictionParams())
    for t, pose in zip(times, poses):
        np.testing.assert_allclose(pose.p_enu_m, P0 + V * t, atol=1e-9)
        # moving: yaw is the heading of the velocity, not the observed yaw 0.3
        assert pose.yaw_rad == pytest.approx(np.arctan2(V[1], V[0]), abs=1e-9)
    assert fit.n_used == len(stamps) and fit.n_outliers == 0


def test_noisy_track_velocity_within_tolerance():
    # 10 Hz for 1 s (11 samples), sigma = 0.05 m per axis. The slope's standard error is
    # sigma / sqrt(sum (t - mean t)^2) = 0.05 / sqrt(1.1) ~ 0.048 m/s per axis; we allow
    # 4 standard errors (0.19 m/s) per axis, checked over 20 seeded draws.
    rng = np.random.default_rng(7)
    stamps = np.arange(11) * 0.1
    se = 0.05 / np.sqrt(np.sum((stamps - stamps.mean()) ** 2))
    for _ in range(20):
        noise = rng.normal(0.0, 0.05, size=(len(stamps), 3))
        fit = fit_constant_velocity(track(stamps, noise=noise), PredictionParams(window_s=1.0))
        assert np.all(np.abs(fit.v_enu_m_s - V) < 4 * se)


def test_single_observation_gives_zero_velocity_and_observed_yaw():
    fit = fit_constant_velocity(track([2.0], yaw=1.1), PredictionParams())
    np.testing.assert_array_equal(fit.v_enu_m_s, np.zeros(3))
    poses = fit.poses_at(np.array([3.0, 6.0]))
    np.testing.assert_allclose(poses[1].p_enu_m, P0 + V * 2.0)
    assert poses[0].yaw_rad == pytest.approx(1.1)


def test_slow_actor_keeps_last_observed_yaw():
    stamps = np.arange(5) * 0.1
    fit = fit_constant_velocity(
        track(stamps, v=np.array([0.05, 0.0, 0.0]), yaw=-2.0), PredictionParams()
    )
    assert fit.poses_at(np.array([1.0]))[0].yaw_rad == pytest.approx(-2.0)


def test_out_of_order_and_duplicate_stamps_are_sorted_and_reported():
    stamps = np.arange(6) * 0.2
    obs = track(stamps)
    shuffled = [obs[3], obs[0], obs[5], obs[1], obs[2], obs[4]]
    # a duplicate stamp arriving later wins; this one is a wild value at t=0.4
    dup = StampedPose(0.4, Pose.from_xyz_yaw(P0 + V * 0.4, 0.0))
    fit = fit_constant_velocity([*shuffled, dup], PredictionParams())
    np.testing.assert_allclose(fit.v_enu_m_s, V, atol=1e-10)
    assert fit.n_duplicates == 1
    assert fit.n_out_of_order == 3  # 3->0, 5->1 and the duplicate 4->0.4 step back
    assert fit.t_ref_s == pytest.approx(1.0)


def test_outlier_is_rejected():
    stamps = np.arange(11) * 0.1
    noise = np.zeros((11, 3))
    noise[6] = [3.0, -2.0, 0.0]  # one wild detection
    fit = fit_constant_velocity(track(stamps, noise=noise), PredictionParams())
    assert fit.n_outliers == 1
    np.testing.assert_allclose(fit.v_enu_m_s, V, atol=1e-9)


def test_window_limits_the_fit_to_recent_motion():
    # walked east until t=2, then north; a 0.5 s window sees only the northward part
    obs = [StampedPose(t, Pose.from_xyz_yaw([t, 0, 0], 0)) for t in np.arange(0, 2.01, 0.1)]
    obs += [StampedPose(2 + t, Pose.from_xyz_yaw([2, t, 0], 0)) for t in np.arange(0.1, 0.51, 0.1)]
    fit = fit_constant_velocity(obs, PredictionParams(window_s=0.45))
    np.testing.assert_allclose(fit.v_enu_m_s, [0, 1, 0], atol=1e-9)


def test_stale_history_holds_position():
    stamps = np.arange(5) * 0.1
    params = PredictionParams(stale_after_s=1.0)
    fresh = fit_constant_velocity(track(stamps), params, now_s=0.9)
    assert not fresh.stale and fresh.age_s == pytest.approx(0.5)
    stale = fit_constant_velocity(track(stamps), params, now_s=3.0)
    assert stale.stale
    np.testing.assert_array_equal(stale.v_enu_m_s, np.zeros(3))
    np.testing.assert_allclose(stale.position_at(7.0), P0 + V * 0.4, atol=1e-9)


def test_speed_is_clipped():
    stamps = np.arange(3) * 0.1
    fit = fit_constant_velocity(
        track(stamps, v=np.array([30.0, 0, 0])), PredictionParams(max_speed_m_s=5.0)
    )
    assert np.linalg.norm(fit.v_enu_m_s) == pytest.approx(5.0)


def test_bad_inputs():
    with pytest.raises(InputError, match="no actor observations"):
        fit_constant_velocity([], PredictionParams())
    with pytest.raises(TypeError, match="StampedPose"):
        fit_constant_velocity([(0.0, P0)], PredictionParams())  # type: ignore[list-item]
    with pytest.raises(InputError, match="times"):
        predict_constant_velocity(track([0.0]), np.array([[1.0]]), PredictionParams())
    with pytest.raises(InputError, match="window_s"):
        PredictionParams(window_s=-1.0)


def test_accumulated_error_is_zero_on_a_predicted_track():
    stamps = np.arange(0, 6.0, 0.1)
    obs = track(stamps)
    acc = AccumulatedError()
    acc.reset(fit_constant_velocity(obs[:10], PredictionParams()))
    for k in range(11, len(obs) + 1):
        assert acc.update(obs[:k]) == pytest.approx(0.0, abs=1e-9)
    assert acc.n_counted == len(obs) - 10


def test_accumulated_error_grows_on_a_turning_track_and_matches_the_sum():
    # straight east at 1 m/s for 1 s, then a circle of radius 2 m at 1 m/s
    t = np.arange(0, 3.0, 0.1)
    p = np.where(
        (t <= 1.0)[:, None],
        np.stack([t, np.zeros_like(t), np.zeros_like(t)], 1),
        np.stack([1 + 2 * np.sin((t - 1) / 2), 2 - 2 * np.cos((t - 1) / 2), np.zeros_like(t)], 1),
    )
    obs = [StampedPose(float(s), Pose.from_xyz_yaw(q, 0.0)) for s, q in zip(t, p)]
    n_fit = 11  # up to t = 1.0
    fit = fit_constant_velocity(obs[:n_fit], PredictionParams())
    acc = AccumulatedError()
    acc.reset(fit)
    totals = [acc.update(obs[:k]) for k in range(n_fit + 1, len(obs) + 1)]
    assert all(b > a for a, b in zip(totals[1:], totals[2:]))  # strictly growing once it turns
    # brute force: the sum of distances to the straight-line prediction
    expect = sum(
        np.linalg.norm(p[k] - (np.array([1.0, 0, 0]) + np.array([1.0, 0, 0]) * (t[k] - 1.0)))
        for k in range(n_fit, len(obs))
    )
    assert totals[-1] == pytest.approx(expect, rel=1e-9)
    # re-sending the same window adds nothing; an observation arriving late is not counted
    assert acc.update(obs) == pytest.approx(expect, rel=1e-9)
    late = StampedPose(float(t[-5]) + 0.05, Pose.from_xyz_yaw([50.0, 0, 0], 0.0))
    assert acc.update([*obs, late]) == pytest.approx(expect, rel=1e-9)


def test_accumulated_error_inactive_before_reset():
    acc = AccumulatedError()
    assert not acc.active
    assert acc.update(track([0.0, 1.0])) == 0.0


def test_max_observations_and_fit_vertical():
    # climbing at 0.5 m/s; an old segment walked west must not enter a 5-observation fit
    old = track(np.arange(0, 1.0, 0.1), v=np.array([-1.0, 0, 0]))
    new = [
        StampedPose(1.0 + 0.1 * k, Pose.from_xyz_yaw(P0 + np.array([0.3 * k, 0, 0.05 * k]), 0.0))
        for k in range(5)
    ]
    params = PredictionParams(window_s=10.0, max_observations=5)
    fit = fit_constant_velocity(old + new, params)
    assert fit.n_used == 5
    np.testing.assert_allclose(fit.v_enu_m_s, [3.0, 0.0, 0.5], atol=1e-9)
    flat = fit_constant_velocity(
        old + new, PredictionParams(window_s=10.0, max_observations=5, fit_vertical=False)
    )
    np.testing.assert_allclose(flat.v_enu_m_s, [3.0, 0.0, 0.0], atol=1e-9)


def _robust_line_ref(t, p, t_ref, params):
    """The numpy fit the compiled ``fit_line`` replaced (least squares, MAD outliers, refit)."""

    def line(t, p):
        dt = t - t_ref
        dm = float(dt.sum()) / dt.shape[0]
        pm = p.sum(axis=0) / p.shape[0]
        e = dt - dm
        b = (e @ (p - pm)) / float(e @ e)
        return pm - b * dm, b

    a, b = line(t, p)
    n_out = 0
    if len(t) >= 3:
        d = p - (a + (t - t_ref)[:, None] * b)
        res = np.sqrt(np.einsum("ij,ij->i", d, d))
        thr = max(params.outlier_min_m, params.outlier_mad_factor * 1.4826 * np.median(res))
        keep = res <= thr
        if keep.sum() < 2:
            keep = np.zeros(len(t), bool)
            keep[np.argsort(res, kind="stable")[:2]] = True
        n_out = int(len(t) - keep.sum())
        if n_out:
            a, b = line(t[keep], p[keep])
    return a, b, n_out


def test_compiled_fit_matches_the_numpy_fit_it_replaced():
    """Random irregular tracks with noise and gross outliers (and thresholds so tight that
    only the two best are kept): the same outliers dropped and the same line to 1e-9 (sums in another
    order; the stamps' offsets from t_ref are up to a second)."""
    from darhp.planner import _stage_kernels as sk

    rng = np.random.default_rng(8)
    n_outliers = n_two = 0
    for trial in range(300):
        # a factor below 1 (and no floor) leaves fewer than two inside: the two best are kept
        params = (
            PredictionParams(outlier_mad_factor=0.3, outlier_min_m=0.0)
            if trial % 3 == 0
            else PredictionParams()
        )
        n = int(rng.integers(2, 31))
        t = np.sort(rng.uniform(100.0, 101.0, n))
        t = np.unique(t)
        n = len(t)
        v = rng.normal(0, 2.0, 3)
        p = rng.normal(0, 5.0, 3) + (t - t[-1])[:, None] * v + rng.normal(0, 0.05, (n, 3))
        bad = rng.random(n) < float(rng.choice([0.0, 0.1, 0.9]))
        p[bad] += rng.normal(0, 5.0, (int(bad.sum()), 3))
        a_ref, b_ref, out_ref = _robust_line_ref(t, p, float(t[-1]), params)
        a, b, out = sk.fit_line(
            t, p, float(t[-1]), params.outlier_min_m, params.outlier_mad_factor * 1.4826
        )
        assert out == out_ref
        np.testing.assert_allclose(a, a_ref, rtol=0, atol=1e-9)
        np.testing.assert_allclose(b, b_ref, rtol=0, atol=1e-9)
        n_outliers += int(out > 0)
        n_two += int(n >= 3 and n - out == 2)
    assert n_outliers > 30 and n_two > 5
