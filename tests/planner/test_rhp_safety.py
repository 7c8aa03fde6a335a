"""Collision and occlusion safety of the receding-horizon planner (issue 7), end to end.

Every check of a returned plan is brute force against the map's points (scipy cKDTree over
all of them) and the boxes the scenes are built from, never the planner's own field.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from darhp.planner.cloud import RgbCloud
from darhp.planner.config import PlannerConfig
from darhp.planner.detectability import detectability_cost
from darhp.planner.geometry import Pose, StampedPose, VehicleState
from darhp.planner.outcomes import Constraint, Note, Safety
from darhp.planner.render import prepare_background
from darhp.planner.rhp import PreparedMap, RecedingHorizonPlanner, prepare_map
from darhp.sim.world.actor import actor_cloud
from darhp.sim.world.synthetic import box_surface

CLEAR = 1.0
TOL = 1e-6


# ------------------------------------------------------------------------------ scenes
def ground(x0, x1, y0, y1, spacing=0.25):
    gx, gy = np.meshgrid(np.arange(x0, x1, spacing), np.arange(y0, y1, spacing))
    return np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])


def cloud_of(xyz, rgb=(128, 128, 128)):
    xyz = np.asarray(xyz, np.float32)
    return RgbCloud(xyz, np.tile(np.asarray(rgb, np.uint8), (len(xyz), 1)))


def inside_any(p, boxes, margin=0.0):
    p = np.atleast_2d(p)
    out = np.zeros(len(p), bool)
    for lo, hi in boxes:
        out |= np.all((p > np.asarray(lo) - margin) & (p < np.asarray(hi) + margin), axis=1)
    return out


def walking(v, p0=(0.0, 0.0, 0.0), yaw=None):
    """history(now) of an actor at p0 + v t, 10 observations at 10 Hz, facing its way."""
    v = np.asarray(v, float)
    heading = math.atan2(v[1], v[0]) if yaw is None else yaw

    def history(now_s, n=10):
        ts = now_s - (n - 1 - np.arange(n)) / 10.0
        return [
            StampedPose(float(t), Pose.from_xyz_yaw(np.asarray(p0) + v * t, heading)) for t in ts
        ]

    return history


def state(p, v=(0.0, 0.0, 0.0), yaw=math.pi):
    return VehicleState(np.asarray(p, float), np.asarray(v, float), np.zeros(3), yaw)


def dense(plan, t0=None, n=4001):
    """Trajectory positions every millisecond of a 4 s plan (from t0, default the start)."""
    a = plan.times_s[0] if t0 is None else t0
    return plan.trajectory.position(np.linspace(a, plan.times_s[-1], n))


def fly(rhp, history, start, seconds, dt=0.1):
    """Closed loop with perfect tracking; (results, flown positions every 20 ms)."""
    veh = start
    results, flown = [], []
    for k in range(int(round(seconds / dt))):
        t = k * dt
        res = rhp.step(history(t), t, veh)
        results.append(res)
        assert res.plan is not None, res.error
        flown.extend(res.plan.sample(s).p_enu_m for s in t + np.arange(5) * dt / 5)
        sp = res.plan.sample(t + dt)
        veh = VehicleState(sp.p_enu_m, sp.v_enu_m_s, sp.a_enu_m_s2, sp.yaw_rad)
    return results, np.array(flown)


HOUSE = ([3.0, 3.0, 0.0], [8.0, 9.0, 4.0])  # 5 m x 6 m x 4 m, closed: walls, roof, floor


@pytest.fixture(scope="module")
def house_map():
    rng = np.random.default_rng(5)
    xyz = np.concatenate([ground(-15, 20, -12, 25), box_surface(*HOUSE, rng, spacing_m=0.1)])
    return cloud_of(xyz), cKDTree(xyz)


# ---------------------------------------------------------------------- viewpoints, DAG
def test_viewpoints_inside_the_house_are_never_chosen_and_the_path_goes_around(house_map):
    cloud, tree = house_map
    hist = walking([0.0, 1.0, 0.0], p0=(0.5, -4.0, 0.0))  # walks north past the house's west wall
    # without clearance the plain chase (no actor cloud: lambda 0) keeps the actor's east
    # side, r_d = 5 m: straight through the house
    blind = RecedingHorizonPlanner(dataclasses.replace(PlannerConfig(), clearance_m=0.0))
    blind.set_map(cloud)
    _, flown_blind = fly(blind, hist, state([5.03, -4.0, 3.01]), 12.0)
    assert inside_any(flown_blind, [HOUSE]).any()

    rhp = RecedingHorizonPlanner(PlannerConfig())
    rhp.set_map(cloud)
    results, flown = fly(rhp, hist, state([5.03, -4.0, 3.01]), 12.0)
    plans = [r.plan for r in results if r.replanned]
    cands = np.concatenate([c for p in plans for c in p.report.candidates_enu_m])
    assert inside_any(cands, [HOUSE]).sum() > 10  # the test has teeth: candidates were inside
    assert rhp.counters["clearance_blocked_viewpoints"] > 0
    vp = np.concatenate([p.viewpoints_enu_m for p in plans if p.safety != "hold"])
    assert tree.query(vp)[0].min() >= CLEAR - TOL
    assert not inside_any(vp, [HOUSE]).any()
    traj = np.concatenate([dense(p, n=801) for p in plans])
    assert tree.query(traj)[0].min() >= CLEAR - TOL
    assert not inside_any(traj, [HOUSE]).any()
    assert tree.query(flown)[0].min() >= CLEAR - TOL
    assert all(p.safety in (Safety.CLEAR, Safety.REPAIRED, Safety.HOLD) for p in plans)
    assert all(p.min_clearance_m >= CLEAR - TOL for p in plans)


WALL = ([0.0, -3.0, 0.0], [0.3, 3.0, 4.0])  # 30 cm thick, 6 m long, 4 m high


@pytest.fixture(scope="module")
def wall_map():
    rng = np.random.default_rng(3)
    xyz = np.concatenate([ground(-12, 12, -12, 12), box_surface(*WALL, rng, spacing_m=0.08)])
    return cloud_of(xyz), cKDTree(xyz)


def test_dag_goes_around_a_wall_not_through_it(wall_map):
    # the actor stands still just west of the wall; the drone starts east of it at r_d. The
    # cheapest travel to the west-side viewpoints is straight through the wall.
    cloud, tree = wall_map
    cfg = dataclasses.replace(PlannerConfig(), r_max_m=6.0)
    rhp = RecedingHorizonPlanner(cfg)
    rhp.set_map(cloud)
    hist = walking([0.0, 0.0, 0.0], p0=(-1.5, 0.0, 0.0), yaw=math.pi)
    res = rhp.step(hist(0.0), 0.0, state([3.3, 0.0, 3.0]))
    plan = res.plan
    assert plan is not None and plan.safety in (Safety.CLEAR, Safety.REPAIRED)
    assert plan.report.blocked_steps > 0  # straight steps through the wall existed and were removed
    pts = np.vstack([plan.report.root_enu_m, plan.viewpoints_enu_m])
    for a, b in zip(pts[:-1], pts[1:]):
        seg = a + np.linspace(0, 1, 400)[:, None] * (b - a)
        assert tree.query(seg)[0].min() >= CLEAR - 1e-3
        assert not inside_any(seg, [WALL]).any()
    assert tree.query(dense(plan))[0].min() >= CLEAR - TOL


# ----------------------------------------------------------------- trajectory property
def random_scene(rng):
    boxes = []
    for _ in range(rng.integers(2, 5)):
        c = rng.uniform([-8, -8, 0], [8, 8, 0])
        half = rng.uniform([0.3, 0.3, 1.5], [2.5, 2.5, 5.0])
        lo = c - half * np.array([1, 1, 0])
        hi = c + half * np.array([1, 1, 1])
        lo[2] = 0.0
        boxes.append((lo, hi))
    pts = [ground(-14, 14, -14, 14, 0.3)] + [
        box_surface(lo, hi, rng, spacing_m=0.12) for lo, hi in boxes
    ]
    xyz = np.concatenate(pts)
    return cloud_of(xyz), cKDTree(xyz), boxes


def test_returned_trajectories_never_violate_clearance_over_random_scenes_and_starts():
    """Random boxes, actors and fast starts (up to 5 m/s in any direction, so the spline
    overshoots into corners): every returned plan keeps the clearance along its whole
    trajectory, brute force; the repair path and the fallbacks are exercised."""
    rng = np.random.default_rng(7)
    cfg = PlannerConfig()
    seen = {"clear": 0, "repaired": 0, "hold": 0, "no_plan": 0, "start_in_margin": 0}
    for _scene in range(6):
        cloud, tree, boxes = random_scene(rng)
        prepared = prepare_map(cloud, cfg)
        for k in range(12):
            rhp = RecedingHorizonPlanner(cfg)
            rhp.set_prepared_map(prepared)
            near = k % 2 == 0  # every other start: 1.05-2.5 m from an obstacle, rushing at it
            while True:
                p0 = rng.uniform([-10, -10, 1.6], [10, 10, 5.5])
                d0, i0 = tree.query(p0)
                if (
                    CLEAR + 0.05 <= d0 <= (2.5 if near else np.inf)
                    and not inside_any(p0, boxes).any()
                    and (not near or tree.data[i0][2] > 0.2)
                ):  # near a box, not the ground
                    break
            actor = p0 + np.r_[rng.normal(0, 1, 2), 0.0] * 3.0
            actor[2] = 0.0
            v_actor = np.r_[rng.uniform(-1.3, 1.3, 2), 0.0]
            if near:
                v0 = (tree.data[i0] - p0) * np.array([1, 1, 0.3])
            else:
                v0 = rng.normal(0, 1, 3) * np.array([1, 1, 0.3])
            v0 *= rng.uniform(2.0 if near else 0.0, 5.0) / max(np.linalg.norm(v0), 1e-9)
            hist = walking(v_actor, p0=actor)
            res = rhp.step(hist(0.0), 0.0, state(p0, v0))
            if res.plan is None:
                assert (
                    res.hold
                    and res.infeasible is not None
                    and res.infeasible.constraint in set(Constraint)
                )
                seen["no_plan"] += 1
                continue
            plan = res.plan
            seen[plan.safety] += 1
            d = tree.query(dense(plan))[0]
            assert d.min() >= CLEAR - TOL, (plan.safety, plan.report.reason, d.min())
            assert not inside_any(dense(plan, n=801), boxes).any()
            assert plan.min_clearance_m <= d.min() + TOL  # the reported bound is a lower bound
    assert seen["clear"] > 20
    # the clipping cases happened and were handled
    assert seen["repaired"] > 0 and seen["repaired"] + seen["hold"] + seen["no_plan"] >= 5, seen


def test_a_spline_that_clips_a_corner_is_repaired():
    """The vehicle rushes east at 4 m/s just north of a block while its viewpoints lie
    north-west: the straight steps are clear, but the smoothed curve through the same
    viewpoints overshoots to 0.5 m from the block; the planner returns the repaired one."""
    rng = np.random.default_rng(11)
    block = ([2.0, -6.0, 0.0], [8.0, 1.0, 6.0])
    xyz = np.concatenate([ground(-14, 14, -14, 14, 0.3), box_surface(*block, rng, spacing_m=0.1)])
    tree = cKDTree(xyz)
    cfg = PlannerConfig()
    hist = walking([0.0, 0.5, 0.0], p0=(0.0, 4.0, 0.0))
    start = state([-1.0, 2.4, 3.0], v=(4.0, 0.0, 0.0), yaw=0.0)
    rhp = RecedingHorizonPlanner(cfg)
    rhp.set_map(cloud_of(xyz))
    res = rhp.step(hist(0.0), 0.0, start)
    plan = res.plan
    assert plan is not None and plan.safety is Safety.REPAIRED, (plan and plan.safety, res.reason)
    assert plan.report.repair_iterations >= 1 and rhp.counters["trajectory_repaired"] == 1
    assert Note.TRAJECTORY_REPAIRED in plan.report.notes
    assert tree.query(dense(plan))[0].min() >= CLEAR - TOL
    assert not inside_any(dense(plan, n=801), [block]).any()
    # the unrepaired curve through the same viewpoints from the same state does clip
    from darhp.planner.smoothing import smooth

    raw = smooth(
        plan.times_s,
        plan.viewpoints_enu_m,
        start.p_enu_m,
        start.v_enu_m_s,
        start.a_enu_m_s2,
        cfg.smoothing,
    )
    assert raw.trajectory is not None
    assert tree.query(raw.trajectory.position(np.linspace(0, 4, 4001)))[0].min() < 0.7
    # and the repair stayed flyable: the per-axis limits, enforced at the QP's samples (5 per
    # segment), widened there by at most the budget
    S = cfg.smoothing.samples_per_segment
    ts = (
        plan.times_s[:-1, None] + np.diff(plan.times_s)[:, None] * (np.arange(1, S + 1) / S)
    ).ravel()
    assert (
        np.abs(plan.trajectory.velocity(ts)).max()
        <= cfg.smoothing.v_max_m_s + cfg.safety.max_limit_excess + 1e-3
    )
    assert (
        np.abs(plan.trajectory.acceleration(ts)).max()
        <= cfg.smoothing.a_max_m_s2 + cfg.safety.max_limit_excess + 1e-3
    )


# ------------------------------------------------------------------ infeasible, holds
def test_every_candidate_blocked_says_which_constraint_and_holds():
    # a roof at 2.5 m over the whole area: every candidate (z 1.5 .. 3.1 m) is within 1 m of
    # it or of the ground; the vehicle hovers 0.51 m above the roof (inside the margin)
    roof = ground(-15, 15, -15, 15, 0.2)
    roof[:, 2] = 2.5
    rhp = RecedingHorizonPlanner(PlannerConfig())
    rhp.set_map(cloud_of(np.concatenate([ground(-15, 15, -15, 15), roof])))
    start = np.array([4.53, 0.0, 3.01])
    res = rhp.step(walking([0, 1, 0])(0.0), 0.0, state(start))
    assert (
        res.infeasible is not None and res.infeasible.constraint is Constraint.CLEARANCE_VIEWPOINTS
    )
    assert res.infeasible.step == 1
    plan = res.plan
    assert (
        plan is not None and plan.safety is Safety.HOLD and plan.report.indices == (-1, -1, -1, -1)
    )
    assert Note.HOLD in plan.report.notes and rhp.counters["hold_plans"] == 1
    np.testing.assert_allclose(
        plan.trajectory.position(plan.times_s), np.tile(start, (5, 1)), atol=0.05
    )
    assert np.all(np.isnan(plan.report.chosen_scores))


def test_blocked_steps_are_named_when_candidates_are_clear_but_unreachable(wall_map):
    # a wall all around the vehicle's cell (a closed ring of walls, 4 m high), the actor outside
    rng = np.random.default_rng(4)
    ring = [
        ([-3.3, -3.3, 0], [3.3, -3.0, 4.0]),
        ([-3.3, 3.0, 0], [3.3, 3.3, 4.0]),
        ([-3.3, -3.3, 0], [-3.0, 3.3, 4.0]),
        ([3.0, -3.3, 0], [3.3, 3.3, 4.0]),
    ]
    xyz = np.concatenate(
        [ground(-15, 15, -15, 15)] + [box_surface(lo, hi, rng, spacing_m=0.08) for lo, hi in ring]
    )
    cfg = dataclasses.replace(PlannerConfig(), r_max_m=8.0, r_max_relax_factor=1.0)
    rhp = RecedingHorizonPlanner(cfg)
    rhp.set_map(cloud_of(xyz))
    res = rhp.step(walking([0, 0, 0], p0=(9.0, 0.0, 0.0))(0.0), 0.0, state([0.0, 0.0, 2.5]))
    assert res.infeasible is not None
    assert res.infeasible.constraint is Constraint.CLEARANCE_STEPS, res.infeasible
    assert res.plan is not None and res.plan.safety is Safety.HOLD
    assert cKDTree(xyz).query(dense(res.plan))[0].min() >= CLEAR - TOL


def test_no_safe_plan_at_all_tells_the_caller_to_hold():
    # the vehicle flies at 6 m/s straight at a wall 1.6 m ahead, nothing clear to go to:
    # braking (4 m/s^2: 4.5 m) cannot keep the margin, so there is no plan to give
    rng = np.random.default_rng(2)
    wall = ([2.0, -20.0, 0.0], [2.3, 20.0, 8.0])
    roof = ground(-15, 15, -15, 15, 0.2)
    roof[:, 2] = 2.5
    xyz = np.concatenate([roof, box_surface(*wall, rng, spacing_m=0.1)])
    rhp = RecedingHorizonPlanner(PlannerConfig())
    rhp.set_map(cloud_of(xyz))
    res = rhp.step(
        walking([0, 1, 0], p0=(-3, 0, 0))(0.0),
        0.0,
        state([-0.6, 0.0, 3.6], v=(6.0, 0.0, 0.0), yaw=0.0),
    )
    assert res.plan is None and res.hold
    assert res.infeasible is not None and res.infeasible.constraint in set(Constraint)
    assert "no safe plan" in (res.error or "")
    assert rhp.plan is None and rhp.counters["no_safe_plan"] == 1


def test_a_previous_plan_that_a_new_map_makes_unsafe_is_not_kept(wall_map):
    cloud, tree = wall_map
    cfg = PlannerConfig()
    rhp = RecedingHorizonPlanner(cfg)
    hist = walking([0.0, 0.0, 0.0], p0=(-4.0, 0.0, 0.0), yaw=0.0)
    first = rhp.step(
        hist(0.0), 0.0, state([4.0, 0.0, 3.0])
    ).plan  # no map: straight west through x = 0
    assert first is not None and first.safety is Safety.UNCHECKED
    assert tree.query(dense(first))[0].min() < CLEAR
    rhp.set_map(cloud)
    res = rhp.step(
        hist(0.1),
        0.1,
        VehicleState(
            *(lambda s: (s.p_enu_m, s.v_enu_m_s, s.a_enu_m_s2, s.yaw_rad))(first.sample(0.1))
        ),
    )
    assert res.plan is not first
    if res.plan is not None:
        assert tree.query(dense(res.plan))[0].min() >= CLEAR - TOL
    else:
        assert res.hold


# ------------------------------------------------------------------------- occlusion
def test_a_hidden_actor_costs_the_most_and_line_of_sight_is_checked():
    """A 4 m wall west of a standing actor: the candidates behind it cannot see the actor.
    They score 0 (cost 1, the maximum), their visible fraction is ~0, and the chosen
    viewpoints see the actor."""
    rng = np.random.default_rng(9)
    wall = ([-2.0, -4.0, 0.0], [-1.7, 4.0, 6.0])
    xyz = np.concatenate([ground(-15, 15, -15, 15), box_surface(*wall, rng, spacing_m=0.06)])
    cfg = dataclasses.replace(PlannerConfig(), score_all_viewpoints=True)
    rhp = RecedingHorizonPlanner(cfg)
    rhp.set_map(cloud_of(xyz, (150, 60, 40)))
    rhp.set_actor_cloud(actor_cloud(3000, seed=0))
    hist = walking([0.0, 0.0, 0.0], p0=(0.0, 0.0, 0.0), yaw=0.0)
    res = rhp.step(hist(0.0), 0.0, state([5.0, 0.0, 3.0]))
    plan = res.plan
    assert plan is not None and plan.report.lambda_detect > 0
    cands = plan.report.candidates_enu_m[0]
    behind = (cands[:, 0] < -3.0) & (np.abs(cands[:, 1]) < 2.0)  # straight behind the wall
    scored = ~np.isnan(plan.report.scores[0])
    assert (behind & scored).sum() >= 1
    assert np.all(plan.report.scores[0][behind & scored] == 0.0)
    assert np.all(detectability_cost(plan.report.scores[0][behind & scored]) == 1.0)
    assert np.all(np.nan_to_num(plan.report.visible_fractions[0][behind & scored], nan=0.0) < 0.05)
    front = scored & (cands[:, 0] > 1.0)
    assert np.all(
        plan.report.visible_fractions[0][front] > 0.7
    )  # the ground splats hide the feet (~10-20 %)
    assert all(plan.report.line_of_sight)
    assert not inside_any(plan.viewpoints_enu_m, [wall], margin=1.0).any()
    chosen_behind = (plan.viewpoints_enu_m[:, 0] < -3.0) & (
        np.abs(plan.viewpoints_enu_m[:, 1]) < 2.0
    )
    assert not chosen_behind.any()


# ------------------------------------------------------------------------ preparation
def test_prepare_map_builds_the_field_off_the_planner_and_bare_backgrounds_are_refused(house_map):
    cloud, tree = house_map
    cfg = PlannerConfig()
    prepared = prepare_map(cloud, cfg)
    assert isinstance(prepared, PreparedMap) and prepared.clearance is not None
    rhp = RecedingHorizonPlanner(cfg)
    rhp.set_prepared_map(prepared)
    assert rhp.clearance_field is prepared.clearance and rhp.clearance_m == CLEAR  # used as is
    with pytest.raises(TypeError, match="PreparedMap from prepare_map"):
        RecedingHorizonPlanner(cfg).set_prepared_map(prepare_background(cloud, cfg.render))  # type: ignore[arg-type]
    off = RecedingHorizonPlanner(dataclasses.replace(cfg, clearance_m=0.0))
    off.set_map(cloud)
    assert off.clearance_field is None
    res = off.step(walking([0, 1, 0])(0.0), 0.0, state([5.0, 0.0, 3.0]))
    assert res.plan is not None and res.plan.safety is Safety.UNCHECKED
