"""Footage camera: ray casting against analytic answers, masks, boxes, occlusion, splats."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

from darhp.planner.camera import CameraPose, PinholeCamera
from darhp.planner.cloud import RgbCloud
from darhp.sim.eval.footage import FootageCamera, mask_box
from darhp.sim.world.actor import ACTOR_HEIGHT_M, ActorTrack, actor_cloud, actor_parts
from darhp.sim.world.scene import Kind, Material, Primitive, Scene, SceneError, _rot_z
from darhp.sim.world.world import World, make_world

GROUND = Primitive(Kind.PLANE, Material.SNOW_GROUND, np.zeros(3), size_m=np.zeros(3), name="ground")
ROUTE = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])


def _world(prims, points: RgbCloud | None = None, route=ROUTE) -> World:
    scene = Scene(
        tuple(prims), actor_parts(), np.array([-20.0, -20]), np.array([20.0, 20]), route, points, 0
    )
    bg = (
        points
        if points is not None
        else RgbCloud(np.zeros((1, 3), np.float32), np.zeros((1, 3), np.uint8))
    )
    return World(scene, bg, actor_cloud(300), ActorTrack(route, duration_s=10.0))


@pytest.fixture(scope="module")
def world0():
    return make_world(0, points=20_000)


@pytest.fixture(scope="module")
def cam():
    return FootageCamera()


def _look(world, t, offset, height=0.9):
    p = world.track.pose_at(t).p_enu_m
    target = p + np.array([0.0, 0.0, height])
    return CameraPose.look_at(target + np.asarray(offset, float), target), target


def test_box_is_the_tight_box_of_the_mask(world0, cam):
    n_seen = 0
    for t, off in [
        (5.0, (0, -5, 1.5)),
        (20.0, (4, 3, 2.0)),
        (33.0, (5, 0, 3.0)),
        (50.0, (2, -3, 1.0)),
    ]:
        cp, _ = _look(world0, t, off)
        f = cam.render(world0, cp, t)
        assert f.rgb.shape == (240, 320, 3) and f.rgb.dtype == np.uint8
        assert f.actor_mask.shape == (240, 320) and f.depth_m.shape == (240, 320)
        rows, cols = np.nonzero(f.actor_mask)
        if rows.size == 0:
            assert f.actor_box is None
            continue
        n_seen += 1
        x, y, w, h = f.actor_box
        assert (x, y, w, h) == (
            cols.min(),
            rows.min(),
            cols.max() - cols.min() + 1,
            rows.max() - rows.min() + 1,
        )
        assert all(isinstance(v, int) for v in f.actor_box)
    assert n_seen == 4


def test_mask_box_helper():
    m = np.zeros((5, 6), bool)
    assert mask_box(m) is None
    m[1, 2] = m[3, 4] = True
    assert mask_box(m) == (2, 1, 3, 3)


def test_camera_looking_away_sees_no_actor(world0, cam):
    cp, target = _look(world0, 15.0, (0, -5, 1.5))
    away = CameraPose.look_at(cp.eye_enu_m, cp.eye_enu_m + (cp.eye_enu_m - target))
    f = cam.render(world0, away, 15.0)
    assert not f.actor_mask.any() and f.actor_box is None


def test_actor_projects_at_the_image_centre_with_pinhole_size(cam):
    """Looking horizontally at the figure's mid-height from 6 m: the box centre is the
    pinhole projection of the mid point (within 1 px: pixel quantisation of both edges) and
    its height is f * 1.75 / 6 (within 2 px: the figure's depth extent and rounding)."""
    w = _world([GROUND])
    t = 5.0
    mid = w.track.pose_at(t).p_enu_m + np.array([0, 0, ACTOR_HEIGHT_M / 2])
    cp = CameraPose.look_at(mid + np.array([0.0, -6.0, 0.0]), mid)
    f = cam.render(w, cp, t)
    pin = PinholeCamera(320, 240, np.deg2rad(120.0))
    u, v = pin.project(cp.world_to_cam(mid[None, :]))[0]
    assert (u, v) == pytest.approx((160.0, 120.0))
    x, y, bw, bh = f.actor_box
    assert abs(x + bw / 2 - u) <= 1.0 and abs(y + bh / 2 - v) <= 1.0
    assert abs(bh - pin.fy * ACTOR_HEIGHT_M / 6.0) <= 2.0
    # an off-centre view: the box still contains the projected mid point
    cp2 = CameraPose.from_yaw_pitch(mid + np.array([0.0, -6.0, 1.0]), np.pi / 2 + 0.4, -0.2)
    f2 = cam.render(w, cp2, t)
    u2, v2 = pin.project(cp2.world_to_cam(mid[None, :]))[0]
    x, y, bw, bh = f2.actor_box
    assert x <= u2 <= x + bw and y <= v2 <= y + bh
    assert abs(u2 - 160) > 30  # really off centre


def test_wall_between_camera_and_actor_hides_it(cam):
    wall = Primitive(
        Kind.BOX,
        Material.BRICK,
        np.array([5.0, 2.0, 1.5]),
        _rot_z(0.0),
        np.array([6.0, 0.2, 1.5]),
        name="wall",
    )
    t = 5.0
    open_world, walled = _world([GROUND]), _world([GROUND, wall])
    cp, _ = _look(open_world, t, (0.0, 6.0, 0.5))
    assert cam.render(open_world, cp, t).actor_box is not None
    f = cam.render(walled, cp, t)
    assert not f.actor_mask.any() and f.actor_box is None
    # the wall is in the picture where the actor was: red brick pixels
    r, b = f.rgb[..., 0].astype(int), f.rgb[..., 2].astype(int)
    assert np.mean((r - b)[100:140, 140:180] > 20) > 0.9  # shaded side: darker red
    # from the other side the actor stands in front of the wall: visible, and the wall
    # behind it is the background (easy: white on red)
    cp2, _ = _look(walled, t, (0.0, -5.0, 0.3))
    f2 = cam.render(walled, cp2, t)
    assert f2.actor_box is not None
    x, y, bw, bh = f2.actor_box
    ring = np.zeros_like(f2.actor_mask)
    ring[max(y - 4, 0) : y + bh + 4, max(x - 4, 0) : x + bw + 4] = True
    ring &= ~f2.actor_mask
    rr, bb = f2.rgb[..., 0].astype(int)[ring], f2.rgb[..., 2].astype(int)[ring]
    assert np.mean(rr - bb > 40) > 0.5


def test_ground_depth_matches_analytic_plane(cam):
    """Camera 3 m up pitched 30 degrees down, actor behind it: every ground pixel's depth
    is the ray-plane answer; rays above the horizon are sky (inf)."""
    w = _world([GROUND])
    eye = np.array([5.0, 10.0, 3.0])  # actor walks along y = 0, camera looks north
    cp = CameraPose.from_yaw_pitch(eye, np.pi / 2, -np.pi / 6)
    f = cam.render(w, cp, 5.0)
    assert not f.actor_mask.any()
    pin = PinholeCamera(320, 240, np.deg2rad(120.0))
    jj, ii = np.meshgrid(np.arange(320) + 0.5, np.arange(240) + 0.5)
    d_cam = np.stack([(jj - pin.cx) / pin.fx, (ii - pin.cy) / pin.fy, np.ones_like(jj)], -1)
    d_w = d_cam @ cp.R_world_cam.T
    with np.errstate(divide="ignore"):
        z_expect = np.where(d_w[..., 2] < 0, eye[2] / -d_w[..., 2], np.inf)  # d_cam z = 1
    ground = np.isfinite(z_expect) & (z_expect < 500)
    assert np.allclose(f.depth_m[ground], z_expect[ground], rtol=1e-4)
    assert np.all(np.isinf(f.depth_m[~np.isfinite(z_expect)]))
    sky = ~np.isfinite(f.depth_m)
    assert sky[0].all() and not sky[-1].any()
    assert f.rgb[sky][:, 2].mean() > f.rgb[sky][:, 0].mean()  # blue sky


def test_frames_reproducible_noise_per_frame(world0):
    c = FootageCamera(160, 120, noise_std=3.0, seed=9)
    cp, _ = _look(world0, 70.0, (0, -5, 1.5))  # after the walk: the actor stands still
    a, b = c.render(world0, cp, 70.0), c.render(world0, cp, 70.0)
    assert np.array_equal(a.rgb, b.rgb)
    d = c.render(world0, cp, 71.0)
    assert np.array_equal(a.actor_mask, d.actor_mask) and not np.array_equal(a.rgb, d.rgb)
    clean = FootageCamera(160, 120, noise_std=0.0)
    e, g = clean.render(world0, cp, 70.0), clean.render(world0, cp, 71.0)
    assert np.array_equal(e.rgb, g.rgb)
    diff = a.rgb.astype(float) - e.rgb.astype(float)
    assert 2.0 < diff.std() < 4.0  # about the configured 3 grey levels (clipping aside)


def test_layout_makes_bearing_matter(world0, cam):
    """Along the default route the actor has brick behind it from some bearings and snow
    from others: the paper's white-on-red vs white-on-white choice."""
    best_contrast = []
    for t in (8.0, 27.0, 38.0):  # legs 1, 3 and 4 of the route
        reds = []
        for az in np.linspace(0, 2 * np.pi, 8, endpoint=False):
            cp, _ = _look(world0, t, (5 * np.cos(az), 5 * np.sin(az), 1.2))
            f = cam.render(world0, cp, t)
            if f.actor_box is None:
                reds.append(np.nan)
                continue
            x, y, bw, bh = f.actor_box
            ring = np.zeros_like(f.actor_mask)
            ring[max(y - 6, 0) : y + bh + 6, max(x - 6, 0) : x + bw + 6] = True
            ring &= ~f.actor_mask
            px = f.rgb[ring].astype(int)
            reds.append(np.mean(px[:, 0] - px[:, 2] > 40))
        best_contrast.append((np.nanmax(reds), np.nanmin(reds)))
    assert sum(hi > 0.3 and lo < 0.05 for hi, lo in best_contrast) >= 2, best_contrast


def test_point_scene_is_splatted_without_holes_and_occludes(cam):
    """A points-only wall (4 cm grid) between camera and actor hides the actor; seen from
    the front, the wall's image has no holes (the disks cover the gaps)."""
    gx, gz = np.meshgrid(np.arange(-2.0, 12.0, 0.04), np.arange(0.0, 3.0, 0.04))
    wall = np.column_stack([gx.ravel(), np.full(gx.size, 2.0), gz.ravel()])
    gx2, gy2 = np.meshgrid(np.arange(-6.0, 16.0, 0.15), np.arange(-8.0, 8.0, 0.15))
    ground = np.column_stack([gx2.ravel(), gy2.ravel(), np.zeros(gx2.size)])
    rgb = np.concatenate(
        [np.tile([150, 60, 45], (len(wall), 1)), np.tile([235, 238, 245], (len(ground), 1))]
    )
    pts = RgbCloud(np.concatenate([wall, ground]).astype(np.float32), rgb.astype(np.uint8))
    w = _world([], points=pts)
    t = 5.0
    cp, _ = _look(w, t, (0.0, 6.0, 0.5))
    f = cam.render(w, cp, t)
    assert f.actor_box is None and not f.actor_mask.any()
    r, b = f.rgb[..., 0].astype(int), f.rgb[..., 2].astype(int)
    assert np.mean((r - b)[80:130, 100:220] > 40) == 1.0  # solid wall, no sky holes
    cp2, _ = _look(w, t, (0.0, -5.0, 0.5))
    f2 = cam.render(w, cp2, t)
    assert f2.actor_box is not None
    assert np.isfinite(f2.depth_m[f2.actor_mask]).all()
    # the actor is nearer than the splatted wall behind it
    assert f2.depth_m[f2.actor_mask].max() < 5.5


def test_rejects_bad_camera_pose(world0, cam):
    with pytest.raises(SceneError, match="CameraPose"):
        cam.render(world0, np.eye(4), 1.0)
    cp, _ = _look(world0, 1.0, (0, -5, 1.5))
    with pytest.raises(SceneError, match="not finite"):
        cam.render(world0, cp, float("nan"))


def test_footage_does_not_use_the_planner_renderer():
    root = Path(__file__).resolve().parents[3] / "sim"
    for name in ("eval/footage.py", "world/scene.py", "world/actor.py", "world/world.py"):
        tree = ast.parse((root / name).read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                assert node.module is None or "render" not in node.module, (name, node.module)
            if isinstance(node, ast.Import):
                assert all("render" not in a.name for a in node.names), name


def test_saved_point_scene_renders_like_the_primitive_scene(tmp_path, world0, cam):
    """The NPZ of a world, splatted, shows the same actor box as the ray-cast original
    (the actor is ray cast in both; within 1 px where no object occludes it) and mostly
    the same colours around it (mean absolute difference < 12 grey levels)."""
    from darhp.sim.world.world import load_world, save_world

    p = tmp_path / "w.npz"
    save_world(world0, p)
    wl = load_world(p)
    for t, off in [(5.0, (0, -5, 1.5)), (20.0, (4, 3, 2.0))]:
        cp, _ = _look(world0, t, off)
        a, b = cam.render(world0, cp, t), cam.render(wl, cp, t)
        assert a.actor_box is not None and b.actor_box is not None
        assert np.abs(np.subtract(a.actor_box, b.actor_box)).max() <= 1
        both = np.isfinite(a.depth_m) & np.isfinite(b.depth_m)
        assert both.mean() > 0.4
        diff = np.abs(a.rgb.astype(int) - b.rgb.astype(int))[both].mean()
        assert diff < 12.0, diff


class _NoCulling(FootageCamera):
    """Tests every primitive against every ray (culling only by the 'behind' test)."""

    def _rect(self, prim, cam_pose):
        r = super()._rect(prim, cam_pose)
        return None if r is None else (0, self.height_px, 0, self.width_px)


def test_culling_is_conservative(world0):
    """Screen-rectangle culling changes nothing: frames equal the unculled brute force."""
    fast, brute = FootageCamera(160, 120), _NoCulling(160, 120)
    for t, off in [
        (5.0, (0, -5, 1.5)),
        (20.0, (4, 3, 2.0)),
        (33.0, (5, 0, 3.0)),
        (47.0, (-1, 6, 0.5)),
    ]:
        cp, _ = _look(world0, t, off)
        a, b = fast.render(world0, cp, t), brute.render(world0, cp, t)
        assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.actor_mask, b.actor_mask)
        assert np.array_equal(a.depth_m, b.depth_m)
