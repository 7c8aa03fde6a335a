"""Small synthetic scenes for the renderer's tests and timing (private).

Not the simulator's world (sim/ owns that); just enough structure for the renderer and the
detectability score: a coloured ground with patches, box houses, and an actor.
"""

from __future__ import annotations

import numpy as np

from .cloud import RgbCloud

ACTOR_SHIRT_RGB = (90, 170, 230)
ACTOR_TROUSERS_RGB = (40, 40, 60)


def _box_surface(rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray, n: int) -> np.ndarray:
    """n points (n, 3) uniformly on the 5 faces (no bottom) of the box [lo, hi]."""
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


def synthetic_background(rng: np.random.Generator, n_points: int = 200_000, size_m: float = 80.0) -> RgbCloud:
    """A ground square of ``size_m`` with coloured 8 m patches (some actor-coloured) and a
    dozen box houses; about 70 % of the points on the ground. ENU metres, ground at z = 0."""
    palette = np.array(
        [[70, 140, 60], [120, 100, 70], [130, 130, 130], [200, 190, 150], list(ACTOR_SHIRT_RGB), [60, 90, 40]],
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
        m = n_left // n_houses if i < n_houses - 1 else n_left - (n_houses - 1) * (n_left // n_houses)
        parts.append(_box_surface(rng, lo, hi, m))
        base = palette[rng.integers(len(palette))] if i % 3 else np.array(ACTOR_SHIRT_RGB, float)
        colours.append(base + rng.normal(0, 8, (m, 3)))
    xyz = np.concatenate(parts).astype(np.float32)
    rgb = np.clip(np.concatenate(colours), 0, 255).astype(np.uint8)
    return RgbCloud(xyz, rgb)


def synthetic_actor(rng: np.random.Generator, n_points: int = 3000) -> RgbCloud:
    """A 0.5 x 0.3 x 1.8 m box person in the body frame (origin at the feet): shirt above
    0.9 m, trousers below."""
    p = _box_surface(rng, np.array([-0.15, -0.25, 0.0]), np.array([0.15, 0.25, 1.8]), n_points)
    rgb = np.where(p[:, 2:3] > 0.9, np.array(ACTOR_SHIRT_RGB), np.array(ACTOR_TROUSERS_RGB))
    rgb = np.clip(rgb + rng.normal(0, 6, rgb.shape), 0, 255).astype(np.uint8)
    return RgbCloud(p.astype(np.float32), rgb)
