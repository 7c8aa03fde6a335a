"""planner.yaw: pointing, unwrapping across +-pi and the yaw-rate limit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from darhp.planner.camera import CameraPose
from darhp.planner.errors import InputError
from darhp.planner.geometry import Pose
from darhp.planner.yaw import YawParams, YawTrajectory, yaw_profile
from darhp.util.config import from_mapping

LOOSE = 1e6  # rad/s: the limit never binds


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def orbit(m=41, radius=5.0, turns=1.0):
    """Camera circling an actor at the origin: the bearing sweeps through +-pi."""
    t = np.linspace(0.0, 4.0, m)
    ang = 2 * np.pi * turns * t / 4.0
    cam = np.stack([radius * np.cos(ang), radius * np.sin(ang), np.full(m, 3.0)], axis=1)
    tgt = np.zeros((m, 3)) + np.array([0.0, 0.0, 1.0])
    return t, cam, tgt


def test_points_body_x_at_the_target_when_the_limit_is_loose():
    rng = np.random.default_rng(2)
    t = np.linspace(0, 2, 21)
    cam = rng.uniform(-10, 10, (21, 3))
    tgt = rng.uniform(-10, 10, (21, 3))
    expect = np.arctan2(tgt[:, 1] - cam[:, 1], tgt[:, 0] - cam[:, 0])
    prof = yaw_profile(t, cam, tgt, float(expect[0]), LOOSE)
    # exact up to float rounding of the unwrapping arithmetic
    np.testing.assert_allclose(wrap(prof.yaw_rad - expect), 0.0, atol=1e-12)
    # and body x of the resulting pose really points at the target (horizontal projection)
    for k in (0, 7, 20):
        body_x = Pose.from_xyz_yaw(cam[k], float(prof.yaw(t[k]))).rotation[:, 0]
        d = tgt[k] - cam[k]
        d[2] = 0.0
        assert body_x @ (d / np.linalg.norm(d)) == pytest.approx(1.0, abs=1e-12)


def test_yaw_agrees_with_camera_look_at():
    """The optical axis of CameraPose.look_at has the same heading as our yaw."""
    cam, tgt = np.array([1.0, 2.0, 4.0]), np.array([-3.0, -1.0, 1.0])
    prof = yaw_profile(np.array([0.0, 0.1]), np.stack([cam, cam]), np.stack([tgt, tgt]), 0.0, LOOSE)
    axis = CameraPose.look_at(cam, tgt).optical_axis
    assert float(prof.yaw(0.1)) == pytest.approx(np.arctan2(axis[1], axis[0]), abs=1e-12)


def test_starts_from_the_current_yaw_on_any_branch():
    t, cam, tgt = orbit()
    for yaw0 in (np.pi, np.pi + 4 * np.pi, -3 * np.pi):
        prof = yaw_profile(t, cam, tgt, yaw0, LOOSE)
        assert prof.yaw_rad[0] == yaw0
        assert abs(prof.yaw_rad[1] - yaw0) < 0.2  # continues on the same branch


def test_unwrapped_across_plus_minus_pi():
    t, cam, tgt = orbit(turns=1.5)  # 1.5 turns: the bearing crosses +-pi at least once
    bearing0 = float(np.arctan2(-cam[0, 1], -cam[0, 0]))
    prof = yaw_profile(t, cam, tgt, bearing0, LOOSE)
    steps = np.diff(prof.yaw_rad)
    assert np.max(np.abs(steps)) < 0.3  # no 2 pi jumps: each step is 1.5 * 2pi / 40 = 0.24 rad
    assert np.all(steps > 0)  # a counter-clockwise orbit turns the heading steadily
    assert prof.yaw_rad[-1] - prof.yaw_rad[0] == pytest.approx(1.5 * 2 * np.pi, abs=1e-9)
    assert np.max(np.abs(prof.yaw_rad)) > np.pi  # really leaves (-pi, pi]
    # the wrapped raw bearing does jump, so the test is meaningful
    raw = np.arctan2(-cam[:, 1], -cam[:, 0])
    assert np.max(np.abs(np.diff(raw))) > np.pi


def test_rate_limit_is_respected_and_catches_up():
    t = np.linspace(0.0, 3.0, 31)
    cam = np.zeros((31, 3))
    tgt = np.tile([0.0, -5.0, 0.0], (31, 1))  # bearing -pi/2; start facing east (0)
    rate = np.deg2rad(60.0)
    prof = yaw_profile(t, cam, tgt, 0.0, rate)
    assert np.all(np.abs(np.diff(prof.yaw_rad)) <= rate * 0.1 + 1e-12)
    ts = np.linspace(-1.0, 4.0, 501)
    assert np.all(np.abs(prof.yaw_rate(ts)) <= rate + 1e-12)
    # turns the short way (clockwise, negative) and reaches the bearing after pi/2 / rate = 1.5 s
    assert prof.yaw_rad[5] == pytest.approx(-rate * 0.5)
    assert np.all(prof.yaw_rad[16:] == pytest.approx(-np.pi / 2, abs=1e-12))
    # linear interpolation between samples; yaw_rate is its derivative
    assert float(prof.yaw(0.25)) == pytest.approx(-rate * 0.25)
    assert float(prof.yaw_rate(0.25)) == pytest.approx(-rate)
    assert float(prof.yaw_rate(2.5)) == 0.0


def test_turns_the_short_way_across_pi():
    # facing 170 deg, target at -170 deg: turn +20 deg through pi, not -340
    yaw0 = np.deg2rad(170.0)
    tgt_dir = np.deg2rad(-170.0)
    t = np.array([0.0, 1.0])
    cam = np.zeros((2, 3))
    tgt = np.tile([np.cos(tgt_dir), np.sin(tgt_dir), 0.0], (2, 1))
    prof = yaw_profile(t, cam, tgt, yaw0, LOOSE)
    assert prof.yaw_rad[1] == pytest.approx(np.deg2rad(190.0))


def test_outside_the_range_and_degenerate_geometry():
    t, cam, tgt = orbit(m=11)
    prof = yaw_profile(t, cam, tgt, 0.0, 1.0)
    assert float(prof.yaw(-5.0)) == prof.yaw_rad[0]
    assert float(prof.yaw(99.0)) == prof.yaw_rad[-1]
    assert float(prof.yaw_rate(99.0)) == 0.0
    assert prof.yaw(np.array([0.0, 1.0])).shape == (2,)
    # actor straight below: bearing undefined -> heading held
    below = yaw_profile(
        np.array([0.0, 0.5, 1.0]),
        np.zeros((3, 3)),
        np.array([[1.0, 0, 0], [0, 0, -3.0], [0, 0, -3.0]]),
        0.3,
        LOOSE,
    )
    np.testing.assert_allclose(below.yaw_rad, [0.3, 0.0, 0.0], atol=1e-12)
    single = yaw_profile(np.array([2.0]), np.zeros((1, 3)), np.ones((1, 3)), 0.7, 1.0)
    assert float(single.yaw(5.0)) == 0.7 and float(single.yaw_rate(2.0)) == 0.0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"times": np.array([0.0, 0.0, 1.0])}, "strictly increasing"),
        ({"cam_p_enu_m": np.zeros((3, 2))}, r"expected \(3, 3\)"),
        ({"target_p_enu_m": np.full((3, 3), np.nan)}, "NaN"),
        ({"yaw0_rad": float("nan")}, "yaw0_rad must be finite"),
        ({"yaw_rate_max_rad_s": 0.0}, "yaw_rate_max_rad_s must be positive"),
    ],
)
def test_input_validation(kwargs, match):
    args = {
        "times": np.array([0.0, 0.5, 1.0]),
        "cam_p_enu_m": np.zeros((3, 3)),
        "target_p_enu_m": np.ones((3, 3)),
        "yaw0_rad": 0.0,
        "yaw_rate_max_rad_s": 1.0,
    }
    args.update(kwargs)
    with pytest.raises(InputError, match=match):
        yaw_profile(**args)


def test_params_and_trajectory_validation():
    p = from_mapping(YawParams, {"yaw_rate_max_deg_s": 45})
    assert p.yaw_rate_max_rad_s == pytest.approx(np.pi / 4)
    with pytest.raises(InputError, match="yaw_rate_max_deg_s"):
        YawParams(yaw_rate_max_deg_s=-1.0)
    with pytest.raises(InputError, match="strictly increasing"):
        YawTrajectory(times=np.array([1.0, 0.0]), yaw_rad=np.zeros(2), bearing_rad=np.zeros(2))


def test_scalar_yaw_rate_equals_the_array_answer():
    t = np.linspace(0.0, 4.0, 41)
    cam = np.column_stack([np.cos(t), np.sin(t), np.full(41, 3.0)]) * 5.0
    traj = yaw_profile(t, cam, np.zeros((41, 3)), 0.3, np.deg2rad(90.0))
    q = np.array(
        [-1.0, 0.0, 0.05, 1.0, 1.05, 3.99, 4.0, 9.0]
    )  # before, at and between samples, after
    np.testing.assert_array_equal(np.array([traj.yaw_rate(float(x)) for x in q]), traj.yaw_rate(q))


def _yaw_loop_ref(t, cam, tgt, yaw0, rate_max, min_range):
    """The Python loop the compiled ``yaw_track`` replaced."""
    m = t.shape[0]
    d = tgt[:, :2] - cam[:, :2]
    defined = (np.hypot(d[:, 0], d[:, 1]) >= min_range).tolist()
    raw = np.arctan2(d[:, 1], d[:, 0]).tolist()
    steps = (rate_max * np.diff(t)).tolist()
    yaw = [float(yaw0)] * m
    bearing = [0.0] * m
    prev = float(yaw0)
    held = prev
    for k in range(m):
        want = prev + ((raw[k] - prev + math.pi) % (2 * math.pi) - math.pi) if defined[k] else held
        held = want
        bearing[k] = want
        if k:
            step = steps[k - 1]
            prev += min(max(want - prev, -step), step)
            yaw[k] = prev
    return np.array(yaw), np.array(bearing)


def test_compiled_profile_equals_the_python_loop_it_replaced():
    """Random tracks with whole turns, rate limits that bind and samples right above the
    actor (undefined bearing): the same yaw and bearing as the old loop, to 1e-12 rad (atan2
    and hypot from another libm build may differ in the last bit)."""
    rng = np.random.default_rng(5)
    n_held = n_limited = 0
    for _ in range(200):
        m = int(rng.integers(1, 60))
        t = np.cumsum(rng.uniform(0.02, 0.3, m))
        cam = np.cumsum(rng.normal(0, 1.0, (m, 3)), axis=0)
        tgt = cam + rng.normal(0, 3.0, (m, 3))
        over = rng.random(m) < 0.1
        tgt[over, :2] = cam[over, :2] + rng.normal(0, 0.01, (int(over.sum()), 2))
        yaw0 = float(rng.uniform(-20, 20))
        rate = float(rng.choice([0.5, 1.5, 10.0]))
        traj = yaw_profile(t, cam, tgt, yaw0, rate, min_range_m=0.1)
        y_ref, b_ref = _yaw_loop_ref(t, cam, tgt, yaw0, rate, 0.1)
        np.testing.assert_allclose(traj.yaw_rad, y_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(traj.bearing_rad, b_ref, rtol=0, atol=1e-12)
        assert traj.yaw_rad[0] == yaw0
        n_held += int(over.any())
        n_limited += int(np.any(np.abs(np.diff(traj.yaw_rad)) >= rate * np.diff(t) - 1e-12))
    assert n_held > 50 and n_limited > 50


def test_the_planners_one_call_profile_equals_yaw_profile_on_its_samples():
    """``_stage_kernels.yaw_on_plan`` (the planner's yaw stage: samples, spline positions,
    predicted centres and the rate-limited pointing in one call) against ``np.linspace``,
    ``PolyTrajectory.position``, ``MotionFit.position_at`` and ``yaw_profile``."""
    from darhp.planner import _stage_kernels as sk
    from darhp.planner.trajectory import PolyTrajectory

    rng = np.random.default_rng(41)
    for _ in range(100):
        n_seg = int(rng.integers(1, 6))
        knots = 50.0 + np.cumsum(np.r_[0.0, rng.uniform(0.3, 1.5, n_seg)])
        tr = PolyTrajectory(times=knots, coefficients=rng.normal(0, 2, (n_seg, 6, 3)))
        p_ref, v, t_ref = rng.normal(0, 5, 3), rng.normal(0, 1.5, 3), float(knots[0] - 0.1)
        h, yaw0, rate = float(rng.uniform(0, 2)), float(rng.uniform(-10, 10)), 1.5
        n = int(rng.integers(2, 80))
        ts, yaw, bearing = sk.yaw_on_plan(
            tr.times, tr.coefficients, n, p_ref, v, t_ref, h, yaw0, rate, 0.1
        )
        ty = np.linspace(knots[0], knots[-1], n)
        np.testing.assert_array_equal(ts, ty)
        centres = p_ref[None, :] + (ty - t_ref)[:, None] * v[None, :]
        centres[:, 2] += h
        ref = yaw_profile(ty, tr.position(ty), centres, yaw0, rate, min_range_m=0.1)
        # the spline is summed in another order than PolyTrajectory.position: to rounding
        np.testing.assert_allclose(yaw, ref.yaw_rad, rtol=0, atol=1e-9)
        np.testing.assert_allclose(bearing, ref.bearing_rad, rtol=0, atol=1e-9)
