"""Synthetic point-cloud scenes: the one scene builder of the tests and the benchmarks.

Point clouds only (the simulator's ray-castable world is ``sim.world.scene``), built from a
few shared pieces (box surfaces, patchy or speckled ground) and seeded generators, so that
every test and benchmark that needs a map or an actor gets it from here:

- ``patch_yard``: a ground square with coloured 8 m patches (some actor-coloured) and a
  dozen box houses; the renderer's and the score's tests.
- ``snow_yard``: a 60 m snowy yard with mounds, brick walls and a dark shed; the
  ``darhp bench replan`` workload.
- ``box_actor`` (blue shirt, dark trousers) and ``white_actor`` (white clothes), actor clouds
  in the body frame (feet at the origin, x forward, z up).
- ``box_surface``: points on the faces of an axis-aligned box, for obstacle tests.

Every function draws only from the generator it is given (or seeds its own), so equal
arguments give equal clouds.
"""

from __future__ import annotations

import numpy as np

from ...planner.cloud import RgbCloud

ACTOR_SHIRT_RGB = (90, 170, 230)
ACTOR_TROUSERS_RGB = (40, 40, 60)


def box_surface(
    lo: np.ndarray | list[float],
    hi: np.ndarray | list[float],
    rng: np.random.Generator,
    *,
    n: int | None = None,
    spacing_m: float | None = None,
) -> np.ndarray:
    """Points (M, 3) on the faces of the box [lo, hi].

    Exactly one of ``n`` and ``spacing_m``: ``n`` points uniform by area on the five faces
    without the bottom (a building on the ground), or about ``spacing_m`` apart on all six
    faces (an obstacle seen from anywhere)."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    if (n is None) == (spacing_m is None):
        raise ValueError("give exactly one of n and spacing_m")
    if n is not None:
        ext = hi - lo
        areas = np.array([ext[1] * ext[2]] * 2 + [ext[0] * ext[2]] * 2 + [ext[0] * ext[1]])
        face = rng.choice(5, size=n, p=areas / areas.sum())
        p = lo + rng.random((n, 3)) * ext
        p[face == 0, 0] = lo[0]
        p[face == 1, 0] = hi[0]
        p[face == 2, 1] = lo[1]
        p[face == 3, 1] = hi[1]
        p[face == 4, 2] = hi[2]
        return p
    assert spacing_m is not None
    pts = []
    for ax in range(3):
        o = [a for a in range(3) if a != ax]
        m = int((hi[o[0]] - lo[o[0]]) * (hi[o[1]] - lo[o[1]]) / spacing_m**2) + 1
        for side in (lo[ax], hi[ax]):
            q = rng.uniform(lo, hi, (m, 3))
            q[:, ax] = side
            pts.append(q)
    return np.concatenate(pts)


def patch_yard(rng: np.random.Generator, n_points: int = 200_000, size_m: float = 80.0) -> RgbCloud:
    """A ground square of ``size_m`` with coloured 8 m patches (some actor-coloured) and a
    dozen box houses; about 70 % of the points on the ground. ENU metres, ground at z = 0."""
    palette = np.array(
        [
            [70, 140, 60],
            [120, 100, 70],
            [130, 130, 130],
            [200, 190, 150],
            list(ACTOR_SHIRT_RGB),
            [60, 90, 40],
        ],
        float,
    )
    n_ground = int(0.7 * n_points)
    g = np.column_stack([(rng.random((n_ground, 2)) - 0.5) * size_m, np.zeros(n_ground)])
    cell = np.floor(g[:, :2] / 8.0).astype(np.int64)
    patch = ((cell[:, 0] * 7 + cell[:, 1] * 13) % len(palette) + len(palette)) % len(palette)
    g_rgb = palette[patch] + rng.normal(0, 8, (n_ground, 3))
    parts = [g]
    colours = [g_rgb]
    n_left = n_points - n_ground
    n_houses = 12
    for i in range(n_houses):
        c = (rng.random(2) - 0.5) * (size_m - 10)
        half = rng.uniform(1.5, 4.0, 2)
        h = rng.uniform(2.5, 6.0)
        lo = np.array([c[0] - half[0], c[1] - half[1], 0.0])
        hi = np.array([c[0] + half[0], c[1] + half[1], h])
        m = (
            n_left // n_houses
            if i < n_houses - 1
            else n_left - (n_houses - 1) * (n_left // n_houses)
        )
        parts.append(box_surface(lo, hi, rng, n=m))
        base = palette[rng.integers(len(palette))] if i % 3 else np.array(ACTOR_SHIRT_RGB, float)
        colours.append(base + rng.normal(0, 8, (m, 3)))
    xyz = np.concatenate(parts).astype(np.float32)
    rgb = np.clip(np.concatenate(colours), 0, 255).astype(np.uint8)
    return RgbCloud(xyz, rgb)


def box_actor(rng: np.random.Generator, n_points: int = 3000) -> RgbCloud:
    """A 0.5 x 0.3 x 1.8 m box person in the body frame (origin at the feet): shirt above
    0.9 m, trousers below."""
    p = box_surface([-0.15, -0.25, 0.0], [0.15, 0.25, 1.8], rng, n=n_points)
    rgb = np.where(p[:, 2:3] > 0.9, np.array(ACTOR_SHIRT_RGB), np.array(ACTOR_TROUSERS_RGB))
    rgb = np.clip(rgb + rng.normal(0, 6, rgb.shape), 0, 255).astype(np.uint8)
    return RgbCloud(p.astype(np.float32), rgb)


def snow_yard(n_points: int, seed: int) -> RgbCloud:
    """A 60 m x 60 m snowy yard centred on the origin (ENU), ``n_points`` points.

    45 % ground (snow white with grey speckle), 20 % four snow mounds, 25 % brick walls
    (north and east sides and a wall segment in the middle), 10 % a dark shed to the west.
    """
    rng = np.random.default_rng(seed)
    n_ground = int(0.45 * n_points)
    n_mound = int(0.20 * n_points)
    n_wall = int(0.25 * n_points)
    n_shed = n_points - n_ground - n_mound - n_wall
    parts_xyz = []
    parts_rgb = []

    g = rng.uniform(-30, 30, size=(n_ground, 2))
    parts_xyz.append(np.column_stack([g, rng.normal(0.0, 0.01, n_ground)]))
    shade = rng.integers(225, 256, size=(n_ground, 1))
    rgb = np.repeat(shade, 3, axis=1)
    speck = rng.random(n_ground) < 0.05
    rgb[speck] = rng.integers(120, 170, size=(int(speck.sum()), 1))
    parts_rgb.append(rgb)

    centres = np.array([[8.0, -6.0], [-10.0, 9.0], [12.0, 10.0], [-6.0, -12.0]])
    radii = np.array([3.0, 2.5, 3.5, 2.0])
    k = rng.integers(0, len(centres), n_mound)
    u = rng.normal(size=(n_mound, 3))
    u[:, 2] = np.abs(u[:, 2])
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    parts_xyz.append(
        np.column_stack([centres[k] + radii[k, None] * u[:, :2], radii[k] * u[:, 2] * 0.6])
    )
    parts_rgb.append(np.repeat(rng.integers(230, 256, size=(n_mound, 1)), 3, axis=1))

    # walls: (x0, y0, x1, y1, height)
    walls = np.array([[-30, 30, 30, 30, 4.0], [30, -30, 30, 30, 4.0], [-4, 4, 6, 4, 3.0]])
    lengths = np.hypot(walls[:, 2] - walls[:, 0], walls[:, 3] - walls[:, 1])
    w = rng.choice(len(walls), n_wall, p=lengths / lengths.sum())
    s = rng.random(n_wall)
    h = rng.random(n_wall) * walls[w, 4]
    parts_xyz.append(
        np.column_stack(
            [
                walls[w, 0] + s * (walls[w, 2] - walls[w, 0]),
                walls[w, 1] + s * (walls[w, 3] - walls[w, 1]),
                h,
            ]
        )
    )
    brick = np.array([150, 60, 45]) + rng.integers(-20, 21, size=(n_wall, 1))
    mortar = (np.floor(h / 0.08) % 4) == 0
    brick[mortar] = [190, 180, 170]
    parts_rgb.append(brick)

    f = rng.random(n_shed)
    face = rng.integers(0, 3, n_shed)
    sx = np.where(face == 0, -20.0, -20.0 + 6.0 * f)
    sy = np.where(face == 0, -5.0 + 10.0 * f, np.where(face == 1, -5.0, 5.0))
    parts_xyz.append(np.column_stack([sx, sy, rng.random(n_shed) * 3.0]))
    parts_rgb.append(np.repeat(rng.integers(30, 60, size=(n_shed, 1)), 3, axis=1))

    xyz = np.concatenate(parts_xyz).astype(np.float32)
    rgb = np.clip(np.concatenate(parts_rgb), 0, 255).astype(np.uint8)
    return RgbCloud(xyz, rgb)


def white_actor(n_points: int, seed: int) -> RgbCloud:
    """A standing person in white clothes, body frame at the feet (x forward, z up)."""
    rng = np.random.default_rng(seed + 1)
    z = rng.random(n_points) * 1.75
    a = rng.random(n_points) * 2 * np.pi
    r = np.where(z > 1.5, 0.11, np.where(z > 0.85, 0.22, 0.16))
    xyz = np.column_stack([r * np.cos(a) * 0.7, r * np.sin(a), z])
    rgb = np.where((z > 1.5)[:, None], np.array([200, 160, 130]), np.array([240, 240, 240]))
    rgb = np.where((z < 0.85)[:, None], np.array([225, 225, 230]), rgb)
    rgb = rgb + rng.integers(-8, 9, size=(n_points, 1))
    return RgbCloud(xyz.astype(np.float32), np.clip(rgb, 0, 255).astype(np.uint8))
