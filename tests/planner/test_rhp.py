"""RecedingHorizonPlanner: replan triggers, the end-to-end pipeline, fallbacks, determinism."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from darhp.planner.cloud import RgbCloud
from darhp.planner.config import PlannerConfig
from darhp.planner.errors import InputError
from darhp.planner.geometry import Pose, StampedPose, VehicleState
from darhp.planner.outcomes import Constraint, Note, Safety, Trigger
from darhp.planner.rhp import RecedingHorizonPlanner
from darhp.planner.smoothing import SmoothingParams

V_ACTOR = np.array([0.8, 0.0, 0.0])


def history(now_s, v=V_ACTOR, p0=(0.0, 0.0, 0.0), n=10, rate_hz=10.0):
    """N observations up to now_s of an actor at p0 + v t (body origin at the feet)."""
    out = []
    for k in range(n):
        t = now_s - (n - 1 - k) / rate_hz
        out.append(StampedPose(t, Pose.from_xyz_yaw(np.asarray(p0) + v * t, 0.0)))
    return out


def vehicle_at(p, v=(0.0, 0.0, 0.0), yaw=np.pi):
    return VehicleState(np.asarray(p, float), np.asarray(v, float), np.zeros(3), yaw)


def on_plan(plan, t):
    sp = plan.sample(t)
    return VehicleState(sp.p_enu_m, sp.v_enu_m_s, sp.a_enu_m_s2, sp.yaw_rad)


START = vehicle_at([5.0, 0.0, 3.0])


# ------------------------------------------------------------------------- triggers (no map)
def test_first_step_plans_a_plain_chase_without_map():
    rhp = RecedingHorizonPlanner(PlannerConfig())
    res = rhp.step(history(0.0), 0.0, START)
    assert res.replanned and res.error is None
    assert res.triggers == (Trigger.NO_PLAN,)
    assert not rhp.has_map and res.plan is not None and res.plan.report.lambda_detect == 0.0
    plan = res.plan
    assert plan is not None and plan.report.lambda_detect == 0.0
    np.testing.assert_allclose(plan.times_s, [0, 1, 2, 3, 4])
    assert plan.viewpoints_enu_m.shape == (4, 3) and plan.report.actor_p_enu_m.shape == (4, 3)
    # plain chase: the DAG only minimises travel, so from the east the drone stays east (azimuth 0)
    assert plan.report.indices == (0, 0, 0, 0)


def test_no_replan_while_prediction_holds_then_age_triggers():
    cfg = PlannerConfig()  # max age 0.5 * 4 s = 2 s
    rhp = RecedingHorizonPlanner(cfg)
    first = rhp.step(history(0.0), 0.0, START).plan
    assert first is not None
    for now in (0.5, 1.0, 1.9):
        res = rhp.step(history(now), now, on_plan(first, now))
        assert not res.replanned and res.plan is first and res.error is None
        assert res.accumulated_error_m == pytest.approx(0.0, abs=1e-9)  # perfectly predicted
        assert res.triggers == () and res.notes == ()
    res = rhp.step(history(2.1), 2.1, on_plan(first, 2.1))
    assert res.replanned and res.triggers == (Trigger.PLAN_AGE,)
    assert res.plan is not None and res.plan.t0_s == 2.1


def test_accumulated_error_over_threshold_replans_and_under_does_not():
    cfg = PlannerConfig(replan_error_threshold_m=1.0)
    rhp = RecedingHorizonPlanner(cfg)
    rhp.step(history(0.0), 0.0, START)
    # the actor stops at t = 0 (predicted to walk on at 0.8 m/s): error of obs k is 0.08 k m
    stopped = history(0.0)
    hist = list(stopped)
    totals = []
    replans = []
    for k in range(1, 6):
        hist.append(StampedPose(0.1 * k, stopped[-1].pose))
        plan = rhp.plan
        assert plan is not None
        res = rhp.step(hist, 0.1 * k, on_plan(plan, 0.1 * k))
        totals.append(res.accumulated_error_m)
        replans.append(res.replanned)
    expect = np.cumsum(0.08 * np.arange(1, 6))  # 0.08, 0.24, 0.48, 0.80, 1.20
    np.testing.assert_allclose(totals, expect, atol=1e-9)
    assert replans[:4] == [False] * 4  # 0.80 m <= 1 m
    assert replans[4] is True  # 1.20 m > 1 m
    assert rhp.accumulated_error_m == 0.0  # reset with the new plan


def test_time_going_backwards_replans():
    rhp = RecedingHorizonPlanner(PlannerConfig())
    rhp.step(history(5.0), 5.0, START)
    res = rhp.step(history(4.0), 4.0, START)
    assert res.replanned and Trigger.TIME_BACKWARDS in res.triggers


def test_no_observations_reports_without_raising():
    rhp = RecedingHorizonPlanner(PlannerConfig())
    res = rhp.step([], 0.0, START)
    assert not res.replanned and res.plan is None and res.error == "no actor observations"
    assert rhp.counters["no_observations"] == 1


def test_stale_history_is_reported_and_the_actor_held():
    rhp = RecedingHorizonPlanner(PlannerConfig())
    res = rhp.step(history(0.0), 3.0, START)
    assert res.replanned and res.plan is not None
    assert Note.STALE_OBSERVATIONS in res.plan.report.notes and res.plan.report.prediction.stale
    np.testing.assert_allclose(
        res.plan.report.actor_p_enu_m[:, :2], 0.0, atol=1e-9
    )  # held at the last fix


def test_messy_observations_are_reported_in_the_plan():
    hist = history(1.0)
    hist = [hist[3], *hist[:3], *hist[4:], hist[-1]]  # one arrives late, the newest twice
    wild = StampedPose(hist[5].stamp_s + 0.01, Pose.from_xyz_yaw([30.0, 0.0, 0.0], 0.0))
    res = RecedingHorizonPlanner(PlannerConfig()).step([*hist, wild], 1.0, START)
    assert res.plan is not None
    fit = res.plan.report.prediction
    assert (fit.n_outliers, fit.n_duplicates) == (1, 1) and fit.n_out_of_order == 2
    np.testing.assert_allclose(fit.v_enu_m_s, V_ACTOR, atol=1e-9)
    assert Note.PREDICTION_CLEANED in res.notes and res.notes == res.plan.report.notes


def test_bad_inputs_raise():
    rhp = RecedingHorizonPlanner(PlannerConfig())
    with pytest.raises(TypeError, match="VehicleState"):
        rhp.step(history(0.0), 0.0, np.zeros(3))  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="StampedPose"):
        rhp.step([(0.0, np.zeros(3))], 0.0, START)  # type: ignore[list-item]
    with pytest.raises(InputError, match="not finite"):
        rhp.step(history(0.0), float("nan"), START)
    with pytest.raises(TypeError, match="RgbCloud"):
        rhp.set_map(np.zeros((10, 3)))  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="PlannerConfig"):
        RecedingHorizonPlanner({})  # type: ignore[arg-type]


# -------------------------------------------------------------- trajectory and continuity
def test_trajectory_starts_at_the_vehicle_state_and_viewpoints_sit_on_the_spheres():
    cfg = PlannerConfig()
    rhp = RecedingHorizonPlanner(cfg)
    veh = VehicleState(
        np.array([5.0, 1.0, 3.0]), np.array([0.5, -0.2, 0.1]), np.array([0.1, 0.0, 0.0]), 2.5
    )
    plan = rhp.step(history(0.0), 0.0, veh).plan
    assert plan is not None and plan.report.initial_state_source == "vehicle"
    sp = plan.sample(0.0)
    np.testing.assert_allclose(sp.p_enu_m, veh.p_enu_m, atol=1e-6)
    np.testing.assert_allclose(sp.v_enu_m_s, veh.v_enu_m_s, atol=1e-6)
    np.testing.assert_allclose(sp.a_enu_m_s2, veh.a_enu_m_s2, atol=1e-6)
    assert sp.yaw_rad == pytest.approx(2.5)
    np.testing.assert_allclose(plan.report.root_enu_m, veh.p_enu_m)
    with pytest.raises(ValueError, match="read-only"):  # plans are shared between threads
        plan.viewpoints_enu_m[0, 0] = 1.0
    with pytest.raises(ValueError, match="read-only"):
        plan.report.scores[0][0] = 1.0
    # predicted actor centres: the constant-velocity track raised by target_height_m
    th = cfg.view_sphere.target_height_m
    truth = np.array([V_ACTOR * t + [0, 0, th] for t in plan.times_s[1:]])
    np.testing.assert_allclose(plan.report.actor_p_enu_m, truth, atol=1e-9)
    d = np.linalg.norm(plan.viewpoints_enu_m - plan.report.actor_p_enu_m, axis=1)
    np.testing.assert_allclose(d, cfg.view_sphere.r_d_m, atol=1e-9)
    # consecutive viewpoints within r_max
    steps = np.linalg.norm(
        np.diff(np.vstack([plan.report.root_enu_m, plan.viewpoints_enu_m]), axis=0), axis=1
    )
    assert np.all(steps <= cfg.r_max_m)
    # the yaw ends up pointing at the actor (90 deg/s is enough to turn within the horizon)
    end = plan.sample(plan.t_end_s)
    look = plan.report.actor_p_enu_m[-1] - end.p_enu_m
    err = (end.yaw_rad - np.arctan2(look[1], look[0]) + np.pi) % (2 * np.pi) - np.pi
    assert abs(err) < 0.1


def test_next_plan_starts_from_the_plan_when_tracked_else_from_the_vehicle():
    cfg = PlannerConfig()
    rhp = RecedingHorizonPlanner(cfg)
    first = rhp.step(history(0.0), 0.0, START).plan
    assert first is not None
    tracked = on_plan(first, 2.5)
    nudged = VehicleState(
        tracked.p_enu_m + np.array([0.3, 0, 0]), tracked.v_enu_m_s + 0.2, np.zeros(3), 0.0
    )
    second = rhp.step(history(2.5), 2.5, nudged).plan  # within tracking_tolerance_m = 1 m
    assert second is not None and second.report.initial_state_source == "plan"
    np.testing.assert_allclose(second.sample(2.5).p_enu_m, first.sample(2.5).p_enu_m, atol=1e-6)
    np.testing.assert_allclose(second.sample(2.5).v_enu_m_s, first.sample(2.5).v_enu_m_s, atol=1e-6)
    pushed = vehicle_at(tracked.p_enu_m + np.array([0, 2.0, 0]))
    third = rhp.step(history(5.0), 5.0, pushed).plan
    assert third is not None and third.report.initial_state_source == "vehicle"
    np.testing.assert_allclose(third.sample(5.0).p_enu_m, pushed.p_enu_m, atol=1e-6)


def test_injected_timer_measures_every_stage_and_default_timer_reads_zero():
    ticks = itertools.count()
    rhp = RecedingHorizonPlanner(PlannerConfig(), timer=lambda: 0.001 * next(ticks))
    plan = rhp.step(history(0.0), 0.0, START).plan
    assert plan is not None
    stages = (
        "predict",
        "render_score",
        "dag",
        "qp",
        "safety",
        "yaw",
    )  # the laps partition the replan
    assert all(plan.report.timings_ms[s] > 0 for s in stages if s != "render_score")
    assert plan.report.timings_ms["render_score"] == 0.0  # no map: nothing rendered
    assert plan.report.timings_ms["total"] == pytest.approx(
        sum(plan.report.timings_ms[s] for s in stages)
    )
    plain = RecedingHorizonPlanner(PlannerConfig()).step(history(0.0), 0.0, START).plan
    assert plain is not None and all(v == 0.0 for v in plain.report.timings_ms.values())


# ----------------------------------------------------------------------------- fallbacks
def test_relaxed_r_max_when_the_path_is_just_out_of_reach():
    # the actor walks at 2.4 m/s: staying on azimuth 0 needs 2.4 m steps, the first step
    # from 8 m east of the actor about 5.6 m: over r_max = 5 m, within 1.5 * 5 m
    rhp = RecedingHorizonPlanner(PlannerConfig())
    v = np.array([2.4, 0.0, 0.0])
    res = rhp.step(history(0.0, v=v), 0.0, vehicle_at([-8.0, 0.0, 3.0]))
    assert res.replanned and res.plan is not None
    assert Note.R_MAX_RELAXED in res.plan.report.notes and res.plan.report.r_max_m == 7.5
    assert rhp.counters["dag_relaxed"] == 1


def test_catch_up_when_far_away_without_a_plan():
    cfg = PlannerConfig()
    rhp = RecedingHorizonPlanner(cfg)
    res = rhp.step(history(0.0), 0.0, vehicle_at([40.0, 0.0, 3.0]))
    assert res.replanned and res.error is None and Note.CATCH_UP in res.notes
    assert res.plan is not None and res.plan.report.indices == (
        -1,
        -1,
        -1,
        -1,
    )  # not views: a path to them
    assert rhp.counters["dag_catch_up"] == 1
    # waypoints spaced by the catch-up speed, ramping up from rest at a_max / 2: the curve
    # stays within the QP's speed limit (a soft limit, checked here densely)
    t = np.linspace(0.0, 4.0, 401)
    v = res.plan.trajectory.velocity(t)
    assert np.linalg.norm(v, axis=1).max() <= 1.05 * cfg.catch_up_speed_m_s
    ramp = 0.5 * cfg.smoothing.a_max_m_s2
    t_ramp = cfg.catch_up_speed_m_s / ramp
    flown = 0.5 * ramp * t_ramp**2 + cfg.catch_up_speed_m_s * (4.0 - t_ramp)  # 12 m in 4 s
    assert res.plan.sample(4.0).p_enu_m[0] == pytest.approx(
        40.0 - flown, abs=0.5
    )  # heading for the actor


def test_an_actor_seen_far_away_is_caught_up_not_kept_behind():
    rhp = RecedingHorizonPlanner(PlannerConfig())
    first = rhp.step(history(0.0), 0.0, START).plan
    assert first is not None
    # the actor is suddenly seen 40 m away: the error trigger fires, no view within 7.5 m;
    # the previous plan still covers now but flies the wrong way: never keep it (issue 12)
    jumped = history(1.0)[:-3] + history(1.0, p0=(40.0, 0.0, 0.0))[-3:]
    res = rhp.step(jumped, 1.0, on_plan(first, 1.0))
    assert res.replanned and res.plan is not first and res.error is None
    assert (
        res.infeasible is not None
        and res.infeasible.constraint is Constraint.R_MAX
        and res.infeasible.step == 1
    )
    assert res.plan is not None and Note.CATCH_UP in res.plan.report.notes
    assert rhp.counters["dag_failed_kept_plan"] == 0


def test_catch_up_when_the_previous_plan_has_expired():
    rhp = RecedingHorizonPlanner(PlannerConfig())
    first = rhp.step(history(0.0), 0.0, START).plan
    assert first is not None
    # 10 s later (the plan ended at 4 s) the actor is 40 m away: no point keeping the old plan
    res = rhp.step(history(10.0, p0=(40.0, 0.0, 0.0)), 10.0, on_plan(first, 10.0))
    assert res.replanned and res.error is None and Note.CATCH_UP in res.notes
    assert res.plan is not None and res.plan.t0_s == 10.0


def test_qp_failure_keeps_the_previous_plan(monkeypatch):
    import darhp.planner.rhp as rhp_mod

    rhp = RecedingHorizonPlanner(PlannerConfig())
    first = rhp.step(history(0.0), 0.0, START).plan
    assert first is not None
    real = rhp_mod.SplineSmoother.smooth_trusted  # the entry the planner solves through

    def failing(self, *args, **kwargs):  # the real solve, reported as failed (fault injection)
        res = real(self, *args, **kwargs)
        return dataclasses.replace(
            res,
            ok=False,
            status="primal_infeasible",
            trajectory=None,
            detail="x: primal_infeasible (injected)",
        )

    monkeypatch.setattr(rhp_mod.SplineSmoother, "smooth_trusted", failing)
    res = rhp.step(history(2.5), 2.5, on_plan(first, 2.5))  # age trigger
    assert not res.replanned and res.plan is first
    assert (
        res.error is not None
        and "smoothing QP failed (x: primal_infeasible (injected))" in res.error
    )
    assert rhp.counters["qp_failed_kept_plan"] == 1
    monkeypatch.setattr(rhp_mod.SplineSmoother, "smooth_trusted", real)
    res = rhp.step(history(2.6), 2.6, on_plan(first, 2.6))  # the trigger was kept: retried
    assert res.replanned and res.plan is not None and res.plan.t0_s == 2.6


def test_solver_that_does_not_converge_falls_back_to_a_hold_and_says_so(monkeypatch):
    # the chase needs more than 0.5 m/s, so the closed form breaks the limit and the QP runs
    # (the active set's rounds do not verify; its dual method, which would, is off here);
    # one ProxQP iteration cannot reach 1e-7 for it: a real, unmodified solver failure;
    # braking to a hover where the vehicle is (here: at rest) still solves
    from darhp.planner import smoothing

    monkeypatch.setattr(smoothing, "_ACTIVE_SET_DUAL_STEPS", 0)
    one_iter = SmoothingParams(qp_max_iter=1, v_max_m_s=0.5)
    rhp = RecedingHorizonPlanner(PlannerConfig(smoothing=one_iter))
    res = rhp.step(history(0.0), 0.0, START)
    assert res.infeasible is not None and res.infeasible.constraint is Constraint.QP
    assert Note.HOLD in res.notes
    assert (
        res.plan is not None
        and res.plan.safety is Safety.HOLD
        and res.plan.report.indices == (-1,) * 4
    )
    np.testing.assert_allclose(
        res.plan.trajectory.position(res.plan.times_s), np.tile(START.p_enu_m, (5, 1)), atol=1e-3
    )
    # a moving start cannot be braked in one iteration either: no plan at all, hold
    moving = vehicle_at([5.0, 0.0, 3.0], v=(2.0, -1.0, 0.5))
    res = RecedingHorizonPlanner(PlannerConfig(smoothing=one_iter)).step(history(0.0), 0.0, moving)
    if res.plan is None:
        assert res.hold and res.error is not None and "no safe plan" in res.error
    else:
        assert res.plan.safety is Safety.HOLD


# -------------------------------------------------------- detectability (rendered scene)
WHITE = (235, 235, 235)
DARK = (35, 30, 30)


def wall_scene(rng: np.random.Generator) -> RgbCloud:
    """Grey ground; a white wall 7 m north of the origin and a dark wall 7 m south, both
    40 m long and 12 m high. A white actor at the origin is hard to see against the north
    wall (viewed from the south) and easy against the south one (viewed from the north)."""
    n_g, n_w = 12_000, 14_000
    g = np.column_stack([rng.uniform(-20, 20, (n_g, 2)), np.zeros(n_g)])
    g_rgb = np.full((n_g, 3), 110.0)
    parts, cols = [g], [g_rgb]
    for y, col in ((7.0, WHITE), (-7.0, DARK)):
        w = np.column_stack([rng.uniform(-20, 20, n_w), np.full(n_w, y), rng.uniform(0, 12, n_w)])
        parts.append(w)
        cols.append(np.tile(col, (n_w, 1)).astype(float))
    rgb = np.clip(np.concatenate(cols) + rng.normal(0, 4, (n_g + 2 * n_w, 3)), 0, 255)
    return RgbCloud(np.concatenate(parts).astype(np.float32), rgb.astype(np.uint8))


def white_actor(rng: np.random.Generator) -> RgbCloud:
    n = 2000
    a = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(0, 1.8, n)
    xyz = np.column_stack([0.25 * np.cos(a), 0.25 * np.sin(a), z])
    rgb = np.clip(np.tile(WHITE, (n, 1)) + rng.normal(0, 4, (n, 3)), 0, 255)
    return RgbCloud(xyz.astype(np.float32), rgb.astype(np.uint8))


@pytest.fixture(scope="module")
def scene():
    """(map cloud, actor cloud, the map prepared once for the default render and clearance
    settings)."""
    from darhp.planner.rhp import prepare_map

    rng = np.random.default_rng(3)
    bg = wall_scene(rng)
    return bg, white_actor(rng), prepare_map(bg, PlannerConfig())


def planner_with_scene(scene, **cfg):
    rhp = RecedingHorizonPlanner(PlannerConfig(**cfg))
    rhp.set_prepared_map(scene[2])  # = set_map(scene[0]), without preparing it again
    rhp.set_actor_cloud(scene[1])
    return rhp


STILL = np.zeros(3)


def test_default_lambda_prefers_the_dark_background_and_lambda_0_does_not(scene):
    da = planner_with_scene(scene).step(history(0.0, v=STILL), 0.0, START)
    plain = planner_with_scene(scene, lambda_detect=0.0).step(history(0.0, v=STILL), 0.0, START)
    assert da.plan is not None and plain.plan is not None
    assert da.triggers == (Trigger.NO_PLAN, Trigger.NEW_MAP, Trigger.NEW_ACTOR_CLOUD)
    assert (
        da.plan.report.lambda_detect == PlannerConfig().lambda_detect > 0
        and plain.plan.report.lambda_detect == 0.0
    )
    assert Note.PLAIN_CHASE in plain.plan.report.notes and Note.PLAIN_CHASE in plain.notes
    # plain RHP stays east (shortest travel); DA-RHP moves round to the north
    assert plain.plan.report.indices == (0, 0, 0, 0)
    assert np.all(np.isnan(plain.plan.report.scores[0]))  # not scored at all
    assert da.plan.viewpoints_enu_m[-1, 1] > 3.0
    assert da.plan.report.indices != plain.plan.report.indices
    assert (
        da.plan.report.chosen_scores.mean()
        > plain_scores(da.plan, plain.plan.report.indices).mean()
    )


def test_known_answer_scores_and_only_reachable_candidates_are_rendered(scene):
    everything = (
        planner_with_scene(scene, score_all_viewpoints=True)
        .step(history(0.0, v=STILL), 0.0, START)
        .plan
    )
    lazy = planner_with_scene(scene).step(history(0.0, v=STILL), 0.0, START).plan
    assert everything is not None and lazy is not None
    # the scene's known answer: from the north (y > 0) the white actor is seen against the
    # dark wall and scores far above the views from the south (white wall behind it)
    for cand, sc in zip(everything.report.candidates_enu_m, everything.report.scores):
        assert not np.any(np.isnan(sc))
        north = sc[cand[:, 1] > 1.0]
        south = sc[cand[:, 1] < -1.0]
        assert north.min() > 2.0 * south.max()
    # scoring only what the DAG can reach changes nothing but the work
    assert (
        lazy.report.indices == everything.report.indices
        and lazy.report.dag_cost == everything.report.dag_cost
    )
    scored = np.concatenate([~np.isnan(s) for s in lazy.report.scores])
    assert 0 < scored.sum() < scored.size
    # the root is 5 m east of the actor: step 1 can only reach the 3 eastern candidates
    assert np.count_nonzero(~np.isnan(lazy.report.scores[0])) == 3
    for a, b in zip(lazy.report.scores, everything.report.scores):
        ok = ~np.isnan(a)
        np.testing.assert_array_equal(a[ok], b[ok])
    assert not np.any(np.isnan(lazy.report.chosen_scores))


def plain_scores(plan, indices):
    return np.array([s[i] for s, i in zip(plan.report.scores, indices)])


def test_new_map_and_cleared_map_trigger_replans(scene):
    rhp = planner_with_scene(scene)
    first = rhp.step(history(0.0, v=STILL), 0.0, START).plan
    assert first is not None
    assert not rhp.step(history(0.5, v=STILL), 0.5, on_plan(first, 0.5)).replanned
    rhp.set_map(None)
    res = rhp.step(history(0.6, v=STILL), 0.6, on_plan(first, 0.6))
    assert res.replanned and res.triggers == (Trigger.MAP_CLEARED,) and not rhp.has_map
    assert res.plan is not None and res.plan.report.lambda_detect == 0.0
    rhp.set_map(scene[0])
    res = rhp.step(history(0.7, v=STILL), 0.7, on_plan(res.plan, 0.7))
    assert res.replanned and res.triggers == (Trigger.NEW_MAP,) and res.plan is not None
    assert res.plan.report.lambda_detect == PlannerConfig().lambda_detect


def test_prepared_map_handover_equals_set_map(scene):
    a = planner_with_scene(scene).step(history(0.0), 0.0, START).plan
    rhp = RecedingHorizonPlanner(PlannerConfig())
    rhp.set_map(scene[0])
    rhp.set_actor_cloud(scene[1])
    res = rhp.step(history(0.0), 0.0, START)
    assert res.plan is not None and a is not None and Trigger.NEW_MAP in res.triggers
    assert res.plan.report.indices == a.report.indices
    np.testing.assert_array_equal(res.plan.report.scores[0], a.report.scores[0])
    with pytest.raises(TypeError, match="PreparedBackground"):
        rhp.set_prepared_map(scene[0])  # type: ignore[arg-type]


def test_same_inputs_give_the_same_plan(scene):
    a = planner_with_scene(scene).step(history(0.0), 0.0, START).plan
    b = planner_with_scene(scene).step(history(0.0), 0.0, START).plan
    assert a is not None and b is not None
    assert a.report.indices == b.report.indices
    for x, y in zip(a.report.scores, b.report.scores):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a.trajectory.coefficients, b.trajectory.coefficients)
    np.testing.assert_array_equal(a.yaw.yaw_rad, b.yaw.yaw_rad)
    for name in {f.name for f in dataclasses.fields(a)} - {"trajectory", "yaw", "report"}:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    report_fields = {f.name for f in dataclasses.fields(a.report)} - {
        "candidates_enu_m",
        "scores",
        "timings_ms",
        "prediction",
        "pieces",
    }
    for name in report_fields:
        np.testing.assert_array_equal(getattr(a.report, name), getattr(b.report, name))
    assert a.report.pieces == b.report.pieces
    for f in dataclasses.fields(a.report.prediction):
        np.testing.assert_array_equal(
            getattr(a.report.prediction, f.name), getattr(b.report.prediction, f.name)
        )


def test_closed_loop_with_perfect_tracking_gives_continuous_setpoints():
    # 30 s of an actor on a 10 m circle at 1.3 m/s, observed at 10 Hz, a service stepping
    # the planner at 10 Hz and a vehicle that flies the setpoints exactly: every replan
    # joins the previous plan without a jump, no step fails, and the drone keeps close.
    rhp = RecedingHorizonPlanner(PlannerConfig())
    w = 1.3 / 10.0

    def actor(t):
        return np.array([10 * np.cos(w * t), 10 * np.sin(w * t), 0.0])

    obs = []
    veh = vehicle_at([15.0, 0.0, 3.0])
    replans = 0
    for k in range(301):
        now = 0.1 * k
        obs = [*obs[-19:], StampedPose(now, Pose.from_xyz_yaw(actor(now), 0.0))]
        before = rhp.plan.sample(now) if rhp.plan is not None else None
        res = rhp.step(obs, now, veh)
        assert res.error is None, res.error
        assert res.plan is not None
        sp = res.plan.sample(now)
        if res.replanned and before is not None:
            replans += 1
            assert res.plan.report.initial_state_source == "plan"
            np.testing.assert_allclose(sp.p_enu_m, before.p_enu_m, atol=1e-6)
            np.testing.assert_allclose(sp.v_enu_m_s, before.v_enu_m_s, atol=1e-6)
            np.testing.assert_allclose(sp.a_enu_m_s2, before.a_enu_m_s2, atol=1e-6)
            assert sp.yaw_rad == pytest.approx(before.yaw_rad, abs=1e-9)
        veh = VehicleState(sp.p_enu_m, sp.v_enu_m_s, sp.a_enu_m_s2, sp.yaw_rad)
        if now > 5.0:  # after the approach: about r_d from the actor's centre
            d = np.linalg.norm(sp.p_enu_m - (actor(now) + np.array([0, 0, 0.9])))
            assert 4.0 < d < 6.0
    assert 10 <= replans <= 40  # the age trigger alone gives one per 2 s


def test_relaxed_and_catch_up_searches_score_what_they_can_newly_reach(scene):
    rhp = planner_with_scene(scene)
    res = rhp.step(history(0.0, v=np.array([2.4, 0.0, 0.0])), 0.0, vehicle_at([-8.0, 0.0, 3.0]))
    assert res.plan is not None and Note.R_MAX_RELAXED in res.plan.report.notes
    assert not np.any(np.isnan(res.plan.report.chosen_scores))
    # nothing is reachable within 5 m at step 1, so everything scored was reached within 7.5 m
    first = res.plan.report.scores[0]
    reach = (
        np.linalg.norm(res.plan.report.candidates_enu_m[0] - res.plan.report.root_enu_m, axis=1)
        <= 7.5
    )
    np.testing.assert_array_equal(~np.isnan(first), reach)
    far = planner_with_scene(scene).step(history(0.0), 0.0, vehicle_at([40.0, 0.0, 3.0]))
    assert far.plan is not None and Note.CATCH_UP in far.notes
    # far from every view, nothing is worth rendering: the catch-up flies a clear path to them
    assert (
        all(np.all(np.isnan(s)) for s in far.plan.report.scores)
        and far.plan.report.indices == (-1,) * 4
    )


def dark_actor(rng: np.random.Generator) -> RgbCloud:
    white = white_actor(rng)
    rgb = np.clip(np.tile(DARK, (len(white.rgb), 1)) + rng.normal(0, 4, white.rgb.shape), 0, 255)
    return RgbCloud(white.xyz, rgb.astype(np.uint8))


def offsets(plan):
    return plan.viewpoints_enu_m - plan.report.actor_p_enu_m


@pytest.mark.parametrize("kappa", [0.0, 0.1, 50.0])
def test_consistency_weight_holds_the_side_when_detectability_flips(scene, kappa):
    """A white actor is best seen from the north (dark wall behind it), a dark one from the
    south. Swap the actor for a dark one after the first plan: without hysteresis (0) or with
    a little (0.1 m per m: the flip is worth more) the drone turns south; with a large
    weight it keeps the previous plan's side, choosing at every step the candidate whose
    offset from the actor is nearest the previous one (brute force below)."""
    rhp = planner_with_scene(scene, consistency_weight=kappa)
    first = rhp.step(history(0.0, v=STILL), 0.0, START).plan
    assert first is not None and first.viewpoints_enu_m[-1, 1] > 3.0  # north
    rhp.set_actor_cloud(dark_actor(np.random.default_rng(5)))
    res = rhp.step(history(0.5, v=STILL), 0.5, on_plan(first, 0.5))
    assert res.replanned and Trigger.NEW_ACTOR_CLOUD in res.triggers and res.plan is not None
    second = res.plan
    if kappa < 1.0:
        assert second.viewpoints_enu_m[-1, 1] < -3.0  # turned south
        return
    assert np.all(second.viewpoints_enu_m[:, 1] > 3.0)
    t_prev = first.times_s[1:]
    for i, (t, cand) in enumerate(zip(second.times_s[1:], second.report.candidates_enu_m)):
        want = np.array([np.interp(t, t_prev, offsets(first)[:, a]) for a in range(3)])
        dev = np.linalg.norm(cand - second.report.actor_p_enu_m[i] - want, axis=1)
        assert second.report.indices[i] == int(np.argmin(dev))


def test_consistency_weight_must_be_finite_and_not_negative():
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(InputError, match="consistency_weight"):
            PlannerConfig(consistency_weight=bad)
