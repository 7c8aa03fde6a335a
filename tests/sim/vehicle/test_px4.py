"""PX4-like mode logic of SimVehicle, in sim time through the lockstep API (no sockets)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from darhp.sim.vehicle.errors import VehicleConfigError
from darhp.sim.vehicle.px4 import (
    HOLD,
    LAND,
    OFFBOARD,
    POSCTL,
    RTL,
    TAKEOFF,
    FlightMode,
    LandedState,
    MavResult,
    OffboardSetpoint,
    SimVehicle,
    VehicleConfig,
    mode_from_name,
)

TICK_S = 0.05  # how often the "client" acts: a 20 Hz setpoint stream, like MAVSDK


def booted(**params) -> SimVehicle:
    v = SimVehicle(VehicleConfig(params=dict(params)))
    v.step(1.2)  # past the 1 s GPS fix delay
    return v


def airborne(altitude_m: float = 5.0, **params) -> SimVehicle:
    """Armed, in OFFBOARD, hovering at ``altitude_m`` above home at the origin."""
    v = booted(**params)
    sp = OffboardSetpoint(p_ned_m=(0.0, 0.0, -altitude_m), yaw_rad=0.0)
    v.set_offboard_setpoint(sp)
    assert v.request_mode(OFFBOARD.main).ok
    assert v.command_arm().ok
    stream(v, sp, 8.0)
    assert v.state.position_ned_m[2] == pytest.approx(-altitude_m, abs=0.05)
    return v


def stream(v: SimVehicle, sp: OffboardSetpoint, duration_s: float) -> None:
    """Send ``sp`` at 20 Hz for ``duration_s`` of sim time."""
    for _ in range(int(round(duration_s / TICK_S))):
        v.set_offboard_setpoint(sp)
        v.step(TICK_S)


def texts(v: SimVehicle) -> list[str]:
    return [t.text for t in v.status_texts()]


def test_custom_mode_encoding_matches_px4_heartbeat_values():
    # Values seen in a real PX4 SITL HEARTBEAT (NOTES.md).
    assert OFFBOARD.custom_mode == 0x00060000
    assert POSCTL.custom_mode == 0x00030000
    assert HOLD.custom_mode == 0x03040000
    assert TAKEOFF.custom_mode == 0x02040000
    assert LAND.custom_mode == 0x06040000
    assert FlightMode.from_custom_mode(0x05040000) == RTL
    assert mode_from_name("hold") == HOLD and mode_from_name("POSCTL") == POSCTL
    with pytest.raises(VehicleConfigError, match="unknown mode"):
        mode_from_name("SPORT")


def test_boot_reports_ready_and_sets_home():
    v = SimVehicle()
    assert v.system_status == 0 and not v.gps_fix and v.home is None
    v.step(1.2)
    assert "Ready for takeoff!" in texts(v)
    assert v.home is not None and v.system_status == 3  # STANDBY
    assert v.mode == HOLD  # PX4 boots in Hold
    lat, lon, alt = v.local_to_global(v.home.p_ned_m)
    assert (lat, lon, alt) == pytest.approx((47.397742, 8.545594, 488.0))


def test_arming_refused_without_gps_fix_then_force_arm_works():
    v = SimVehicle()
    v.set_gps_fault(True)
    v.step(3.0)
    out = v.command_arm()
    assert out.result == MavResult.TEMPORARILY_REJECTED
    assert out.text == "Arming denied: Resolve system health failures first"
    assert not v.armed and v.system_status == 0
    assert v.command_arm(force=True).ok and v.armed


def test_arming_refused_in_offboard_without_setpoints_then_accepted_with_stream():
    # NOTES.md: selecting OFFBOARD on the ground is accepted (always allowed while disarmed),
    # arming then fails until setpoints stream.
    v = booted()
    assert v.request_mode(OFFBOARD.main).ok
    assert v.command_arm().result == MavResult.TEMPORARILY_REJECTED
    v.set_offboard_setpoint(OffboardSetpoint(p_ned_m=(0, 0, -3)))
    assert v.command_arm().ok


def test_offboard_rejected_when_armed_without_setpoints():
    v = booted()
    assert v.command_arm().ok and v.command_takeoff().ok
    assert v.run_until(lambda s: s.mode == HOLD, 15.0)
    assert v.request_mode(OFFBOARD.main).result == MavResult.TEMPORARILY_REJECTED
    assert v.mode == HOLD
    # A stale stream (last setpoint older than COM_OF_LOSS_T) does not count either.
    v.set_offboard_setpoint(OffboardSetpoint(p_ned_m=(0, 0, -2.5)))
    v.step(1.1)
    assert v.request_mode(OFFBOARD.main).result == MavResult.TEMPORARILY_REJECTED
    v.set_offboard_setpoint(OffboardSetpoint(p_ned_m=(0, 0, -2.5)))
    assert v.request_mode(OFFBOARD.main).ok and v.mode == OFFBOARD


def test_takeoff_to_mis_takeoff_alt_then_loiter_with_landed_states():
    v = booted(MIS_TAKEOFF_ALT=3.0)
    assert v.command_arm().ok
    assert v.command_takeoff().ok  # NaN altitude -> MIS_TAKEOFF_ALT
    seen = []
    while v.mode != HOLD and v.time_s < 20.0:
        seen.append(v.landed_state)
        v.step(TICK_S)
    assert v.mode == HOLD
    assert seen[0] == LandedState.ON_GROUND and LandedState.TAKEOFF in seen
    v.step(5.0)
    assert v.landed_state == LandedState.IN_AIR
    assert v.state.position_ned_m == pytest.approx([0.0, 0.0, -3.0], abs=0.05)
    # Climb rate is limited by MPC_TKO_SPEED (1.5 m/s) during takeoff.


def test_takeoff_to_commanded_amsl_altitude():
    v = booted()
    v.command_arm()
    assert v.command_takeoff(altitude_amsl_m=488.0 + 6.0).ok
    assert v.run_until(lambda s: s.mode == HOLD, 20.0)
    v.step(4.0)
    assert v.state.position_ned_m[2] == pytest.approx(-6.0, abs=0.05)


def test_takeoff_climb_rate_respects_mpc_tko_speed():
    v = booted(MIS_TAKEOFF_ALT=8.0)
    v.command_arm()
    v.command_takeoff()
    vz = []
    while v.mode == TAKEOFF and v.time_s < 20:
        v.step(0.02)
        vz.append(v.state.velocity_ned_m_s[2])
    assert -min(vz) <= 1.5 * 1.05  # velocity setpoint clipped at MPC_TKO_SPEED, small lag


def test_land_then_auto_disarm_two_seconds_after_touchdown():
    v = booted()
    v.command_arm()
    v.command_takeoff()
    assert v.run_until(lambda s: s.mode == HOLD, 15.0)
    assert v.command_land().ok
    states = set()
    touchdown_s = None
    while v.armed and v.time_s < 60:
        states.add(v.landed_state)
        if touchdown_s is None and v.landed_state == LandedState.ON_GROUND:
            touchdown_s = v.time_s
        v.step(0.02)
    assert LandedState.LANDING in states
    assert not v.armed and touchdown_s is not None
    assert v.time_s - touchdown_s == pytest.approx(2.0, abs=0.05)  # COM_DISARM_LAND
    assert "Disarmed by landing" in texts(v)
    assert v.state.position_ned_m[2] == 0.0


def test_auto_disarm_ten_seconds_after_arming_without_takeoff():
    v = booted()
    v.command_arm()
    t_arm = v.time_s
    assert v.run_until(lambda s: not s.armed, 15.0, dt_s=0.01)
    assert v.time_s - t_arm == pytest.approx(10.0, abs=0.02)  # COM_DISARM_PRFLT
    assert "Disarmed by auto preflight disarming" in texts(v)


def test_offboard_loss_falls_back_to_posctl_after_com_of_loss_t():
    v = airborne()
    last_sp_s = v.last_offboard_setpoint_s
    assert v.run_until(lambda s: s.mode != OFFBOARD, 3.0, dt_s=0.004)
    assert v.mode == POSCTL and v.failsafe
    # The switch happens in the first physics step (4 ms) after COM_OF_LOSS_T (1 s) without setpoints.
    switched_s, mode = v.mode_changes[-1]
    assert mode == POSCTL
    assert 1.0 < switched_s - last_sp_s <= 1.0 + 0.004 + 1e-6
    assert "Failsafe activated" in texts(v)
    assert v.system_status == 5  # CRITICAL
    assert v.user_mode == OFFBOARD  # PX4 keeps the user's intention
    # POSCTL without sticks holds where it was.
    p0 = v.state.position_ned_m
    v.step(5.0)
    assert np.abs(v.state.position_ned_m - p0).max() < 0.1
    # PX4's mode fallback clears with its condition: a fresh stream brings OFFBOARD back by itself.
    v.set_offboard_setpoint(OffboardSetpoint(p_ned_m=(0, 0, -5)))
    v.step(0.01)
    assert v.mode == OFFBOARD and not v.failsafe and v.system_status == 4


def test_offboard_loss_then_user_mode_change_is_a_takeover():
    v = airborne()
    assert v.run_until(lambda s: s.mode == POSCTL, 3.0)
    assert v.request_mode(HOLD.main, HOLD.sub).ok
    assert v.mode == HOLD and v.user_mode == HOLD and not v.failsafe
    v.set_offboard_setpoint(OffboardSetpoint(p_ned_m=(0, 0, -5)))
    v.step(0.1)
    assert v.mode == HOLD  # a returning stream no longer matters: the user chose Hold


@pytest.mark.parametrize(("action", "mode"), [(4, LAND), (5, HOLD), (3, RTL)])
def test_offboard_loss_action_is_configurable(action, mode):
    v = airborne(COM_OBL_RC_ACT=action)
    assert v.run_until(lambda s: s.mode != OFFBOARD, 3.0)
    assert v.mode == mode


def test_after_failsafe_landing_and_disarm_the_user_mode_is_shown_again():
    # NOTES.md: "After disarm the heartbeat shows the remembered mode again".
    v = airborne(altitude_m=2.0, COM_OBL_RC_ACT=4)
    assert v.run_until(lambda s: not s.armed, 30.0)
    assert v.mode == OFFBOARD and not v.failsafe


def test_rtl_climbs_returns_and_lands_at_home():
    v = airborne(altitude_m=4.0, RTL_RETURN_ALT=8.0)
    stream(v, OffboardSetpoint(p_ned_m=(15.0, 5.0, -4.0), yaw_rad=0.0), 10.0)
    assert v.command_rtl().ok and v.mode == RTL
    max_height = 0.0
    left_before_climbed = False
    while v.armed and v.time_s < 120:
        p = v.state.position_ned_m
        max_height = max(max_height, -p[2])
        if -p[2] < 7.5 and np.hypot(p[0] - 15, p[1] - 5) > 1.0 and max_height < 7.5:
            left_before_climbed = True
        v.step(0.05)
    assert not v.armed
    assert max_height == pytest.approx(8.0, abs=0.3)
    assert not left_before_climbed  # climb first, then return
    assert np.hypot(*v.state.position_ned_m[:2]) < 0.5
    assert v.state.position_ned_m[2] == 0.0


def test_offboard_follows_position_velocity_yaw_setpoints():
    v = airborne()
    sp = OffboardSetpoint(p_ned_m=(4.0, -3.0, -6.0), yaw_rad=math.radians(90))
    stream(v, sp, 10.0)
    s = v.state
    assert s.position_ned_m == pytest.approx([4.0, -3.0, -6.0], abs=0.03)
    assert s.yaw_rad == pytest.approx(math.radians(90), abs=0.01)
    # Velocity-only setpoint (position ignored): flies at 2 m/s east.
    stream(v, OffboardSetpoint(v_ned_m_s=(0.0, 2.0, 0.0), yaw_rad=math.radians(90)), 6.0)
    assert v.state.velocity_ned_m_s == pytest.approx([0.0, 2.0, 0.0], abs=0.05)


def test_offboard_yaw_rate_setpoint_turns_at_that_rate():
    v = airborne()
    sp = OffboardSetpoint(p_ned_m=(0, 0, -5), yaw_rate_rad_s=math.radians(30))
    stream(v, sp, 2.0)
    y0, t0 = v.state.yaw_rad, v.time_s
    stream(v, sp, 2.0)
    rate = ((v.state.yaw_rad - y0 + math.pi) % (2 * math.pi) - math.pi) / (v.time_s - t0)
    assert rate == pytest.approx(math.radians(30), rel=0.03)


def test_invalid_setpoint_is_ignored_and_counted():
    v = booted()
    assert not v.set_offboard_setpoint(OffboardSetpoint(p_ned_m=(1.0, math.nan, -2.0)))
    assert v.offboard_setpoints_invalid == 1 and not v.offboard_signal_ok


def test_fault_deny_offboard_and_reject_arming_counts():
    v = booted()
    v.reject_arming(1)
    first = v.command_arm()
    assert first.result == MavResult.TEMPORARILY_REJECTED and "fault injection" in first.text
    assert v.command_arm().ok
    v.deny_offboard(2)
    v.set_offboard_setpoint(OffboardSetpoint(p_ned_m=(0, 0, -2)))
    results = [v.request_mode(OFFBOARD.main).result for _ in range(3)]
    assert results == [
        MavResult.TEMPORARILY_REJECTED,
        MavResult.TEMPORARILY_REJECTED,
        MavResult.ACCEPTED,
    ]


def test_pilot_mode_change_takes_over_from_offboard():
    v = airborne()
    v.pilot_mode_change(POSCTL)
    assert v.mode == POSCTL and v.user_mode == POSCTL and not v.failsafe
    stream(v, OffboardSetpoint(p_ned_m=(5, 0, -5)), 2.0)  # setpoints no longer steer it
    assert abs(v.state.position_ned_m[0]) < 0.1


def test_disarm_in_air_refused_unless_forced():
    v = airborne()
    out = v.command_disarm()
    assert out.result == MavResult.TEMPORARILY_REJECTED and v.armed
    assert v.command_disarm(force=True).ok and not v.armed


def test_gps_loss_in_flight_lands():
    v = airborne()
    v.set_gps_fault(True)
    stream(v, OffboardSetpoint(p_ned_m=(0, 0, -5)), 0.5)
    assert v.mode == LAND and v.failsafe


def test_local_global_round_trip_and_scale():
    v = SimVehicle(home_lat_lon_alt=(10.0, 20.0, 100.0))
    p = np.array([120.0, -45.0, -7.5])
    np.testing.assert_allclose(v.global_to_local(*v.local_to_global(p)), p, atol=1e-6)
    lat, lon, alt = v.local_to_global(np.array([111.0, 0.0, 0.0]))
    # PX4's projection is on a 6371 km sphere: 1 deg of latitude is 111.195 km
    assert (lat - 10.0) == pytest.approx(111.0 / (6371000.0 * np.pi / 180.0), rel=1e-9)
    assert alt == 100.0


def test_step_keeps_fixed_physics_rate_with_remainders():
    v = SimVehicle()
    for _ in range(10):
        v.step(0.003)  # 3 ms < 4 ms physics step: remainders accumulate
    assert v.time_s == pytest.approx(0.028)  # 7 whole 4 ms steps out of 30 ms
    with pytest.raises(VehicleConfigError, match="dt_s"):
        v.step(-1.0)
    with pytest.raises(VehicleConfigError, match="physics_rate_hz"):
        VehicleConfig(physics_rate_hz=50.0)


def test_start_hovering_skips_boot_and_takeoff():
    v = SimVehicle()
    v.start_hovering(np.array([2.0, -1.0, -4.0]), yaw_rad=0.5)
    s = v.state
    assert s.armed and s.mode == HOLD and s.landed_state == LandedState.IN_AIR and s.home_set
    v.step(3.0)
    # Starts in equilibrium (hover thrust, level): it stays put to within millimetres.
    assert v.state.position_ned_m == pytest.approx([2.0, -1.0, -4.0], abs=0.005)
    assert v.state.yaw_rad == pytest.approx(0.5, abs=1e-3)
    v.set_offboard_setpoint(OffboardSetpoint(p_ned_m=(2.0, -1.0, -4.0), yaw_rad=0.5))
    assert v.request_mode(OFFBOARD.main).ok
    with pytest.raises(VehicleConfigError, match="above the ground"):
        SimVehicle().start_hovering(np.array([0.0, 0.0, 0.0]))


def test_estimator_drift_moves_the_truth_not_the_estimate():
    # With drift, PX4 holds its *estimate* on the setpoint, so the true position wanders by
    # minus the bias (NOTES.md: local NED drifts about +-0.3 m at rest in SITL).
    from darhp.sim.vehicle.px4 import EstimatorParams

    v = SimVehicle(
        VehicleConfig(estimator=EstimatorParams(drift_std_m=0.3, drift_period_s=30.0, seed=2))
    )
    v.start_hovering(np.array([0.0, 0.0, -5.0]))
    offsets = []
    for _ in range(30):
        v.step(1.0)
        est = v.estimated_position_ned_m
        # The bias is smooth (periods 30-90 s, rate < 0.15 m/s); the P position loop
        # (MPC_XY_P ~ 1/s) lags such a ramp by about rate / gain, so the estimate stays
        # within 0.15 m of the setpoint.
        assert est == pytest.approx([0.0, 0.0, -5.0], abs=0.15)
        offsets.append(v.state.position_ned_m - est)
    offsets = np.abs(np.array(offsets))
    assert offsets.max() > 0.3  # the truth really moved
    assert offsets.max() < 3 * 0.3 * math.sqrt(3)  # bound of the three-sinusoid sum, shifted
    default = SimVehicle()
    default.start_hovering(np.array([0.0, 0.0, -5.0]))
    default.step(2.0)
    np.testing.assert_array_equal(default.estimated_position_ned_m, default.state.position_ned_m)
