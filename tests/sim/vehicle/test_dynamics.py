"""Multicopter dynamics and the PX4-like position controller, in sim time (no I/O)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from darhp.sim.vehicle.dynamics import (
    GRAVITY_M_S2,
    AirframeParams,
    ControlSetpoint,
    Multicopter,
    PositionController,
    WindModel,
    WindParams,
    attitude_from_thrust,
    constrain_xy,
    limit_tilt,
    tilt_of,
    yaw_of,
)
from darhp.sim.vehicle.errors import VehicleConfigError
from darhp.sim.vehicle.params import ParamStore

DT = 1.0 / 250.0
NAN3 = (math.nan, math.nan, math.nan)


def _sp(p=NAN3, v=NAN3, a=NAN3, yaw=0.0) -> ControlSetpoint:
    return ControlSetpoint(np.array(p, float), np.array(v, float), np.array(a, float), yaw)


def fly(
    sp_of_t, duration_s, *, p0=(0.0, 0.0, -5.0), params=None, airframe=None, wind_ned_m_s=(0, 0, 0)
):
    """Closed loop controller + body in the air; returns (t, p(3), v(3), tilt, thrust) rows."""
    P = ParamStore(params or {})
    ctrl = PositionController(P)
    af = airframe or AirframeParams()
    body = Multicopter(af, np.array(p0, float))
    body.thrust = af.hover_thrust
    wind = np.array(wind_ned_m_s, float)
    rows = []
    for i in range(int(round(duration_s / DT))):
        t = i * DT
        sp = sp_of_t(t)
        out = ctrl.update(DT, body.p_ned_m, body.v_ned_m_s, body.a_ned_m_s2, sp)
        R_sp = attitude_from_thrust(
            out.thrust_ned, sp.yaw_rad if math.isfinite(sp.yaw_rad) else 0.0
        )
        body.step(
            DT,
            R_sp,
            float(np.linalg.norm(out.thrust_ned)),
            wind,
            math.radians(P["MC_ROLLRATE_MAX"]),
            math.radians(P["MC_YAWRATE_MAX"]),
        )
        rows.append((t + DT, *body.p_ned_m, *body.v_ned_m_s, tilt_of(body.R_ned_body), body.thrust))
    return np.array(rows)


def test_hover_equilibrium_thrust_is_weight_over_max_thrust():
    # Analytic: at rest thrust * max_thrust = m g, i.e. thrust = hover_thrust of the airframe.
    log = fly(lambda t: _sp(p=(0, 0, -5)), 5.0)
    af = AirframeParams()
    assert log[-1, 8] == pytest.approx(af.mass_kg * GRAVITY_M_S2 / af.max_thrust_n, abs=1e-4)
    assert np.abs(log[:, 1:4] - [0, 0, -5]).max() < 1e-6  # started in equilibrium, stays there
    assert log[:, 7].max() < 1e-6


def test_integrator_learns_a_wrong_hover_thrust_guess():
    # The true airframe needs 0.6 while MPC_THR_HOVER says 0.5: the vertical integrator absorbs it,
    # so the steady state has no altitude error and thrust equals the true hover thrust.
    log = fly(lambda t: _sp(p=(0, 0, -5)), 20.0, airframe=AirframeParams(hover_thrust=0.6))
    assert log[-1, 8] == pytest.approx(0.6, abs=1e-3)
    assert log[-1, 3] == pytest.approx(-5.0, abs=0.01)


def test_position_step_settles_with_bounded_overshoot():
    # PX4's default gains (MPC_XY_P 0.95, MPC_XY_VEL_P/I/D_ACC 1.8/0.4/0.2) give a slightly
    # underdamped response: this model overshoots a 5 m step by about 9 %. Bound it at 12 % and
    # require settling to 2 cm within 15 s, without disturbing the altitude by more than 0.1 m.
    log = fly(lambda t: _sp(p=(5, 0, -5)), 15.0)
    overshoot = log[:, 1].max() - 5.0
    assert 0.0 < overshoot < 0.12 * 5.0
    assert abs(log[-1, 1] - 5.0) < 0.02
    assert np.abs(log[:, 3] + 5.0).max() < 0.1
    assert np.abs(log[:, 2]).max() < 1e-9  # pure north step: no east motion


def test_velocity_limit_caps_speed_on_a_long_step():
    # 50 m step with MPC_XY_VEL_MAX = 3: the P output is clipped to 3 m/s; only the small
    # lag of the velocity loop lets the speed exceed it (< 3 %).
    log = fly(lambda t: _sp(p=(50, 0, -5)), 25.0, params={"MPC_XY_VEL_MAX": 3.0})
    speed = np.hypot(log[:, 4], log[:, 5])
    assert speed.max() < 3.0 * 1.03
    assert speed.max() > 3.0 * 0.97


@pytest.mark.parametrize("tilt_max_deg", [45.0, 20.0])
def test_tilt_limit_respected_under_huge_acceleration_feed_forward(tilt_max_deg):
    # 20 m/s^2 north asks for ~64 deg of tilt; the controller clips the thrust direction at
    # MPC_TILTMAX_AIR and the first-order attitude response approaches it monotonically.
    log = fly(
        lambda t: _sp(v=(math.nan, math.nan, 0.0), a=(20.0, 0.0, math.nan)),
        3.0,
        params={"MPC_TILTMAX_AIR": tilt_max_deg},
    )
    assert math.degrees(log[:, 7].max()) <= tilt_max_deg + 0.01
    assert math.degrees(log[-1, 7]) == pytest.approx(tilt_max_deg, abs=0.1)


def _circle(radius_m, omega_rad_s, feed_forward):
    def sp(t):
        c, s = math.cos(omega_rad_s * t), math.sin(omega_rad_s * t)
        p = (radius_m * c, radius_m * s, -5.0)
        v = (-radius_m * omega_rad_s * s, radius_m * omega_rad_s * c, 0.0)
        a = (-radius_m * omega_rad_s**2 * c, -radius_m * omega_rad_s**2 * s, 0.0)
        return _sp(p=p, v=v if feed_forward else NAN3, a=a if feed_forward else NAN3)

    return sp


def _circle_error(log, radius_m, omega_rad_s, after_s=15.0):
    rows = log[log[:, 0] > after_s]
    t = rows[:, 0]
    return np.hypot(
        rows[:, 1] - radius_m * np.cos(omega_rad_s * t),
        rows[:, 2] - radius_m * np.sin(omega_rad_s * t),
    )


def test_acceleration_feed_forward_tracks_a_circle():
    # Circle r = 5 m at 3 m/s (1.8 m/s^2 centripetal), started on the circle at rest.
    r, w = 5.0, 0.6
    err_ff = _circle_error(fly(_circle(r, w, True), 30.0, p0=(r, 0.0, -5.0)), r, w)
    err_p = _circle_error(fly(_circle(r, w, False), 30.0, p0=(r, 0.0, -5.0)), r, w)
    # Position-only: the P loop needs an error of v / MPC_XY_P ~ 3 m to produce 3 m/s.
    assert err_p.max() > 2.5
    # With p + v + a feed-forward what remains comes from drag (unknown to the controller), the
    # D term on the measured acceleration (PX4's) and the 60 ms attitude lag: about 0.37 m.
    assert err_ff.max() < 0.5
    assert err_ff.max() < 0.15 * err_p.max()


def test_feed_forward_tracking_is_tight_without_drag_and_d_term():
    # Same circle on a drag-free airframe with MPC_XY_VEL_D_ACC = 0: only the attitude lag is
    # left. First-order lag tau on a 1.8 m/s^2 rotating acceleration ~ a * tau / omega -> ~0.2 m
    # before the position/velocity loops correct it; the closed loop keeps it under 8 cm.
    r, w = 5.0, 0.6
    af = AirframeParams(drag_linear_kg_s=0.0, drag_quadratic_kg_m=0.0)
    log = fly(
        _circle(r, w, True), 30.0, p0=(r, 0.0, -5.0), airframe=af, params={"MPC_XY_VEL_D_ACC": 0.0}
    )
    assert _circle_error(log, r, w).max() < 0.08


def test_holds_position_in_steady_wind():
    # 5 m/s crosswind: the velocity integrator supplies the drag-cancelling tilt. Analytic tilt:
    # tan(tilt) = F_drag / (m g) with F_drag = 0.25*5 + 0.02*25 = 1.75 N.
    log = fly(lambda t: _sp(p=(0, 0, -5)), 25.0, wind_ned_m_s=(0, 5, 0))
    assert np.abs(log[-1, 1:4] - [0, 0, -5]).max() < 0.01
    af = AirframeParams()
    drag_n = af.drag_linear_kg_s * 5 + af.drag_quadratic_kg_m * 25
    assert log[-1, 7] == pytest.approx(math.atan(drag_n / (af.mass_kg * GRAVITY_M_S2)), abs=2e-3)


def test_ground_contact_stops_a_falling_vehicle():
    af = AirframeParams()
    body = Multicopter(af, np.array([0.0, 0.0, -2.0]))
    body.on_ground = False
    level = attitude_from_thrust(np.array([0.0, 0.0, -1.0]), 0.0)
    zs = []
    for _ in range(500):
        body.step(DT, level, 0.0, np.zeros(3), 4.0, 3.0)
        zs.append(body.p_ned_m[2])
    assert max(zs) <= af.ground_z_ned_m  # never below the ground (NED: z <= 0)
    assert body.on_ground and body.p_ned_m[2] == 0.0
    assert np.all(body.v_ned_m_s == 0.0)


def test_constrain_xy_matches_brute_force():
    rng = np.random.default_rng(3)
    for _ in range(200):
        primary = rng.normal(size=2) * 3
        extra = rng.normal(size=2) * 3
        limit = abs(rng.normal()) * 3 + 0.1
        got = constrain_xy(primary, extra, limit)
        if np.linalg.norm(primary + extra) <= limit:
            np.testing.assert_allclose(got, primary + extra)
            continue
        assert np.linalg.norm(got) <= limit + 1e-9
        if np.linalg.norm(primary) >= limit:
            np.testing.assert_allclose(got, primary * limit / np.linalg.norm(primary))
            continue
        s = np.linspace(0, 1, 20001)
        cand = primary + s[:, None] * extra
        ok = np.linalg.norm(cand, axis=1) <= limit
        best = s[ok].max()
        np.testing.assert_allclose(
            got, primary + best * extra, atol=2e-3 * (1 + np.linalg.norm(extra))
        )


def test_limit_tilt_keeps_direction_and_clips_angle():
    v = np.array([1.0, 1.0, 0.2])
    v /= np.linalg.norm(v)
    out = limit_tilt(v, math.radians(30))
    assert math.degrees(math.acos(out[2])) == pytest.approx(30.0)
    assert out[0] == pytest.approx(out[1])
    small = np.array([0.0, 0.1, 1.0]) / math.sqrt(1.01)
    np.testing.assert_array_equal(limit_tilt(small, math.radians(30)), small)


def test_attitude_from_thrust_has_requested_heading_and_axis():
    thrust = np.array([0.2, -0.1, -0.5])
    R = attitude_from_thrust(thrust, 1.0)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(-R[:, 2], thrust / np.linalg.norm(thrust), atol=1e-12)
    level = attitude_from_thrust(np.array([0.0, 0.0, -1.0]), 1.0)
    assert yaw_of(level) == pytest.approx(1.0)


def test_wind_gusts_are_seeded_and_have_the_configured_spread():
    p = WindParams(mean_ned_m_s=(1.0, 0.0, 0.0), gust_std_m_s=2.0, gust_tau_s=0.5, seed=7)
    a, b = WindModel(p), WindModel(p)
    sa = np.array([a.step(0.01) for _ in range(20000)])
    sb = np.array([b.step(0.01) for _ in range(20000)])
    np.testing.assert_array_equal(sa, sb)
    # 200 s of an OU process with tau 0.5 s: ~400 independent samples -> std within ~10 %.
    assert sa[:, 1].std() == pytest.approx(2.0, rel=0.15)
    assert sa[:, 0].mean() == pytest.approx(1.0, abs=0.4)


def test_airframe_validation():
    with pytest.raises(VehicleConfigError, match="mass_kg"):
        AirframeParams(mass_kg=0.0)
    with pytest.raises(VehicleConfigError, match="hover_thrust"):
        AirframeParams(hover_thrust=1.0)


def test_setpoint_validity_follows_px4_rules():
    assert _sp(p=(0, 0, -5)).is_valid()
    assert _sp(v=(1, 0, 0)).is_valid()
    assert not _sp(p=(0, math.nan, -5)).is_valid()  # x without y
    assert not _sp(p=(0, 0, math.nan)).is_valid()  # z uncontrolled
    assert _sp(p=(0, 0, math.nan), v=(math.nan, math.nan, 0.5)).is_valid()
