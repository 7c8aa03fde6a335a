"""Actor figure, walk and observations."""

from __future__ import annotations

import numpy as np
import pytest

from darhp.planner.geometry import wrap_angle
from darhp.sim.world.actor import (
    ACTOR_HEIGHT_M,
    ActorTrack,
    ObservationModel,
    actor_cloud,
    actor_parts,
)
from darhp.sim.world.scene import DEFAULT_ROUTE_XY, SceneError


@pytest.fixture(scope="module")
def track() -> ActorTrack:
    route = np.column_stack([DEFAULT_ROUTE_XY, np.zeros(len(DEFAULT_ROUTE_XY))])
    return ActorTrack(route, duration_s=60.0, seed=0)


def test_actor_cloud_is_a_person_in_its_body_frame():
    c = actor_cloud(3000, seed=0)
    assert len(c) == 3000
    lo, hi = c.bounds()
    assert lo[2] == pytest.approx(0.0, abs=0.01)  # feet on the ground at the origin
    assert hi[2] == pytest.approx(ACTOR_HEIGHT_M, abs=0.02)
    assert np.all(np.abs(lo[:2]) < 0.4) and np.all(hi[:2] < 0.4)  # shoulder width ~0.7 m
    assert abs(c.centroid()[1]) < 0.02  # left-right symmetric
    rgb = c.rgb.astype(int)
    white = np.all(rgb > 180, axis=1) & (rgb.max(1) - rgb.min(1) < 15)
    dark = np.all(rgb < 90, axis=1)
    assert white.mean() > 0.7  # white jacket and trousers dominate
    assert 0.03 < dark.mean() < 0.25  # hair and shoes
    # dark points are at the head or the feet
    z = c.xyz[dark, 2]
    assert np.all((z < 0.1) | (z > 1.55))
    names = {p.name for p in actor_parts()}
    assert {"head", "hair", "torso", "shoe_l", "leg_r"} <= names


def test_actor_cloud_deterministic():
    a, b = actor_cloud(500, seed=2), actor_cloud(500, seed=2)
    assert np.array_equal(a.xyz, b.xyz) and np.array_equal(a.rgb, b.rgb)


def test_track_speed_never_exceeds_limit_and_is_continuous(track):
    """Dense check (1 ms): finite-difference speed <= 1.3 m/s; heading continuous with a
    turn rate bounded by v_max / r_min of the corner arcs; duration as asked."""
    assert track.duration_s == 60.0
    ts = np.arange(0.0, 60.0 + 1e-9, 1e-3)
    p = track.positions_at(ts)
    v = np.linalg.norm(np.diff(p, axis=0), axis=1) / 1e-3
    assert v.max() <= 1.3 + 1e-6
    assert v.max() > 1.0  # it does walk briskly
    assert np.mean(v) > 0.9
    yaw = track.yaws_at(ts)
    r_min = min(g.b[0] for g in track._segs if g.kind == 1)
    dyaw = np.abs(wrap_angle(np.diff(yaw)))
    assert dyaw.max() <= 1.3 / r_min * 1e-3 * 1.01 + 1e-9
    # smooth speed changes: acceleration bounded (|dv/dt| < 1 m/s^2)
    vs = track.speed_at(ts)
    assert np.abs(np.diff(vs) / 1e-3).max() < 1.0
    assert vs[0] == 0.0 and vs[-1] == pytest.approx(0.0, abs=1e-9)


def test_track_heading_and_velocity_agree_with_motion(track):
    for t in np.linspace(3.0, 57.0, 25):
        pose = track.pose_at(t)
        v = track.velocity_at(t)
        h = 1e-3
        fd = (track.pose_at(t + h).p_enu_m - track.pose_at(t - h).p_enu_m) / (2 * h)
        assert np.allclose(v, fd, atol=5e-3)
        assert abs(wrap_angle(pose.yaw_rad - np.arctan2(v[1], v[0]))) < 1e-6
        assert pose.p_enu_m[2] == 0.0


def test_track_holds_outside_its_duration(track):
    assert np.allclose(track.pose_at(-5.0).p_enu_m, track.pose_at(0.0).p_enu_m)
    assert np.allclose(track.pose_at(75.0).p_enu_m, track.pose_at(60.0).p_enu_m)
    assert np.allclose(track.velocity_at(75.0), 0.0) and np.allclose(track.velocity_at(-1.0), 0.0)
    assert np.allclose(track.pose_at(0.0).p_enu_m[:2], DEFAULT_ROUTE_XY[0])


def test_short_route_slows_down_instead_of_running_out():
    tr = ActorTrack(np.array([[0.0, 0, 0], [10.0, 0, 0]]), duration_s=60.0)
    assert tr.arc_length_at(60.0) <= tr.length_m
    assert tr.speed_at(np.linspace(0, 60, 601)).max() < 10.0 / 60.0 * 1.5
    # no duration: walk the whole route
    tr2 = ActorTrack(np.array([[0.0, 0, 1.0], [10.0, 0, 2.0]]), duration_s=None)
    assert tr2.arc_length_at(tr2.duration_s) == pytest.approx(10.0, rel=0.01)
    assert tr2.pose_at(tr2.duration_s).p_enu_m[2] == pytest.approx(2.0, abs=0.02)


def test_track_rejects_bad_routes():
    with pytest.raises(SceneError, match="expected"):
        ActorTrack(np.zeros((1, 3)))
    with pytest.raises(SceneError, match="distinct"):
        ActorTrack(np.zeros((3, 3)))
    with pytest.raises(SceneError, match="NaN"):
        ActorTrack(np.array([[0, 0, 0], [np.nan, 1, 0]]))


def test_observation_noise_statistics(track):
    """Residuals of 3000 samples (50 Hz x 60 s) per axis: the mean is within 4 standard
    errors (4 sigma / sqrt(n)) of 0 and the std within 4 standard errors of a std estimate
    (relative SE 1 / sqrt(2 n) = 1.3 %) of the configured value."""
    sig, sig_yaw = 0.2, 0.05
    m = ObservationModel(noise_pos_m=sig, noise_yaw_rad=sig_yaw, rate_hz=50.0, seed=1)
    res, ryaw = [], []
    for k in range(3000):
        o = m.sample(track, k)
        truth = track.pose_at(o.stamp_s)
        assert o.stamp_s == pytest.approx(k / 50.0)
        res.append(o.pose.p_enu_m - truth.p_enu_m)
        ryaw.append(wrap_angle(o.pose.yaw_rad - truth.yaw_rad))
    res = np.array(res)
    n = len(res)
    assert np.all(np.abs(res.mean(0)) < 4 * sig / np.sqrt(n))
    assert np.all(np.abs(res.std(0) / sig - 1) < 4 / np.sqrt(2 * n))
    assert abs(np.std(ryaw) / sig_yaw - 1) < 4 / np.sqrt(2 * n)
    # independent axes
    assert abs(np.corrcoef(res[:, 0], res[:, 1])[0, 1]) < 4 / np.sqrt(n)


def test_observation_dropout_rate_and_determinism(track):
    p = 0.2
    m = ObservationModel(rate_hz=20.0, dropout_prob=p, seed=4)
    got = [m.sample(track, k) for k in range(1200)]
    lost = np.mean([g is None for g in got])
    assert abs(lost - p) < 4 * np.sqrt(p * (1 - p) / 1200)
    # call order does not matter; the same seed gives the same samples
    m2 = ObservationModel(rate_hz=20.0, dropout_prob=p, seed=4)
    for k in (500, 3, 77, 3):
        a, b = m2.sample(track, k), got[k]
        assert (a is None) == (b is None)
        if a is not None:
            assert a.stamp_s == b.stamp_s and np.array_equal(a.pose.p_enu_m, b.pose.p_enu_m)
    m3 = ObservationModel(rate_hz=20.0, dropout_prob=p, seed=5)
    assert [g is None for g in got[:200]] != [m3.sample(track, k) is None for k in range(200)]


def test_observe_rate_latency_and_window(track):
    m = ObservationModel(rate_hz=10.0, latency_s=0.25, seed=0)
    assert m.observe(track, 0.1) is None  # nothing has arrived yet
    o = m.observe(track, 1.0)
    assert o.stamp_s == pytest.approx(0.7)  # newest sample with stamp <= t - latency
    assert np.allclose(o.pose.p_enu_m, track.pose_at(0.7).p_enu_m)  # no noise configured
    w = m.between(track, 1.0, 2.0)
    assert [round(s.stamp_s, 6) for _, s in w] == [0.8, 0.9, 1.0, 1.1, 1.2, 1.3, 1.4, 1.5, 1.6, 1.7]
    assert all(arr == pytest.approx(s.stamp_s + 0.25) for arr, s in w)
    with pytest.raises(SceneError, match="dropout_prob"):
        ObservationModel(dropout_prob=1.0)
    with pytest.raises(SceneError, match="rate_hz"):
        ObservationModel(rate_hz=0.0)


def _lowest_z(parts) -> float:
    z = []
    for p in parts:
        if p.name.startswith("shoe"):
            corners = (
                np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
                * p.size_m
            )
            z.append((corners @ p.R.T + p.center_m)[:, 2].min())
    return float(min(z))


def test_gait_swings_limbs_and_keeps_feet_on_the_ground():
    from darhp.sim.world.actor import posed_parts

    rest = actor_parts()
    assert posed_parts(rest, 1.0, 0.0) is rest  # standing still: the rest pose
    assert _lowest_z(rest) == pytest.approx(0.0, abs=1e-9)
    x_shoe = []
    for ph in np.linspace(0, 2 * np.pi, 9):
        p = posed_parts(rest, ph, 1.0)
        # the lowest shoe corner stays on the ground (the body drops as the legs open)
        assert _lowest_z(p) == pytest.approx(0.0, abs=1e-9)
        x_shoe.append(next(q.center_m[0] for q in p if q.name == "shoe_l"))
        for q in p:  # rotations stay rotations
            assert np.allclose(q.R @ q.R.T, np.eye(3), atol=1e-9)
    assert max(x_shoe) - min(x_shoe) > 0.4  # a real stride (about 2 x 0.86 m x sin 18 deg)
    # the gait follows the walked distance: one cycle per 1.4 m
    route = np.column_stack([DEFAULT_ROUTE_XY, np.zeros(len(DEFAULT_ROUTE_XY))])
    tr = ActorTrack(route, duration_s=60.0)
    ph0, a0 = tr.gait_at(0.0)
    ph1, a1 = tr.gait_at(30.0)
    assert ph0 == 0.0 and a0 == 0.0
    assert ph1 == pytest.approx(2 * np.pi * tr.arc_length_at(30.0) / 1.4)
    assert 0.5 < a1 <= 1.0
