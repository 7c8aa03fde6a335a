"""planner.occupancy and the planner's obstacle clearance, against brute-force distances."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from planner.cloud import RgbCloud
from planner.config import PlannerConfig
from planner.errors import InputError
from planner.geometry import Pose, StampedPose, VehicleState
from planner.occupancy import points_clear, prepare_occupancy, segments_clear
from planner.render import RenderParams, prepare_background
from planner.rhp import RecedingHorizonPlanner, prepare_map

VOXEL = 0.5
CLEAR = 1.0
# a rejected point is within the clearance plus its cube's diagonal plus the diagonal of the
# nearest occupied cell's point box (planner.occupancy docstring)
MARGIN = 2.0 * math.sqrt(3.0) * VOXEL


def box_surface(lo, hi, spacing, rng):
    """Random points on the six faces of the box [lo, hi], about ``spacing`` apart."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    pts = []
    for ax in range(3):
        o = [a for a in range(3) if a != ax]
        n = int((hi[o[0]] - lo[o[0]]) * (hi[o[1]] - lo[o[1]]) / spacing**2) + 1
        for side in (lo[ax], hi[ax]):
            p = rng.uniform(lo, hi, (n, 3))
            p[:, ax] = side
            pts.append(p)
    return np.concatenate(pts)


def ground(x0, x1, y0, y1, spacing=0.25):
    gx, gy = np.meshgrid(np.arange(x0, x1, spacing), np.arange(y0, y1, spacing))
    return np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])


WALL = ([0.0, -3.0, 0.0], [0.3, 3.0, 2.5])  # 30 cm thick, 6 m long, 2.5 m high


@pytest.fixture(scope="module")
def wall_map():
    rng = np.random.default_rng(0)
    xyz = np.concatenate([ground(-8, 8, -8, 8), box_surface(*WALL, 0.08, rng)])
    return xyz, cKDTree(xyz), prepare_occupancy(xyz, CLEAR, VOXEL)


# ------------------------------------------------------------------------------- points
def test_points_against_brute_force_nearest_distance(wall_map):
    xyz, tree, occ = wall_map
    rng = np.random.default_rng(1)
    q = rng.uniform([-7, -7, -1], [7, 7, 5], (20_000, 3))
    ok = points_clear(occ, q)
    d, _ = tree.query(q)
    assert not np.any(ok & (d <= CLEAR))  # never accepts a point within the clearance
    assert np.all(ok[d > CLEAR + MARGIN])  # accepts everything clearly away
    # and is not far more conservative than it must be on this map
    assert np.mean(ok[d > CLEAR]) > 0.8


def test_points_inside_near_and_far_from_the_wall(wall_map):
    _, tree, occ = wall_map
    q = np.array([
        [0.15, 0.0, 1.0],   # inside the wall
        [0.8, 0.0, 1.5],    # 0.5 m from its face
        [-0.9, 2.0, 2.0],   # 0.9 m from the other face
        [0.15, 0.0, 3.2],   # 0.7 m above its top
        [4.0, 0.0, 2.0],    # 3.7 m away
        [-4.0, 5.0, 1.5],   # 1.5 m above flat ground, far from the wall
        [3.0, -6.0, 1.5],
    ])
    ok = points_clear(occ, q)
    np.testing.assert_array_equal(ok, [False, False, False, False, True, True, True])
    d, _ = tree.query(q)
    assert np.all(d[ok] > CLEAR) and np.all(d[~ok] <= CLEAR + MARGIN)


def test_inside_of_a_closed_building_is_blocked_far_from_its_walls():
    # a 12 m x 12 m x 6 m hall: its centre is 3 m from every face (more than CLEAR + MARGIN)
    # but holds no map point; the column fill makes the space under the roof solid
    rng = np.random.default_rng(6)
    hall = ([-6.0, -6.0, 0.0], [6.0, 6.0, 6.0])
    xyz = np.concatenate([ground(-10, 10, -10, 10), box_surface(*hall, 0.15, rng)])
    occ = prepare_occupancy(xyz, CLEAR, VOXEL)
    centre = np.array([[0.0, 0.0, 3.0], [1.5, -1.0, 3.2]])
    assert cKDTree(xyz).query(centre)[0].min() > CLEAR + MARGIN
    assert not points_clear(occ, centre).any()
    outside = np.array([[0.0, 9.0, 3.0], [0.0, 0.0, 9.5]])  # 3 m beside, 3.5 m above the roof
    assert points_clear(occ, outside).all()
    # a segment from outside to the centre or across the hall is blocked, one around it is not
    a = np.array([[0.0, 9.0, 3.0]])
    np.testing.assert_array_equal(segments_clear(occ, a, np.array([[0.0, 0.0, 3.0], [0.0, -9.0, 3.0],
                                                                   [9.0, 9.0, 3.0]])), [[False, False, True]])


def test_ground_does_not_reject_viewpoints_at_min_altitude():
    xyz = ground(-10, 10, -10, 10, 0.1)
    occ = prepare_occupancy(xyz, CLEAR, VOXEL)
    rng = np.random.default_rng(2)
    q = np.column_stack([rng.uniform(-9, 9, (500, 2)), rng.uniform(1.5, 6.0, 500)])
    assert np.all(points_clear(occ, q))
    low = q.copy()
    low[:, 2] = rng.uniform(-0.5, 1.0, 500)  # within 1 m of the ground
    assert not np.any(points_clear(occ, low))


# ----------------------------------------------------------------------------- segments
def min_distance_along(tree, a, b, n=400):
    t = np.linspace(0.0, 1.0, n)[:, None]
    return float(tree.query(a + t * (b - a))[0].min())


def test_segments_through_and_beside_the_wall(wall_map):
    _, tree, occ = wall_map
    a = np.array([[-3.0, 0.0, 1.5], [-3.0, 1.0, 2.0]])
    b = np.array([[3.0, 0.0, 1.5],   # straight through the wall
                  [3.0, 5.0, 2.0],   # passes beyond the wall's end (y = 3) ...
                  [-3.0, 0.0, 4.5]])  # stays on its side
    got = segments_clear(occ, a, b)
    dist = np.array([[min_distance_along(tree, ai, bj) for bj in b] for ai in a])
    assert got[0, 0] == got[1, 0] == False  # noqa: E712 - through the wall
    assert got[0, 2] and got[1, 2]  # beside it
    assert not np.any(got & (dist < CLEAR - VOXEL / 4))
    assert np.all(got[dist > CLEAR + MARGIN])


def test_segments_against_brute_force_on_random_segments(wall_map):
    _, tree, occ = wall_map
    rng = np.random.default_rng(3)
    a = rng.uniform([-5, -5, 1.5], [5, 5, 4.5], (20, 3))
    b = rng.uniform([-5, -5, 1.5], [5, 5, 4.5], (15, 3))
    got = segments_clear(occ, a, b)
    dist = np.array([[min_distance_along(tree, ai, bj) for bj in b] for ai in a])
    # sampled every half voxel: an accepted segment keeps the clearance up to a quarter voxel
    assert not np.any(got & (dist < CLEAR - VOXEL / 4))
    assert np.all(got[dist > CLEAR + MARGIN])
    assert got.any() and (~got).any()
    # a segment is clear iff its sample points are (same sampling as documented)
    for i, j in [(0, 0), (3, 7), (11, 2), (19, 14)]:
        k = max(1, math.ceil(np.linalg.norm(b[j] - a[i]) / (VOXEL / 2)))
        s = a[i] + np.linspace(0, 1, k + 1)[:, None] * (b[j] - a[i])
        assert got[i, j] == bool(points_clear(occ, s).all())


def test_a_blocked_start_may_leave_but_not_cross(wall_map):
    _, _, occ = wall_map
    start = np.array([[0.8, 0.0, 1.5]])  # within the clearance of the wall's face
    ends = np.array([[4.0, 0.0, 1.5],     # straight away
                     [-3.0, 0.0, 1.5]])   # back through the wall
    assert not points_clear(occ, start)[0]
    np.testing.assert_array_equal(segments_clear(occ, start, ends), [[False, False]])
    np.testing.assert_array_equal(segments_clear(occ, start, ends, skip_blocked_start=True), [[True, False]])
    inside = np.array([[0.15, 0.0, 1.0]])
    assert not segments_clear(occ, start, inside, skip_blocked_start=True)[0, 0]  # end blocked


def test_prepare_background_builds_the_same_grid_and_validation():
    rng = np.random.default_rng(4)
    xyz = np.concatenate([ground(-5, 5, -5, 5), box_surface(*WALL, 0.1, rng)]).astype(np.float32)
    cloud = RgbCloud(xyz, np.full((len(xyz), 3), 100, np.uint8))
    bg = prepare_background(cloud, RenderParams(), clearance_m=CLEAR, occupancy_voxel_m=VOXEL)
    occ = prepare_occupancy(xyz, CLEAR, VOXEL)
    assert bg.occupancy is not None
    np.testing.assert_array_equal(bg.occupancy.keys, occ.keys)
    assert prepare_background(cloud, RenderParams()).occupancy is None
    with pytest.raises(InputError, match="expected \\(P, 3\\)"):
        prepare_occupancy(np.zeros((4, 2)), 1.0)
    with pytest.raises(InputError, match="clearance_m"):
        prepare_occupancy(xyz, 0.0)
    with pytest.raises(InputError, match="NaN"):
        points_clear(occ, np.array([[np.nan, 0.0, 0.0]]))
    with pytest.raises(InputError, match="beyond"):
        prepare_occupancy(np.array([[1e9, 0.0, 0.0]]), 1.0)
    with pytest.raises(InputError, match="clearance_m"):
        PlannerConfig(clearance_m=-1.0)
    empty = prepare_occupancy(np.zeros((0, 3)), 1.0)
    assert points_clear(empty, np.zeros((2, 3))).all() and segments_clear(empty, np.zeros((1, 3)), np.ones((2, 3))).all()


# ------------------------------------------------------------------------------- planner
BLOCK = ([3.0, 3.0, 0.0], [6.0, 6.0, 5.0])  # 3 m x 3 m x 5 m, on the plain chase's line
V_NORTH = np.array([0.0, 1.0, 0.0])


@pytest.fixture(scope="module")
def block_map():
    rng = np.random.default_rng(5)
    xyz = np.concatenate([ground(-15, 15, -10, 20), box_surface(*BLOCK, 0.1, rng)]).astype(np.float32)
    return RgbCloud(xyz, np.full((len(xyz), 3), 128, np.uint8)), cKDTree(xyz.astype(np.float64))


def north_history(now_s, n=10):
    """An actor walking north at 1 m/s through the origin at t = 0 (facing north)."""
    ts = now_s - (n - 1 - np.arange(n)) / 10.0
    return [StampedPose(float(t), Pose.from_xyz_yaw(V_NORTH * t, math.pi / 2)) for t in ts]


def fly(rhp, seconds=12.0):
    """Closed loop at 10 Hz with perfect tracking; (plans, flown positions sampled at 50 Hz)."""
    veh = VehicleState(np.array([4.53, 0.0, 3.01]), np.zeros(3), np.zeros(3), math.pi)
    plans, flown = [], []
    for k in range(int(seconds * 10)):
        t = k / 10.0
        res = rhp.step(north_history(t), t, veh)
        assert res.plan is not None and res.error is None
        if res.replanned:
            plans.append(res.plan)
        flown.extend(res.plan.sample(s).p_enu_m for s in t + np.arange(5) / 50.0)
        sp = res.plan.sample(t + 0.1)
        veh = VehicleState(sp.p_enu_m, sp.v_enu_m_s, sp.a_enu_m_s2, sp.yaw_rad)
    return plans, np.array(flown)


def test_plain_chase_goes_around_a_block_it_would_fly_through(block_map):
    cloud, tree = block_map
    # the scenario: without clearance the plain chase (no actor cloud: lambda 0) keeps
    # azimuth 0, east of the actor, and flies straight through the block
    blind = RecedingHorizonPlanner(dataclasses.replace(PlannerConfig(), clearance_m=0.0))
    blind.set_map(cloud)
    _, flown_blind = fly(blind)
    assert tree.query(flown_blind)[0].min() < 0.2
    inside = np.all((flown_blind > np.array(BLOCK[0])) & (flown_blind < np.array(BLOCK[1])), axis=1)
    assert inside.any()

    rhp = RecedingHorizonPlanner(PlannerConfig())  # clearance_m = 1.0
    rhp.set_map(cloud)
    plans, flown = fly(rhp)
    assert rhp.counters["clearance_blocked_viewpoints"] > 0 and rhp.counters["clearance_hold"] == 0
    assert all(p.lambda_detect == 0.0 for p in plans)
    vp = np.concatenate([p.viewpoints_enu_m for p in plans])
    traj = np.concatenate([p.trajectory.position(np.linspace(p.times_s[0], p.times_s[-1], 161)) for p in plans])
    # brute force over every map point: viewpoints, whole planned trajectories and the
    # flown path all keep the clearance
    assert tree.query(vp)[0].min() >= CLEAR
    assert tree.query(traj)[0].min() >= CLEAR
    assert tree.query(flown)[0].min() >= CLEAR
    assert all(p.trajectory_blocked_samples == 0 for p in plans)
    # and it still films: every viewpoint on its sphere at r_d from the predicted actor centre
    for p in plans:
        np.testing.assert_allclose(np.linalg.norm(p.viewpoints_enu_m - p.actor_p_enu_m, axis=1), 5.0, atol=1e-9)


def test_prepared_map_without_occupancy_gets_one(block_map):
    cloud, tree = block_map
    cfg = PlannerConfig()
    rhp = RecedingHorizonPlanner(cfg)
    rhp.set_prepared_map(prepare_background(cloud, cfg.render))  # a map prepared without a grid
    plans, flown = fly(rhp, 6.0)
    assert rhp.counters["clearance_blocked_viewpoints"] > 0
    assert tree.query(np.concatenate([p.viewpoints_enu_m for p in plans]))[0].min() >= CLEAR


def test_prepare_map_builds_the_grid_the_planner_uses(block_map):
    # what the service's map worker calls: the grid is built there, not in the planner thread
    cloud, _ = block_map
    cfg = PlannerConfig()
    prepared = prepare_map(cloud, cfg)
    assert prepared.occupancy is not None
    assert prepared.occupancy.clearance_m == cfg.clearance_m
    assert prepared.occupancy.voxel_m == cfg.occupancy_voxel_m
    rhp = RecedingHorizonPlanner(cfg)
    rhp.set_prepared_map(prepared)
    assert rhp.occupancy is prepared.occupancy  # used as is, not rebuilt


def test_nothing_clear_holds_position():
    # a roof at 2.5 m over the whole area: every candidate (z >= 1.5 m ... 3.0 m) is within
    # 1 m of it, and so is the vehicle
    roof = ground(-15, 15, -15, 15, 0.2)
    roof[:, 2] = 2.5
    xyz = np.concatenate([ground(-15, 15, -15, 15), roof]).astype(np.float32)
    rhp = RecedingHorizonPlanner(PlannerConfig())
    rhp.set_map(RgbCloud(xyz, np.full((len(xyz), 3), 90, np.uint8)))
    start = np.array([4.53, 0.0, 3.01])
    res = rhp.step(north_history(0.0), 0.0, VehicleState(start, np.zeros(3), np.zeros(3), math.pi))
    assert res.replanned and res.error is None and res.plan is not None
    plan = res.plan
    assert plan.indices == (-1, -1, -1, -1) and "holding position" in res.reason
    assert rhp.counters["clearance_hold"] == 1
    np.testing.assert_allclose(plan.viewpoints_enu_m, np.tile(start, (4, 1)))
    np.testing.assert_allclose(plan.trajectory.position(plan.times_s), np.tile(start, (5, 1)), atol=0.05)
    assert np.all(np.isnan(plan.chosen_scores))
