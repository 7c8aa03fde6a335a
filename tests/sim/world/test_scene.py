"""Scene primitives, the default layout, the background cloud and scene files."""

from __future__ import annotations

import numpy as np
import pytest

from darhp.planner.cloud import RgbCloud
from darhp.sim.world.actor import ActorTrack
from darhp.sim.world.scene import (
    Kind,
    Material,
    Primitive,
    SceneError,
    _rot_x,
    _rot_z,
    generate_scene,
    intersect,
    normal_local,
    sample_surface,
)
from darhp.sim.world.scenefile import SceneFileError, read_npz, read_ply, write_npz, write_ply
from darhp.sim.world.world import load_world, make_world, save_world


@pytest.fixture(scope="module")
def world0():
    return make_world(0)


def _prims() -> list[Primitive]:
    R = _rot_z(0.4) @ _rot_x(0.3)
    return [
        Primitive(
            Kind.ELLIPSOID,
            Material.SNOW_PILE,
            np.array([1.0, 2.0, 0.5]),
            R,
            np.array([2.0, 1.0, 1.5]),
        ),
        Primitive(
            Kind.BOX, Material.BRICK, np.array([-1.0, 0.5, 1.0]), R, np.array([1.5, 0.3, 1.0])
        ),
        Primitive(
            Kind.CYLINDER, Material.BARK, np.array([0.5, -1.0, 0.0]), R, np.array([0.6, 0.6, 2.0])
        ),
        Primitive(
            Kind.CONE, Material.FOLIAGE, np.array([0.0, 0.0, 0.3]), R, np.array([1.2, 1.2, 2.5])
        ),
    ]


@pytest.mark.parametrize("k", range(4))
def test_intersection_matches_brute_force_march(k):
    """The analytic nearest hit equals the first inside/outside sign change found by
    marching each ray in 1 mm steps (tolerance: one step plus bisection slack)."""
    prim = _prims()[k]
    rng = np.random.default_rng(k)
    eye = np.array([6.0, -5.0, 3.0])
    c, r = prim.bounding_sphere()
    targets = c + rng.uniform(-1.2 * r, 1.2 * r, size=(300, 3))
    d = targets - eye
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o_l = ((eye - prim.center_m) @ prim.R).astype(np.float32)
    d_l = (d @ prim.R).astype(np.float32)
    t = intersect(prim, o_l, d_l)
    ts = np.arange(0.0, 20.0, 1e-3)
    n_hit = 0
    for i in range(len(d)):
        pts = eye + ts[:, None] * d[i]
        ins = prim.inside(pts, margin_m=0.0)
        first = np.argmax(ins) if ins.any() else -1
        if first < 0:
            assert not np.isfinite(t[i]), f"ray {i}: analytic hit at {t[i]} but march found none"
        else:
            n_hit += 1
            assert abs(t[i] - ts[first]) < 2.5e-3, f"ray {i}: {t[i]} vs march {ts[first]}"
    assert n_hit > 50  # the test really exercised hits


@pytest.mark.parametrize("k", range(4))
def test_samples_lie_on_surface_with_unit_outward_normals(k):
    prim = _prims()[k]
    rng = np.random.default_rng(10 + k)
    from darhp.sim.world.scene import _sample_local

    pl = _sample_local(prim, 2000, rng, None)
    n = normal_local(prim, pl.astype(np.float32))
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    pw = pl @ prim.R.T + prim.center_m
    nw = n @ prim.R.T
    # a small step along the normal leaves the solid, a step against it enters it
    out = prim.inside(pw + 1e-3 * nw, margin_m=0.0)
    inn = prim.inside(pw - 1e-3 * nw, margin_m=0.0)
    assert out.mean() < 0.01 and inn.mean() > 0.97


def test_box_sampling_is_uniform_by_area():
    """Face counts follow face areas (binomial: tolerance 4 standard errors)."""
    prim = Primitive(Kind.BOX, Material.BRICK, np.zeros(3), size_m=np.array([3.0, 1.0, 0.5]))
    from darhp.sim.world.scene import _sample_local

    n = 20000
    p = _sample_local(prim, n, np.random.default_rng(0), None)
    ax = np.argmax(np.abs(p) / prim.size_m, axis=1)
    hx, hy, hz = prim.size_m
    area = np.array([hy * hz, hx * hz, hx * hy])
    expect = area / area.sum()
    got = np.bincount(ax, minlength=3) / n
    se = np.sqrt(expect * (1 - expect) / n)
    assert np.all(np.abs(got - expect) < 4 * se)


def test_same_seed_same_world_different_seed_different():
    a = make_world(3, points=20_000)
    b = make_world(3, points=20_000)
    c = make_world(4, points=20_000)
    assert np.array_equal(a.background.xyz, b.background.xyz)
    assert np.array_equal(a.background.rgb, b.background.rgb)
    assert np.array_equal(a.actor_body.xyz, b.actor_body.xyz)
    assert len(c.background) == 20_000
    assert not np.array_equal(a.background.xyz, c.background.xyz)
    assert [p.name for p in a.scene.primitives] == [p.name for p in b.scene.primitives]
    assert not all(
        np.allclose(p.center_m, q.center_m) for p, q in zip(a.scene.primitives, c.scene.primitives)
    )


def test_default_world_size_and_content(world0):
    bg = world0.background
    assert abs(len(bg) - 200_000) <= 20_000  # exactly 200k by construction; brief asks 10 %
    lo, hi = bg.bounds()
    assert lo[2] >= -1e-3 and hi[2] < 12.0
    kinds = {p.kind for p in world0.scene.primitives}
    assert kinds == {Kind.PLANE, Kind.ELLIPSOID, Kind.BOX, Kind.CYLINDER, Kind.CONE}
    names = [p.name for p in world0.scene.primitives]
    assert "house" in names and "roof" in names
    assert sum(n.startswith("pile") for n in names) >= 8
    assert sum(n.startswith("wall") for n in names) >= 3
    # colours: mostly white snow, a clear share of red brick, some dark green
    r, g, b = (bg.rgb[:, i].astype(int) for i in range(3))
    white = (r > 190) & (g > 190) & (b > 190)
    brick = (r - b > 50) & (r > 90)
    green = (g - r > 15) & (g < 120)
    assert white.mean() > 0.6
    assert 0.02 < brick.mean() < 0.3
    assert green.mean() > 0.002


def test_no_background_point_is_buried(world0):
    """Points inside another solid (ground under piles, trunk tops in crowns) are removed."""
    xyz = world0.background.xyz.astype(np.float64)
    for p in world0.scene.primitives:
        if p.kind == Kind.PLANE:
            continue
        assert not np.any(p.inside(xyz, margin_m=5e-3)), p.name


def test_route_is_clear_of_obstacles(world0):
    """The actor never walks through an object: its body column along the whole walk is
    outside every solid (checked every 0.1 s at five heights, with 0.35 m of body radius)."""
    ts = np.arange(0.0, world0.track.duration_s, 0.1)
    feet = world0.track.positions_at(ts)
    ring = 0.35 * np.array(
        [[np.cos(a), np.sin(a), 0.0] for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)]
    )
    pts = np.concatenate(
        [feet + ring[k] + [0, 0, z] for k in range(8) for z in (0.1, 0.5, 0.9, 1.3, 1.7)]
    )
    for p in world0.scene.primitives:
        if p.kind != Kind.PLANE:
            assert not np.any(p.inside(pts, margin_m=0.0)), p.name


def test_sampling_rejects_bad_input():
    with pytest.raises(SceneError, match="n_points"):
        sample_surface(tuple(_prims()), 0, np.random.default_rng(0))
    with pytest.raises(SceneError, match="non-positive size"):
        Primitive(Kind.BOX, Material.BRICK, np.zeros(3), size_m=np.array([1.0, 0.0, 1.0]))
    with pytest.raises(SceneError, match="shapes"):
        Primitive(Kind.BOX, Material.BRICK, np.zeros(2))


def test_generate_scene_is_pure_function_of_seed():
    a, b = generate_scene(7), generate_scene(7)
    for p, q in zip(a.primitives, b.primitives):
        assert (
            p.kind == q.kind
            and np.array_equal(p.center_m, q.center_m)
            and np.array_equal(p.size_m, q.size_m)
        )


# ---- files -------------------------------------------------------------------------------


def _small_cloud() -> RgbCloud:
    rng = np.random.default_rng(5)
    return RgbCloud(
        rng.uniform(-10, 10, (500, 3)).astype(np.float32),
        rng.integers(0, 256, (500, 3)).astype(np.uint8),
    )


@pytest.mark.parametrize("binary", [True, False])
def test_ply_round_trip(tmp_path, binary):
    c = _small_cloud()
    p = tmp_path / "scene.ply"
    write_ply(p, c, binary=binary)
    d = read_ply(p)
    assert np.array_equal(d.rgb, c.rgb)
    # ASCII keeps 6 significant digits: |x| <= 10 -> error <= 5e-5
    assert np.allclose(d.xyz, c.xyz, atol=0 if binary else 5e-5)


def test_ply_foreign_layout(tmp_path):
    """A PLY with doubles, extra properties, float colours and a face element."""
    head = (
        "ply\nformat ascii 1.0\ncomment other tool\nelement vertex 2\nproperty double x\n"
        "property double y\nproperty double z\nproperty float nx\nproperty float r\n"
        "property float g\nproperty float b\nelement face 1\nproperty list uchar int vertex_indices\n"
        "end_header\n1.5 2 3 0 1 0.5 0\n-1 0 0.25 1 0 0 1\n3 0 1 1\n"
    )
    p = tmp_path / "x.ply"
    p.write_text(head)
    c = read_ply(p)
    assert np.allclose(c.xyz, [[1.5, 2, 3], [-1, 0, 0.25]])
    assert c.rgb.tolist() == [[255, 128, 0], [0, 0, 255]]


def test_ply_errors(tmp_path):
    p = tmp_path / "bad.ply"
    p.write_bytes(b"hello")
    with pytest.raises(SceneFileError, match="not a PLY"):
        read_ply(p)
    write_ply(p, _small_cloud())
    p.write_bytes(p.read_bytes()[:-100])
    with pytest.raises(SceneFileError, match="truncated"):
        read_ply(p)
    p.write_text(
        "ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nend_header\n"
    )
    with pytest.raises(SceneFileError, match="no 'y'"):
        read_ply(p)
    with pytest.raises(SceneFileError, match="cannot read"):
        read_ply(tmp_path / "missing.ply")


def test_npz_round_trip_world(tmp_path, world0):
    p = tmp_path / "world.npz"
    save_world(world0, p)
    d = read_npz(p)
    assert np.array_equal(d["cloud"].xyz, world0.background.xyz)
    assert np.array_equal(d["cloud"].rgb, world0.background.rgb)
    assert np.array_equal(d["actor_cloud"].xyz, world0.actor_body.xyz)
    assert np.allclose(d["actor_path_enu_m"], world0.track.waypoints_enu_m)
    assert d["actor_speed_m_s"] == pytest.approx(1.3)
    w = load_world(p)
    assert w.scene.points is not None and w.scene.primitives == ()
    assert np.array_equal(w.background.xyz, world0.background.xyz)
    # the same route, duration and speed limit: the same walk (speed phases from seed 0)
    for t in (0.0, 12.3, 40.0, 60.0):
        assert np.allclose(w.track.pose_at(t).p_enu_m, world0.track.pose_at(t).p_enu_m, atol=1e-6)


def test_npz_minimal_and_errors(tmp_path):
    c = _small_cloud()
    p = tmp_path / "m.npz"
    write_npz(p, c)
    w = load_world(p, duration_s=20.0)
    assert w.track.duration_s == 20.0 and len(w.background) == 500
    np.savez(tmp_path / "bad.npz", xyz=np.zeros((3, 3)))
    with pytest.raises(SceneFileError, match="no 'rgb'"):
        load_world(tmp_path / "bad.npz")
    np.savez(
        tmp_path / "bad2.npz",
        xyz=np.zeros((3, 3)),
        rgb=np.zeros((3, 3), np.uint8),
        actor_path_enu_m=np.zeros((1, 3)),
    )
    with pytest.raises(SceneFileError, match="actor_path_enu_m"):
        load_world(tmp_path / "bad2.npz")
    with pytest.raises(SceneFileError, match="unknown scene file type"):
        load_world(tmp_path / "x.obj")


def test_ply_world_uses_user_path_less_default(tmp_path):
    c = _small_cloud()
    p = tmp_path / "u.ply"
    write_ply(p, c)
    w = load_world(p)
    assert isinstance(w.track, ActorTrack) and w.track.duration_s == 60.0
    lo, hi = c.bounds()
    pos = w.track.positions_at(np.linspace(0, 60, 50))
    assert np.all(pos[:, :2] >= lo[:2]) and np.all(pos[:, :2] <= hi[:2])


def test_ply_big_endian(tmp_path):
    dt = np.dtype(
        [("x", ">f8"), ("y", ">f8"), ("z", ">f8"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    )
    arr = np.zeros(3, dt)
    arr["x"], arr["y"], arr["z"] = [1, 2, 3], [4, 5, 6], [7, 8, 9]
    arr["red"], arr["green"], arr["blue"] = [10, 20, 30], [40, 50, 60], [70, 80, 90]
    head = (
        "ply\nformat binary_big_endian 1.0\nelement vertex 3\nproperty double x\nproperty double y\n"
        "property double z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    p = tmp_path / "be.ply"
    p.write_bytes(head.encode() + arr.tobytes())
    c = read_ply(p)
    assert np.allclose(c.xyz, [[1, 4, 7], [2, 5, 8], [3, 6, 9]])
    assert c.rgb[:, 0].tolist() == [10, 20, 30] and c.rgb[:, 2].tolist() == [70, 80, 90]


def test_point_density_is_configurable():
    w = make_world(1, points=50_000, duration_s=30.0)
    assert len(w.background) == 50_000
    assert w.track.duration_s == 30.0


# ---- mixed scenes (issue 11) ------------------------------------------------------------


def test_mixed_scenes_are_deterministic_and_differ_by_seed():
    from darhp.sim.world.scene import generate_scene

    a, b, c = (generate_scene(s, kind="mixed") for s in (5, 5, 6))
    key = [(p.name, int(p.material), tuple(np.round(p.center_m, 9))) for p in a.primitives]
    assert key == [(p.name, int(p.material), tuple(np.round(p.center_m, 9))) for p in b.primitives]
    assert key != [(p.name, int(p.material), tuple(np.round(p.center_m, 9))) for p in c.primitives]
    with pytest.raises(SceneError, match="scene kind"):
        generate_scene(0, kind="moon")


def test_mixed_scenes_put_a_ground_border_along_every_leg_and_use_every_material():
    """Every leg has a ground patch of another material than the base ground whose long
    edge runs 0-1.2 m beside the walking line; over 40 seeds every ground material, wall
    material, hedge, fence and outfit occurs; patch tops are distinct (no z-fighting)."""
    from darhp.sim.world.actor import OUTFITS
    from darhp.sim.world.scene import GROUND_MATERIALS, Material, generate_scene

    seen_mat, seen_outfit, seen_kind = set(), set(), set()
    for seed in range(40):
        sc = generate_scene(seed, kind="mixed")
        base = sc.primitives[0].material
        patches = [p for p in sc.primitives if p.name.startswith("patch")]
        assert len(patches) == len(sc.route_enu_m) - 1
        tops = [p.center_m[2] + p.size_m[2] for p in sc.primitives if "patch" in p.name]
        assert len(set(np.round(tops, 6))) == len(tops) and max(tops) < 0.05
        for i, p in enumerate(patches):
            assert p.material != base
            a, b = sc.route_enu_m[i, :2], sc.route_enu_m[i + 1, :2]
            u = (b - a) / np.linalg.norm(b - a)
            nrm = np.array([-u[1], u[0]])
            centre_off = float((p.center_m[:2] - 0.5 * (a + b)) @ nrm)
            edge = min(abs(centre_off - p.size_m[1]), abs(centre_off + p.size_m[1]))
            assert edge <= 1.2 + 1e-9
        seen_mat |= {p.material for p in sc.primitives}
        seen_kind |= {p.name.rstrip("0123456789") for p in sc.primitives}
        torso = next(p for p in sc.actor_parts if p.name == "torso")
        leg = next(p for p in sc.actor_parts if p.name == "leg_l")
        seen_outfit.add((torso.material, leg.material))
    assert (
        set(GROUND_MATERIALS) <= seen_mat
        and {Material.BRICK, Material.CONCRETE, Material.WOOD} <= seen_mat
    )
    assert {"wall", "hedge", "fence", "house", "lpatch"} <= seen_kind
    assert len(seen_outfit) == len(OUTFITS)


@pytest.mark.parametrize("seed", [1000, 1003])
def test_mixed_route_is_clear_of_obstacles(seed):
    """The actor's body column never enters a solid of a mixed scene (ground patches are
    only 1-4 cm high, below the column's lowest sample)."""
    w = make_world(seed, points=2000, kind="mixed")
    ts = np.arange(0.0, w.track.duration_s, 0.1)
    feet = w.track.positions_at(ts)
    ring = 0.35 * np.array(
        [[np.cos(a), np.sin(a), 0.0] for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)]
    )
    pts = np.concatenate(
        [feet + ring[k] + [0, 0, z] for k in range(8) for z in (0.1, 0.5, 0.9, 1.3, 1.7)]
    )
    for p in w.scene.primitives:
        if p.kind != Kind.PLANE:
            assert not np.any(p.inside(pts, margin_m=0.0)), p.name
    # the actor cloud wears the scene's outfit: its torso-height points have the jacket's
    # colour (base albedo under the mean sky + sun shading, about 0.8-1.0)
    from darhp.sim.world.scene import _BASE

    torso = next(p for p in w.scene.actor_parts if p.name == "torso")
    z = w.actor_body.xyz[:, 2]
    mean = w.actor_body.rgb[(z > 1.0) & (z < 1.3)].astype(float).mean(axis=0)
    want = 255 * np.array(_BASE[torso.material]) * 0.9
    assert np.all(np.abs(mean - want) < 45), (mean, want)


# ---- camouflage scenes: the view from behind is poor by construction --------------------


@pytest.mark.parametrize("seed", [3, 1001])
def test_camouflage_puts_the_actor_on_a_path_of_its_colour_with_a_contrasting_side(seed):
    """Every walked point lies on a path of the outfit's camouflage ground (the highest
    patch under it); every leg with a side structure has it 2.3-3.5 m from the walking
    line, in one of the two wall/hedge/fence materials farthest from the jacket, and
    farther in colour from the jacket than the path; the body column never enters a solid."""
    from darhp.sim.world.scene import (
        _BASE,
        CAMOUFLAGE_GROUND,
        Material,
        generate_scene,
    )

    sc = generate_scene(seed, kind="camouflage")
    key = [(p.name, int(p.material), tuple(p.center_m)) for p in sc.primitives]
    again = generate_scene(seed, kind="camouflage").primitives
    assert key == [(p.name, int(p.material), tuple(p.center_m)) for p in again]
    jacket = next(p for p in sc.actor_parts if p.name == "torso").material
    outfit = {
        Material.CLOTH_WHITE: "white",
        Material.CLOTH_BLACK: "black",
        Material.CLOTH_RED: None,
        Material.CLOTH_BLUE: "blue",
    }[jacket]
    path_mat = CAMOUFLAGE_GROUND[outfit] if outfit else Material.TARTAN
    paths = [p for p in sc.primitives if p.name.startswith("path")]
    assert len(paths) == len(sc.route_enu_m) - 1 and {p.material for p in paths} == {path_mat}

    def dist(a, b):
        return float(np.linalg.norm(np.subtract(_BASE[a], _BASE[b])))

    w = make_world(seed, points=2000, kind="camouflage")
    feet = w.track.positions_at(np.arange(0.0, w.track.duration_s, 0.2))
    on = np.zeros(len(feet), bool)
    for p in paths:
        on |= p.inside(feet - [0, 0, 0.001], margin_m=0.0)
    assert on.all()
    sides = [p for p in sc.primitives if p.name.startswith("side")]
    assert len(sides) >= 3
    for p in sides:
        i = int(p.name[4:])
        a, b = sc.route_enu_m[i, :2], sc.route_enu_m[i + 1, :2]
        u = (b - a) / np.linalg.norm(b - a)
        off = abs(float((p.center_m[:2] - 0.5 * (a + b)) @ np.array([-u[1], u[0]])))
        assert 2.3 <= off - p.size_m[1] <= 3.5 + 1e-9
        assert dist(p.material, jacket) > dist(path_mat, jacket)
    ring = 0.35 * np.array(
        [[np.cos(a), np.sin(a), 0.0] for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)]
    )
    pts = np.concatenate(
        [feet + ring[k] + [0, 0, z] for k in range(8) for z in (0.1, 0.5, 0.9, 1.3, 1.7)]
    )
    for p in sc.primitives:
        if p.kind != Kind.PLANE and not p.name.startswith("path"):
            assert not np.any(p.inside(pts, margin_m=0.0)), p.name
