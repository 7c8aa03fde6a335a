"""The catch-up: far from every reachable view, the planner flies back along a clear path.

Issue 12: after a 15 s stall the drone was 23 m behind and the planner kept its stale
previous plan for a whole minute ("... more than r_max 7.5 m; keeping the previous plan").
Here the drone starts 10, 25 and 50 m behind an actor walking at 1.3 m/s, with two tall
blocks across the straight line, and flies the plans with perfect tracking.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from darhp.planner.cloud import RgbCloud
from darhp.planner.config import PlannerConfig
from darhp.planner.geometry import Pose, StampedPose, VehicleState
from darhp.planner.outcomes import Constraint, Note, Safety
from darhp.planner.rhp import RecedingHorizonPlanner, prepare_map
from darhp.sim.world.actor import actor_cloud
from darhp.sim.world.synthetic import box_surface

V_ACTOR = np.array([1.3, 0.0, 0.0])
BOXES = [([-40.0, -4.0, 0.0], [-36.0, 4.0, 8.0]), ([-20.0, -4.0, 0.0], [-17.0, 4.0, 8.0])]
DT = 0.1


def history(now_s: float, n: int = 10) -> list[StampedPose]:
    ts = now_s - (n - 1 - np.arange(n)) / 10.0
    return [StampedPose(float(t), Pose.from_xyz_yaw(V_ACTOR * t, 0.0)) for t in ts]


def actor_centre(t: float, cfg: PlannerConfig) -> np.ndarray:
    return V_ACTOR * t + np.array([0.0, 0.0, cfg.view_sphere.target_height_m])


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(3)
    gx, gy = np.meshgrid(np.arange(-70.0, 60.0, 0.5), np.arange(-25.0, 25.0, 0.5))
    ground = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    xyz = np.concatenate([ground] + [box_surface(lo, hi, rng, spacing_m=0.2) for lo, hi in BOXES])
    cloud = RgbCloud(xyz.astype(np.float32), np.full((len(xyz), 3), 128, np.uint8))
    cfg = PlannerConfig()
    return cfg, prepare_map(cloud, cfg), cKDTree(xyz)


def planner(cfg, prepared) -> RecedingHorizonPlanner:
    rhp = RecedingHorizonPlanner(cfg)
    rhp.set_prepared_map(prepared)
    rhp.set_actor_cloud(actor_cloud(1500, 0))
    return rhp


def box_distance(p: np.ndarray) -> float:
    """Euclidean distance from ``p`` (3,) to the nearest solid box (0 inside)."""
    return min(
        float(np.linalg.norm(np.maximum(np.maximum(np.asarray(lo) - p, p - np.asarray(hi)), 0.0)))
        for lo, hi in BOXES
    )


@pytest.mark.parametrize("behind_m", [10.0, 25.0, 50.0])
def test_catches_up_along_a_clear_path_in_bounded_time(scene, behind_m):
    cfg, prepared, tree = scene
    rhp = planner(cfg, prepared)
    veh = VehicleState(np.array([-behind_m, 0.0, 3.0]), np.zeros(3), np.zeros(3), 0.0)
    reach = cfg.view_sphere.r_d_m + 1.5
    # closing at (catch-up speed - actor speed) over the gap to the view sphere, plus the
    # speed ramp and one replan period of slack
    bound_s = (behind_m - cfg.view_sphere.r_d_m) / (
        cfg.catch_up_speed_m_s - float(np.linalg.norm(V_ACTOR))
    ) + 4.0
    reached = None
    flown = []
    for k in range(int(round((bound_s + 5.0) / DT))):
        t = k * DT
        res = rhp.step(history(t), t, veh)
        assert res.error is None, f"t = {t:.1f} s: {res.error}"
        assert res.plan is not None and res.plan.safety in (Safety.CLEAR, Safety.REPAIRED)
        flown.extend(res.plan.sample(s).p_enu_m for s in t + np.arange(5) * DT / 5)
        sp = res.plan.sample(t + DT)
        veh = VehicleState(sp.p_enu_m, sp.v_enu_m_s, sp.a_enu_m_s2, sp.yaw_rad)
        if reached is None and np.linalg.norm(veh.p_enu_m - actor_centre(t + DT, cfg)) <= reach:
            reached = t + DT
    assert reached is not None and reached <= bound_s, f"reached {reached} s, bound {bound_s:.1f} s"
    flown = np.array(flown)
    d, _ = tree.query(flown)
    assert d.min() >= cfg.clearance_m - 0.05  # 0.05: the ground's and the faces' point spacing
    assert min(box_distance(p) for p in flown) >= cfg.clearance_m - 1e-6  # the solid boxes, exactly
    if behind_m > 10.0:  # far: it took the catch-up (10 m is within the relaxed reach)
        assert rhp.counters["dag_catch_up"] > 0


def test_a_stale_plan_is_not_kept_when_the_drone_is_far_behind(scene):
    cfg, prepared, _ = scene
    rhp = planner(cfg, prepared)
    first = rhp.step(
        history(0.0), 0.0, VehicleState(np.array([-5.0, 0.0, 3.0]), np.zeros(3), np.zeros(3), 0.0)
    )
    assert first.plan is not None and first.error is None
    # a stall: 2.1 s later the plan still covers now, but the drone is 25 m behind
    t = 2.1
    assert first.plan.covers(t)
    far = VehicleState(np.array([-25.0, 0.0, 3.0]), np.zeros(3), np.zeros(3), 0.0)
    res = rhp.step(history(t), t, far)
    assert res.error is None and res.replanned, res.error
    assert res.plan is not first.plan and Note.CATCH_UP in res.notes
    assert res.infeasible is not None and res.infeasible.constraint is Constraint.R_MAX
    # it heads for the actor: 4 s on, at most the catch-up speed along the way
    end = res.plan.sample(t + cfg.horizon_s).p_enu_m
    assert np.linalg.norm(end - actor_centre(t + cfg.horizon_s, cfg)) < np.linalg.norm(
        far.p_enu_m - actor_centre(t, cfg)
    )
    span = np.linspace(t, t + cfg.horizon_s, 81)
    speeds = [np.linalg.norm(res.plan.sample(s).v_enu_m_s) for s in span]
    assert max(speeds) <= cfg.smoothing.v_max_m_s * 1.05
    assert (
        math.isfinite(res.plan.min_clearance_m)
        and res.plan.min_clearance_m >= cfg.clearance_m - 1e-6
    )
