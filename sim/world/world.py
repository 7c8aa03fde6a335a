"""The simulated world: scene, background cloud P_b, actor cloud P_a and the actor's walk.

``make_world(seed)`` builds the paper's snowy setting from primitives; ``load_world(path)``
brings a user's coloured point cloud (PLY or NPZ); ``save_world`` writes the NPZ format.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...planner.cloud import RgbCloud
from .actor import ActorTrack, actor_cloud, actor_parts
from .scene import Scene, SceneError, generate_scene, sample_surface
from .scenefile import SceneFileError, read_npz, read_ply, write_npz, write_ply

log = logging.getLogger(__name__)

DEFAULT_ACTOR_POINTS = 3000
DEFAULT_FILE_SPEED_M_S = 1.3


@dataclass(frozen=True, slots=True)
class World:
    """Everything the simulator knows about the world.

    Attributes
    ----------
    scene : Scene, the renderable world (primitives, or points for a file scene).
    background : RgbCloud P_b in the ENU map frame (what the planner gets as its map).
    actor_body : RgbCloud P_a in the actor body frame (feet at the origin, x forward, z up).
    track : ActorTrack, the actor's true walk.
    """

    scene: Scene
    background: RgbCloud
    actor_body: RgbCloud
    track: ActorTrack


def make_world(
    seed: int = 0,
    *,
    points: int = 200_000,
    duration_s: float = 60.0,
    actor_points: int = DEFAULT_ACTOR_POINTS,
    kind: str = "snow",
) -> World:
    """The scene of ``kind`` (see ``sim.world.scene.generate_scene``: the default snowy scene,
    or ``"mixed"``) with ``points`` background points sampled uniformly by visible area,
    the 1.75 m actor in the scene's outfit and a ``duration_s`` walk along the route (max
    1.3 m/s). Deterministic from ``seed``."""
    if points < 1:
        raise SceneError(f"points must be >= 1, got {points}")
    scene = generate_scene(seed, kind=kind)
    rng = np.random.default_rng([seed, 1])
    background = sample_surface(
        scene.primitives, int(points), rng, extent=(scene.extent_lo_m, scene.extent_hi_m)
    )
    track = make_track(scene, duration_s, seed)
    return World(scene, background, actor_cloud(actor_points, seed, scene.actor_parts), track)


def make_track(scene: Scene, duration_s: float, seed: int) -> ActorTrack:
    """The actor's walk along ``scene``'s route (what ``make_world`` uses)."""
    return ActorTrack(scene.route_enu_m, duration_s=duration_s, seed=seed)


def _default_route(cloud: RgbCloud) -> np.ndarray:
    """A loop around the middle of a user cloud, at its ground height (2nd percentile of z)."""
    lo, hi = cloud.bounds()
    z0 = float(np.percentile(cloud.xyz[:, 2], 2.0))
    a = lo[:2] + 0.3 * (hi[:2] - lo[:2])
    b = hi[:2] - 0.3 * (hi[:2] - lo[:2])
    xy = np.array([[a[0], a[1]], [b[0], a[1]], [b[0], b[1]], [a[0], b[1]], [a[0], a[1] + 0.01]])
    return np.column_stack([xy, np.full(len(xy), z0)])


def load_world(
    path: str | Path,
    *,
    duration_s: float | None = None,
    seed: int = 0,
    max_points: int | None = None,
) -> World:
    """A world from a user scene file (PLY or NPZ of coloured ENU points).

    Parameters
    ----------
    path : ``.ply`` or ``.npz`` (see ``sim.world.scenefile``).
    duration_s : the walk's duration; default: the file's ``duration_s``, else the time to
        walk the file's route, else 60 s on a default loop around the cloud's middle.
    seed : actor speed-variation phases and the default actor cloud.
    max_points : randomly keep at most this many background points (None keeps all).

    The scene has no primitives: the footage camera splats the points (see
    ``sim.eval.footage``); the actor is the default figure unless the NPZ has ``actor_xyz``.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    route = speed = actor = file_duration = None
    if suffix == ".ply":
        cloud = read_ply(p)
    elif suffix == ".npz":
        d = read_npz(p)
        cloud, route, speed = d["cloud"], d["actor_path_enu_m"], d["actor_speed_m_s"]
        actor, file_duration = d["actor_cloud"], d["duration_s"]
    else:
        raise SceneFileError(f"{p}: unknown scene file type {suffix!r}; expected .ply or .npz")
    if max_points is not None and len(cloud) > max_points:
        pick = np.sort(
            np.random.default_rng([seed, 2]).choice(len(cloud), max_points, replace=False)
        )
        cloud = RgbCloud(cloud.xyz[pick], cloud.rgb[pick])
    if duration_s is None:
        duration_s = file_duration
    if route is None:
        log.info("%s has no actor_path_enu_m; the actor walks a default loop", p)
        route = _default_route(cloud)
        if duration_s is None:
            duration_s = 60.0
    vmax = DEFAULT_FILE_SPEED_M_S if speed is None else float(speed)
    track = ActorTrack(route, duration_s=duration_s, max_speed_m_s=vmax, seed=seed)
    lo, hi = cloud.bounds()
    scene = Scene(
        (),
        actor_parts(),
        lo[:2].astype(np.float64),
        hi[:2].astype(np.float64),
        np.asarray(route, np.float64),
        cloud,
        -1,
    )
    if actor is None:
        actor = actor_cloud(DEFAULT_ACTOR_POINTS, seed)
    return World(scene, cloud, actor, track)


def save_world(world: World, path: str | Path) -> None:
    """Write the world's clouds and route: NPZ (all keys) or PLY (background only)."""
    p = Path(path)
    if p.suffix.lower() == ".ply":
        write_ply(p, world.background)
        return
    write_npz(
        p,
        world.background,
        actor_path_enu_m=world.track.waypoints_enu_m,
        actor_speed_m_s=world.track.max_speed_m_s,
        actor_cloud=world.actor_body,
        duration_s=world.track.duration_s,
        seed=None if world.scene.seed < 0 else world.scene.seed,
    )
