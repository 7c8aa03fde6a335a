"""Geofence clipping, speed clamping and the setpoint jump limiter, against brute force."""

from __future__ import annotations

import numpy as np
import pytest

from darhp.service.geofence import Geofence, clamp_norm, limit_step


def _fence() -> Geofence:
    return Geofence(
        np.array([1.0, -2.0, 0.5]), radius_m=10.0, min_altitude_m=1.5, max_altitude_m=20.0
    )


def _brute_projection(fence: Geofence, p: np.ndarray) -> np.ndarray:
    """Closest fence point by dense search over (r, z) in the point's vertical half-plane
    (the projection onto a vertical cylinder keeps the point's azimuth)."""
    h = fence.home_enu_m
    ang = np.arctan2(p[1] - h[1], p[0] - h[0])
    r, z = np.meshgrid(
        np.linspace(0, fence.radius_m, 201),
        np.linspace(fence.min_altitude_m, fence.max_altitude_m, 371),
    )
    pts = np.stack([h[0] + r * np.cos(ang), h[1] + r * np.sin(ang), h[2] + z], axis=-1).reshape(
        -1, 3
    )
    return pts[int(np.argmin(np.linalg.norm(pts - p, axis=1)))]


def test_inside_points_are_unchanged() -> None:
    f = _fence()
    p = np.array([3.0, 1.0, 5.0])
    q, moved = f.clip(p)
    assert not moved
    np.testing.assert_array_equal(q, p)
    assert f.contains(p)


@pytest.mark.parametrize(
    "p",
    [
        [30.0, 4.0, 6.0],
        [1.0, -2.0, 100.0],
        [-20.0, -30.0, -4.0],
        [5.0, 5.0, 0.9],
        [11.5, -2.0, 25.0],
    ],
)
def test_clip_is_the_euclidean_projection(p: list[float]) -> None:
    f = _fence()
    p = np.array(p)
    q, moved = f.clip(p)
    assert moved
    assert f.contains(q)
    brute = _brute_projection(f, p)
    # grid spacing: 0.05 m in r and 0.05 m in z -> distance to the true projection within ~0.05 m
    assert np.linalg.norm(q - p) <= np.linalg.norm(brute - p) + 1e-9
    np.testing.assert_allclose(q, brute, atol=0.06)


def test_clip_random_points_never_leave_the_fence() -> None:
    f = _fence()
    rng = np.random.default_rng(3)
    for p in rng.uniform(-40, 40, size=(500, 3)):
        q, _ = f.clip(p)
        assert f.contains(q)
        # idempotent
        q2, moved2 = f.clip(q)
        assert not moved2
        np.testing.assert_allclose(q2, q)


def test_bad_fences_are_rejected() -> None:
    with pytest.raises(ValueError, match="radius_m"):
        Geofence(np.zeros(3), 0.0, 1.0, 2.0)
    with pytest.raises(ValueError, match="must exceed"):
        Geofence(np.zeros(3), 5.0, 3.0, 2.0)


def test_clamp_norm_keeps_direction() -> None:
    v = np.array([3.0, 4.0, 12.0])  # |v| = 13
    w, clamped = clamp_norm(v, 6.5)
    assert clamped
    np.testing.assert_allclose(w, v / 2)
    w, clamped = clamp_norm(v, 13.0)
    assert not clamped
    np.testing.assert_array_equal(w, v)


def test_limit_step_slews_at_the_limit() -> None:
    prev = np.zeros(3)
    target = np.array([10.0, 0.0, 0.0])
    p = prev
    steps = 0
    while not np.allclose(p, target):
        p, _ = limit_step(p, target, 0.1)  # 5 m/s * 20 ms
        steps += 1
    assert steps == 100  # 10 m at 0.1 m per tick
    q, limited = limit_step(None, target, 0.1)
    assert not limited
    np.testing.assert_array_equal(q, target)


def test_shrunk_fence() -> None:
    f = _fence().shrunk(1.0)
    assert (f.radius_m, f.min_altitude_m, f.max_altitude_m) == (9.0, 2.5, 19.0)
    np.testing.assert_array_equal(f.home_enu_m, _fence().home_enu_m)
    with pytest.raises(ValueError, match="radius_m"):
        _fence().shrunk(10.0)
