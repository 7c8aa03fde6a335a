"""``darhp evaluate metric``: does the detectability score rank views as trackers do?

Thousands of short clips, each a scene, an actor pose on its walk and a camera viewpoint
around it (view-sphere azimuths, elevations 10-60 degrees, distances 3-8 m) with the drone's
motion over the clip (hover jitter always; plus nothing, an orbit round the actor at
1-2 m/s, or the onset of a planner-like swing, 2.5-4 m/s^2 up to 3-4 m/s; the body-fixed
camera tilts with the acceleration). The footage comes from ``sim.eval.footage.FootageCamera`` (the independent ray
caster), never from the planner's renderer. Every tracker of ``sim.eval.trackers`` runs on each
clip from the first frame's true box; success = mean IOU (and the fraction of frames with
IOU >= 0.4). On the clip's first pose, every candidate score variant (``variants()``) is
computed on the planner's own render (``planner.detectability.score_viewpoints_detail``,
the view the planner would score at that viewpoint).

Clips come in *groups*: the 8 azimuths of one view sphere (one actor pose, one elevation
and distance, one motion kind). The planner's decision is a ranking among the candidates
of one sphere, so the headline is the **within-group** rank correlation (Spearman and
Kendall per group, averaged over groups), next to the pooled one over all clips; both with
bootstrap confidence intervals (groups, resp. clips, resampled with replacement).

Extension points (used by the ``Detector`` and the parallel run): ``run_clip(spec,
variant_params, tracker_names) -> ClipResult`` is a pure function of picklable arguments
(each process builds and caches the scene it needs); ``evaluate_clips(specs, ...,
map_fn=map)`` takes any ``map``-like executor; trackers are whatever
``sim.eval.trackers.make_tracker`` knows by name.

Outputs (``--out DIR``): ``clips.jsonl`` (every clip's spec and result, written as it
finishes; ``--analyse`` recomputes the tables from it), ``results.json`` (setup,
correlations for mean IOU and for the fraction of frames with IOU >= 0.4), ``results.md``
(tables), ``scatter_<variant>.png``.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

MOTIONS: tuple[str, ...] = ("hover", "orbit", "swing")
# the actor's centre above its feet, where the planner's cameras look (ViewSphereParams)
TARGET_HEIGHT_M = 0.9
GRAVITY_M_S2 = 9.81


# ----------------------------------------------------------------------------- variants


def variants() -> dict[str, dict[str, Any]]:
    """The candidate scores: name -> ``DetectabilityParams`` overrides of the defaults.

    The paper's metric and Collins et al.'s, background windows of 2-5 actor boxes (what a
    tracker's search window sees), the paper's weighting with d_c scaled to the actor's box
    (with and without the window), and the same scores on a finer crop render around the
    actor (``crop_factor`` 4: the crop spans 4 actor heights, 48 x 48 pixels)."""
    v: dict[str, dict[str, Any]] = {
        "paper": {"metric": "paper"},
        "collins": {"metric": "collins"},
        "window2": {"metric": "window", "window_factor": 2.0},
        "window3": {"metric": "window", "window_factor": 3.0},
        "window5": {"metric": "window", "window_factor": 5.0},
        "window3_weighted": {
            "metric": "window_weighted",
            "window_factor": 3.0,
            "d_c_actor_factor": 1.0,
        },
        "actor_scaled_w4": {"metric": "actor_scaled", "d_c_actor_factor": 1.0, "w_max": 4.0},
        "actor_scaled_w16": {"metric": "actor_scaled", "d_c_actor_factor": 1.5, "w_max": 16.0},
    }
    for name in ("paper", "collins", "window2", "window3", "window3_weighted"):
        v[f"crop4_{name}"] = {**v[name], "crop_factor": 4.0, "crop_px": 48}
    # the score times (visible actor pixels / min_actor_px) ** gamma
    for name in ("paper", "collins", "crop4_paper", "crop4_collins"):
        for gamma in (1, 2):
            v[f"{name}_px{gamma}"] = {**v[name], "size_exponent": float(gamma)}
    # every variant says what it renders and how it weighs size, whatever the defaults are
    return {k: {"crop_factor": 0.0, "size_exponent": 0.0, **o} for k, o in v.items()}


def variant_params(names: Sequence[str] | None = None, base: Any = None) -> dict[str, Any]:
    """Name -> ``DetectabilityParams`` (the defaults of ``base`` with each variant's
    overrides)."""
    from ...planner.detectability import DetectabilityParams

    base = base or DetectabilityParams()
    table = variants()
    names = list(table) if names is None else list(names)
    unknown = [n for n in names if n not in table]
    if unknown:
        raise ValueError(f"unknown score variant(s) {unknown}; choose from {list(table)}")
    return {n: dataclasses.replace(base, **table[n]) for n in names}


# ----------------------------------------------------------------------------- clips


@dataclass(frozen=True, slots=True)
class ClipSpec:
    """One clip: everything ``run_clip`` needs (picklable, deterministic).

    Attributes
    ----------
    clip_id : index in the run.
    group : the view sphere (actor pose + elevation + distance + motion) it belongs to.
    scene_seed, scene_kind, points : the world (``sim.world.make_world``).
    t0_s : actor track time of the first frame.
    azimuth_rad : world-fixed bearing of the camera from the actor's centre (ENU, CCW
        from east) at the first frame.
    elevation_rad, distance_m : on the sphere around the actor's centre.
    motion : "hover" (jitter only), "orbit" (round the actor at ``speed_m_s``) or
        "swing" (from hover, round the actor at ``accel_m_s2`` up to ``speed_m_s``: the
        onset of a planner swing to the next azimuth).
    direction : +1 / -1, the orbit or swing direction (counter-clockwise / clockwise).
    speed_m_s, accel_m_s2 : tangential speed and acceleration of the orbit / swing, within
        what the planner's smoothing allows (``v_max_m_s`` 6, ``a_max_m_s2`` 4).
    n_frames, fps : the clip (frames at t0 + k / fps).
    width_px, height_px, hfov_deg : the footage camera.
    camera_attitude : "body" (tilts with the acceleration) or "level" (a gimbal).
    jitter_m : hover jitter amplitude per axis.
    seed : jitter and sensor noise.
    """

    clip_id: int
    group: int
    scene_seed: int
    scene_kind: str
    points: int
    t0_s: float
    azimuth_rad: float
    elevation_rad: float
    distance_m: float
    motion: str
    direction: float
    speed_m_s: float
    accel_m_s2: float
    n_frames: int
    fps: float
    width_px: int = 320
    height_px: int = 240
    hfov_deg: float = 120.0
    camera_attitude: str = "body"
    jitter_m: float = 0.08
    seed: int = 0


@dataclass(slots=True)
class ClipResult:
    """What one clip gave: the scores of every variant on the planner's render of the
    first pose, each tracker's success on the footage, and visibility.

    Attributes
    ----------
    clip_id, group : from the spec.
    scores : variant -> score (0 where the planner counts the actor as hidden).
    planner_actor_px, planner_visible_fraction : the planner render's visible actor
        pixels and visible share (default camera, no crop).
    footage_actor_px : true actor pixels in the first footage frame.
    footage_scores : ``FOOTAGE_PREFIX`` + variant -> the same score computed on the first
        footage frame with its true actor mask (an oracle: what the score would say if the
        planner's render were the camera's image; uncropped variants only).
    visible_frames : frames with a true box.
    trackers : tracker -> {"mean_iou", "frac_iou_ge_0_4"}.
    wall_s : seconds this clip took.
    """

    clip_id: int
    group: int
    scores: dict[str, float] = field(default_factory=dict)
    planner_actor_px: int = 0
    planner_visible_fraction: float = float("nan")
    footage_actor_px: int = 0
    footage_scores: dict[str, float] = field(default_factory=dict)
    visible_frames: int = 0
    trackers: dict[str, dict[str, float]] = field(default_factory=dict)
    wall_s: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def clip_times(spec: ClipSpec) -> np.ndarray:
    """(n_frames,) actor track times of the frames."""
    return spec.t0_s + np.arange(spec.n_frames) / spec.fps


def clip_azimuths(spec: ClipSpec, dt_s: np.ndarray) -> np.ndarray:
    """Bearing (n,) of the camera at clip-relative times ``dt_s``."""
    dt = np.asarray(dt_s, dtype=np.float64)
    if spec.motion == "hover":
        return np.full(len(dt), spec.azimuth_rad)
    v, a = spec.speed_m_s, spec.accel_m_s2
    if spec.motion == "orbit":
        arc = v * dt
    elif spec.motion == "swing":
        t = np.maximum(dt, 0.0)
        t_v = v / a
        arc = np.where(t < t_v, 0.5 * a * t * t, 0.5 * v * t_v + v * (t - t_v))
    else:
        raise ValueError(f"unknown motion {spec.motion!r}; expected one of {MOTIONS}")
    r_h = spec.distance_m * math.cos(spec.elevation_rad)
    return spec.azimuth_rad + spec.direction * arc / r_h


def clip_camera_poses(
    spec: ClipSpec, track: Any, target_height_m: float | None = None
) -> list[Any]:
    """The footage camera's poses over the clip.

    The drone keeps its place on the sphere around the walking actor's centre (moving with
    it), plus the motion's bearing change and a hover jitter (a sum of three smooth sines
    per axis, 0.2-0.6 Hz, amplitude ``jitter_m``). It yaws at the actor's centre; the camera
    is pitched down by the elevation (aimed at the actor at hover). With the body
    attitude the camera tilts with the drone, whose thrust balances gravity and its
    acceleration (finite differences of the eye path), as a quadrotor must."""
    from ...planner.camera import CameraPose
    from .mission import camera_pose_from_body

    target_height_m = TARGET_HEIGHT_M if target_height_m is None else target_height_m
    dt_pad = 1.0 / spec.fps
    n = spec.n_frames
    # two padding samples each side for the second difference
    dts = (np.arange(-2, n + 2)) * dt_pad
    ts = spec.t0_s + dts
    centres = np.array([track.pose_at(float(t)).p_enu_m for t in ts]) + np.array(
        [0.0, 0.0, target_height_m]
    )
    az = clip_azimuths(spec, dts)
    ce, se = math.cos(spec.elevation_rad), math.sin(spec.elevation_rad)
    offs = spec.distance_m * np.column_stack(
        [ce * np.cos(az), ce * np.sin(az), np.full(len(az), se)]
    )
    rng = np.random.default_rng([spec.seed, spec.clip_id, 17])
    freq = rng.uniform(0.2, 0.6, (3, 3))
    phase = rng.uniform(0, 2 * np.pi, (3, 3))
    jit = np.stack(
        [
            np.sum(np.sin(2 * np.pi * freq[a][None, :] * dts[:, None] + phase[a][None, :]), axis=1)
            for a in range(3)
        ],
        axis=1,
    ) * (spec.jitter_m / math.sqrt(1.5))
    eyes = centres + offs + jit
    acc = np.zeros_like(eyes)
    acc[1:-1] = (eyes[2:] - 2 * eyes[1:-1] + eyes[:-2]) / dt_pad**2
    poses = []
    for k in range(2, n + 2):
        eye, c = eyes[k], centres[k]
        if spec.camera_attitude == "level":
            poses.append(CameraPose.look_at(eye, c))
            continue
        thrust = acc[k] + np.array([0.0, 0.0, GRAVITY_M_S2])
        z_b = thrust / np.linalg.norm(thrust)
        d = c - eye
        yaw = math.atan2(d[1], d[0])
        x_h = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        y_b = np.cross(z_b, x_h)
        y_b /= np.linalg.norm(y_b)
        x_b = np.cross(y_b, z_b)
        R_enu_body = np.column_stack([x_b, y_b, z_b])
        pitch = math.atan2(d[2], math.hypot(d[0], d[1]))  # the mount: at the centre at hover
        poses.append(camera_pose_from_body(eye, R_enu_body, pitch))
    return poses


@functools.lru_cache(maxsize=2)
def _scene_assets(seed: int, kind: str, points: int, duration_s: float) -> tuple[Any, Any, Any]:
    """(world, prepared background, prepared actor) of a scene, cached per process."""
    from ...planner.detectability import prepare_actor_cloud
    from ...planner.render import RenderParams, prepare_background
    from ..world.world import make_world

    world = make_world(seed=seed, points=points, duration_s=duration_s, kind=kind)
    bg = prepare_background(world.background, RenderParams())
    actor = prepare_actor_cloud(world.actor_body, bg)
    return world, bg, actor


FOOTAGE_PREFIX = "footage:"


def footage_scores(frame: Any, variant_params: Mapping[str, Any]) -> dict[str, float]:
    """Each uncropped variant's score on a footage frame with its true actor mask (0 when
    the frame has no actor or no background pixel), keyed ``FOOTAGE_PREFIX + name``."""
    from ...planner.detectability import size_weighted, variance_ratio

    out: dict[str, float] = {}
    mask = np.asarray(frame.actor_mask, dtype=bool)
    for name, params in variant_params.items():
        if params.crop_factor != 0:
            continue  # a crop is a render setting: the footage is already at full resolution
        try:
            r = float(variance_ratio(frame.rgb, mask, params=params))
        except ValueError:
            r = 0.0
        px = np.array([mask.sum()])
        out[FOOTAGE_PREFIX + name] = float(
            size_weighted(np.array([r]), px, params.min_actor_px, params.size_exponent)[0]
        )
    return out


def score_of(result: ClipResult, name: str) -> float:
    """A clip's score by name: a planner-render variant or a ``FOOTAGE_PREFIX`` oracle."""
    if name.startswith(FOOTAGE_PREFIX):
        return result.footage_scores[name]
    return result.scores[name]


def scene_duration_s() -> float:
    """The walk's duration in every clip scene (the default mission length)."""
    return 60.0


def planner_scores(
    spec: ClipSpec, variant_params: Mapping[str, Any]
) -> tuple[dict[str, float], int, float]:
    """(variant -> score, visible actor pixels, visible fraction) of the planner's render of
    a clip's first pose: from the nominal viewpoint, looking at the actor's centre (the pixel
    counts from the first uncropped variant; 0 and NaN without one)."""
    from ...planner.detectability import score_viewpoints_detail
    from ...planner.render import RenderParams

    world, bg, actor = _scene_assets(
        spec.scene_seed, spec.scene_kind, spec.points, scene_duration_s()
    )
    pose0 = world.track.pose_at(spec.t0_s)
    th = TARGET_HEIGHT_M
    ce, se = math.cos(spec.elevation_rad), math.sin(spec.elevation_rad)
    eye0 = (
        pose0.p_enu_m
        + np.array([0.0, 0.0, th])
        + spec.distance_m
        * np.array([ce * math.cos(spec.azimuth_rad), ce * math.sin(spec.azimuth_rad), se])
    )
    cam = RenderParams().camera()
    scores: dict[str, float] = {}
    px, vis = 0, float("nan")
    for name, params in variant_params.items():
        d = score_viewpoints_detail(
            cam, bg, actor, [pose0], [eye0[None]], params, target_height_m=th
        )[0]
        scores[name] = float(d.scores[0])
        if params.crop_factor == 0 and px == 0:
            px, vis = int(d.actor_px[0]), float(d.visible_fraction[0])
    return scores, px, vis


def rescore_clip(
    item: tuple[ClipSpec, ClipResult], variant_params: Mapping[str, Any]
) -> ClipResult:
    """A recorded clip with the planner-render scores of ``variant_params`` recomputed (added
    or replaced); its footage results and trackers are kept (they do not depend on the score)."""
    spec, result = item
    scores = planner_scores(spec, variant_params)[0]
    return dataclasses.replace(result, scores={**result.scores, **scores})


def run_clip(
    spec: ClipSpec,
    variant_params: Mapping[str, Any],
    tracker_names: Sequence[str],
    detector: Any = None,
) -> ClipResult:
    """Render, track and score one clip (pure: the result depends only on the arguments).
    ``detector``: the ``sim.eval.detector.ActorDetector`` "Detector" uses (default: the
    cached model)."""
    from .footage import FootageCamera
    from .trackers import make_tracker, run_tracker

    t_wall = time.perf_counter()
    world = _scene_assets(spec.scene_seed, spec.scene_kind, spec.points, scene_duration_s())[0]
    res = ClipResult(spec.clip_id, spec.group)
    res.scores, res.planner_actor_px, res.planner_visible_fraction = planner_scores(
        spec, variant_params
    )
    th = TARGET_HEIGHT_M
    # footage
    fcam = FootageCamera(spec.width_px, spec.height_px, spec.hfov_deg, seed=spec.seed)
    frames = [
        fcam.render(world, p, float(t))
        for p, t in zip(clip_camera_poses(spec, world.track, th), clip_times(spec))
    ]
    res.footage_actor_px = int(frames[0].actor_mask.sum())
    res.footage_scores = footage_scores(frames[0], variant_params)
    res.visible_frames = sum(f.actor_box is not None for f in frames)
    for name in tracker_names:
        tr = run_tracker(make_tracker(name, detector=detector), frames)
        res.trackers[name] = {"mean_iou": tr.mean_iou, "frac_iou_ge_0_4": tr.frac_iou_ge(0.4)}
    res.wall_s = time.perf_counter() - t_wall
    return res


def make_clip_specs(
    seeds: Sequence[int],
    n_clips: int,
    *,
    scene_kind: str = "mixed",
    points: int = 200_000,
    n_azimuth: int = 8,
    n_frames: int = 12,
    fps: float = 10.0,
    elevation_deg: tuple[float, float] = (10.0, 60.0),
    distance_m: tuple[float, float] = (3.0, 8.0),
    camera_attitude: str = "body",
    seed: int = 0,
) -> list[ClipSpec]:
    """At least ``n_clips`` clips in groups of up to ``n_azimuth`` (one view sphere each),
    spread evenly over ``seeds``, in round-robin order over the scenes.

    Per group: an actor time on the walk, an elevation and a distance (uniform in the
    ranges), a motion kind (cycling hover / orbit / swing) with its speed and acceleration,
    and a direction; azimuths are
    the sphere's ``n_azimuth`` bearings from a random offset. Viewpoints inside a scene
    primitive (or below 0.5 m), at the first or last frame, are left out of the group.
    When that leaves fewer than ``n_clips``, more groups follow, one scene after the other,
    after all the others (so the first clips, and their ids, do not depend on it).
    """
    from ..world.scene import Kind, generate_scene
    from ..world.world import make_track

    if not seeds:
        raise ValueError("no scene seeds")
    rng = np.random.default_rng([seed, 4242])
    per_group = n_azimuth
    n_groups = max(1, math.ceil(n_clips / per_group))
    specs: list[ClipSpec] = []
    dur = scene_duration_s()
    clip_s = (n_frames - 1) / fps
    g = 0
    scenes: dict[int, tuple[list[Any], Any]] = {}

    def scene_of(s: int) -> tuple[list[Any], Any]:
        if s not in scenes:
            scene = generate_scene(s, kind=scene_kind)
            solids = [p for p in scene.primitives if p.kind != Kind.PLANE]
            scenes[s] = (solids, make_track(scene, dur, s))
        return scenes[s]

    def one_group(s: int) -> list[ClipSpec]:
        """A group's draws and its clear members (maybe too few to keep)."""
        solids, track = scene_of(s)
        t0 = float(rng.uniform(3.0, dur - 3.0 - clip_s))
        el = math.radians(float(rng.uniform(*elevation_deg)))
        dist = float(rng.uniform(*distance_m))
        motion = MOTIONS[g % len(MOTIONS)]
        direction = float(rng.choice([-1.0, 1.0]))
        off = float(rng.uniform(0, 2 * np.pi / n_azimuth))
        # an orbit at 1-2 m/s; a swing's onset at 2.5-4 m/s^2 up to 3-4 m/s
        speed = float(rng.uniform(1.0, 2.0)) if motion == "orbit" else float(rng.uniform(3.0, 4.0))
        accel = float(rng.uniform(2.5, 4.0))
        step = 2 * np.pi / n_azimuth
        members: list[ClipSpec] = []
        for k in range(n_azimuth):
            spec = ClipSpec(
                len(specs) + len(members),
                g,
                int(s),
                scene_kind,
                int(points),
                t0,
                off + k * step,
                el,
                dist,
                motion,
                direction,
                speed,
                accel,
                int(n_frames),
                float(fps),
                camera_attitude=camera_attitude,
                seed=int(seed),
            )
            if _viewpoint_clear(spec, track, solids):
                members.append(spec)
        return members

    enough = max(3, n_azimuth // 2)
    for si, s in enumerate(seeds):
        groups_here = n_groups // len(seeds) + (1 if si < n_groups % len(seeds) else 0)
        made = 0
        tries = 0
        while made < groups_here and tries < 50 * groups_here:
            tries += 1
            members = one_group(s)
            if len(members) < enough:
                continue
            specs += members
            made += 1
            g += 1
    main_groups = g
    # top up (the left-out viewpoints), scene after scene, after every group above
    tries = 0
    while len(specs) < n_clips and tries < 50 * len(seeds):
        s = seeds[tries % len(seeds)]
        tries += 1
        members = one_group(s)
        if len(members) >= enough:
            specs += members
            g += 1
    # round-robin over the scenes (the first groups of every scene, then the second ...), so
    # that a run stopped early still covers every scene; ids follow that order
    rank: dict[Any, tuple[int, int, int]] = {}
    for sp in specs:
        rank.setdefault(
            sp.group,
            (
                int(sp.group >= main_groups),
                sum(1 for k in rank.values() if k[2] == sp.scene_seed),
                sp.scene_seed,
            ),
        )
    specs.sort(key=lambda sp: (rank[sp.group], sp.clip_id))
    return [dataclasses.replace(sp, clip_id=i) for i, sp in enumerate(specs)]


def _viewpoint_clear(spec: ClipSpec, track: Any, solids: Sequence[Any]) -> bool:
    for dt in (0.0, (spec.n_frames - 1) / spec.fps):
        c = track.pose_at(spec.t0_s + dt).p_enu_m + np.array([0.0, 0.0, TARGET_HEIGHT_M])
        az = float(clip_azimuths(spec, np.array([dt]))[0])
        ce, se = math.cos(spec.elevation_rad), math.sin(spec.elevation_rad)
        eye = c + spec.distance_m * np.array([ce * math.cos(az), ce * math.sin(az), se])
        if eye[2] < 0.5:
            return False
        for p in solids:
            if bool(p.inside(eye[None], margin_m=0.3)[0]):
                return False
    return True


# ----------------------------------------------------------------------------- statistics


def average_ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n with ties given their average rank."""
    from scipy.stats import rankdata

    return np.asarray(rankdata(x), dtype=np.float64)


def rank_correlations(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(Spearman rho, Kendall tau-b) of two samples; NaN when either is constant or
    n < 3."""
    from scipy.stats import kendalltau, spearmanr

    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    if len(x) < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan"), float("nan")
    rho = float(spearmanr(x, y).statistic)
    tau = float(kendalltau(x, y).statistic)
    return rho, tau


def within_group_correlations(
    groups: np.ndarray, x: np.ndarray, y: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per group (sorted unique ``groups``): (rho (G,), tau (G,)), NaN where undefined."""
    ug = np.unique(groups)
    rho = np.full(len(ug), np.nan)
    tau = np.full(len(ug), np.nan)
    for i, gid in enumerate(ug):
        m = groups == gid
        rho[i], tau[i] = rank_correlations(x[m], y[m])
    return rho, tau


def _ci(samples: np.ndarray, level: float = 0.95) -> list[float]:
    s = samples[np.isfinite(samples)]
    if s.size == 0:
        return [float("nan"), float("nan")]
    a = (1 - level) / 2
    return [float(np.quantile(s, a)), float(np.quantile(s, 1 - a))]


def correlation_table(
    results: Sequence[ClipResult],
    variant_names: Sequence[str],
    tracker_names: Sequence[str],
    *,
    success: str = "mean_iou",
    n_boot: int = 1000,
    seed: int = 0,
) -> dict[str, Any]:
    """Spearman and Kendall between each variant's score and each tracker's success:
    pooled over the clips and within groups (mean over groups where defined), each with
    a 95 % bootstrap interval; plus the mean over trackers."""
    rng = np.random.default_rng([seed, 99])
    groups = np.array([r.group for r in results])
    ug = np.unique(groups)
    succ = {t: np.array([r.trackers[t][success] for r in results]) for t in tracker_names}
    out: dict[str, Any] = {}
    boot_groups = rng.integers(0, len(ug), size=(n_boot, len(ug)))
    n_pool_boot = max(n_boot // 5, 50)
    boot_clips = rng.integers(0, len(results), size=(n_pool_boot, len(results)))
    for v in variant_names:
        x = np.array([score_of(r, v) for r in results])
        per: dict[str, Any] = {}
        within_rho = []
        for t in tracker_names:
            y = succ[t]
            rho_p, tau_p = rank_correlations(x, y)
            rho_g, tau_g = within_group_correlations(groups, x, y)
            within_rho.append(rho_g)
            bs_w = np.array(
                [
                    np.nanmean(rho_g[b]) if np.isfinite(rho_g[b]).any() else np.nan
                    for b in boot_groups
                ]
            )
            bs_p = np.array([rank_correlations(x[b], y[b])[0] for b in boot_clips])
            per[t] = {
                "pooled_spearman": rho_p,
                "pooled_spearman_ci": _ci(bs_p),
                "pooled_kendall": tau_p,
                "within_spearman": float(np.nanmean(rho_g))
                if np.isfinite(rho_g).any()
                else float("nan"),
                "within_spearman_ci": _ci(bs_w),
                "within_kendall": float(np.nanmean(tau_g))
                if np.isfinite(tau_g).any()
                else float("nan"),
                "groups_defined": int(np.isfinite(rho_g).sum()),
            }
        W = np.stack(within_rho)  # (T, G)
        per_group_mean = np.nanmean(np.where(np.isfinite(W), W, np.nan), axis=0) if W.size else W
        tracker_means = np.array([per[t]["within_spearman"] for t in tracker_names])
        bs_avg = np.array(
            [
                np.nanmean([np.nanmean(W[i, b]) for i in range(len(tracker_names))])
                for b in boot_groups
            ]
        )
        out[v] = {
            "trackers": per,
            "mean_within_spearman": float(np.nanmean(tracker_means)),
            "mean_within_spearman_ci": _ci(bs_avg),
            "mean_within_kendall": float(
                np.nanmean([per[t]["within_kendall"] for t in tracker_names])
            ),
            "mean_pooled_spearman": float(
                np.nanmean([per[t]["pooled_spearman"] for t in tracker_names])
            ),
            "mean_pooled_kendall": float(
                np.nanmean([per[t]["pooled_kendall"] for t in tracker_names])
            ),
            "groups": int(len(ug)),
            "_per_group_mean": per_group_mean,
        }
    return out


@functools.lru_cache(maxsize=64)
def _track_of(seed: int, kind: str) -> Any:
    from ..world.scene import generate_scene
    from ..world.world import make_track

    return make_track(generate_scene(seed, kind=kind), scene_duration_s(), seed)


def bearing_from_behind(spec: ClipSpec) -> float:
    """The clip's first-frame camera bearing relative to the view from right behind the
    walking actor (what a plain chase films), radians in [-pi, pi): 0 behind, +-pi/2 beside,
    -pi in front."""
    from ...planner.geometry import wrap_angle

    yaw = float(_track_of(spec.scene_seed, spec.scene_kind).yaws_at(np.array([spec.t0_s]))[0])
    return float(wrap_angle(spec.azimuth_rad - (yaw + math.pi)))


def view_choice_table(
    results: Sequence[ClipResult],
    bearings_rad: Mapping[int, float],
    variant_names: Sequence[str],
    tracker_names: Sequence[str],
    *,
    chase_within_rad: float = math.radians(30.0),
) -> dict[str, Any]:
    """What choosing the view of a sphere is worth to each tracker.

    Over the spheres that have a clip within ``chase_within_rad`` of the view from behind
    the actor (``bearings_rad``: clip id -> ``bearing_from_behind``): the mean success of
    that chase view (the nearest to behind), of the sphere's best view (an oracle: the
    ceiling of any score), of its mean and worst view, and of the view each variant ranks
    first (ties: the first clip). ``gain`` entries are differences from the chase view.
    """
    groups: dict[int, list[ClipResult]] = {}
    for r in results:
        groups.setdefault(r.group, []).append(r)
    spheres = []
    for members in groups.values():
        members = sorted(members, key=lambda r: r.clip_id)
        off = np.array([abs(bearings_rad[r.clip_id]) for r in members])
        if len(members) < 2 or off.min() > chase_within_rad:
            continue
        spheres.append((members, int(np.argmin(off))))
    out: dict[str, Any] = {
        "spheres": len(spheres),
        "chase_within_deg": math.degrees(chase_within_rad),
    }
    views: dict[str, Any] = {}
    for t in tracker_names:
        rows = np.array(
            [
                [
                    (y := np.array([r.trackers[t]["mean_iou"] for r in m]))[c],
                    y.max(),
                    y.mean(),
                    y.min(),
                ]
                for m, c in spheres
            ]
        ).reshape(-1, 4)
        mean = rows.mean(axis=0) if len(rows) else np.full(4, np.nan)
        views[t] = {
            "chase": float(mean[0]),
            "best": float(mean[1]),
            "mean": float(mean[2]),
            "worst": float(mean[3]),
            "best_gain": float(mean[1] - mean[0]),
            "chase_at_least_mean": float(np.mean(rows[:, 0] >= rows[:, 2]))
            if len(rows)
            else np.nan,
        }
    out["views"] = views
    picked: dict[str, Any] = {}
    for v in variant_names:
        per = {}
        for t in tracker_names:
            got = [
                m[int(np.argmax([score_of(r, v) for r in m]))].trackers[t]["mean_iou"]
                for m, _ in spheres
            ]
            val = float(np.mean(got)) if got else float("nan")
            per[t] = {"picked": val, "gain": val - views[t]["chase"]}
        picked[v] = per
    out["picked"] = picked
    return out


def usable(results: Iterable[ClipResult], min_visible_fraction: float = 0.5) -> list[ClipResult]:
    """Clips that test the colour score: the actor in the first footage frame and at
    least ``min_visible_fraction`` of it unoccluded in the planner's render (hidden views
    are the occlusion rule's business, not the colour score's)."""
    return [
        r
        for r in results
        if r.footage_actor_px > 0
        and r.visible_frames > 0
        and np.isfinite(r.planner_visible_fraction)
        and r.planner_visible_fraction >= min_visible_fraction
    ]


# ----------------------------------------------------------------------------- run


def evaluate_clips(
    specs: Sequence[ClipSpec],
    variant_params: Mapping[str, Any],
    tracker_names: Sequence[str],
    *,
    map_fn: Callable[..., Iterable[ClipResult]] = map,
    progress: Callable[[ClipResult], None] | None = None,
    detector: Any = None,
) -> list[ClipResult]:
    """``run_clip`` over ``specs`` through ``map_fn`` (the builtin ``map``, or any
    executor's ``map`` for a parallel run: the results are the same), in spec order."""
    fn = functools.partial(
        run_clip,
        variant_params=dict(variant_params),
        tracker_names=list(tracker_names),
        detector=detector,
    )
    out = []
    for r in map_fn(fn, specs):
        out.append(r)
        if progress is not None:
            progress(r)
    out.sort(key=lambda r: r.clip_id)
    return out


def read_clips(path: Path) -> tuple[list[ClipSpec], list[ClipResult]]:
    """(specs, results) from a run's ``clips.jsonl`` (one clip per line, in finishing
    order; sorted by clip id here)."""
    specs, results = [], []
    with open(path) as fh:
        for line in fh:
            if not line.strip():
                continue
            d = json.loads(line)
            specs.append(ClipSpec(**d.pop("spec")))
            results.append(ClipResult(**d))
    order = np.argsort([s.clip_id for s in specs], kind="stable")
    return [specs[i] for i in order], [results[i] for i in order]


def _resumed_clips(path: Path, by_id: Mapping[int, ClipSpec]) -> list[ClipResult]:
    """The results recorded in ``path`` (none if it does not exist), after checking that
    each was made from the spec ``by_id`` has under its id. A clip recorded twice counts
    once; a last line cut short (a run killed while writing) is dropped. The file is
    rewritten with the kept clips, so that the run appends to whole lines."""
    if not path.exists():
        return []
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    kept: dict[int, tuple[str, ClipResult]] = {}
    for i, line in enumerate(lines):
        try:
            d = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                break  # cut short: that clip runs again
            raise MetricError(f"{path}: line {i + 1} is not JSON") from None
        s = ClipSpec(**d.pop("spec"))
        if by_id.get(s.clip_id) != s:
            raise MetricError(
                f"{path}: clip {s.clip_id} was recorded with other options than this run's "
                "(seeds, clips, scene kind, points, frames, fps, camera or seed); resume it "
                "with the options it was started with, or choose another --out"
            )
        kept[s.clip_id] = (line, ClipResult(**d))
    path.write_text("".join(line + "\n" for line, _ in kept.values()))
    return [r for _, r in kept.values()]


def _in_every_clip(
    results: Sequence[ClipResult], trackers: Sequence[str], vparams: Mapping[str, Any]
) -> tuple[list[str], dict[str, Any]]:
    """The trackers and score variants every one of ``results`` has (recorded clips may
    come from runs with other lists)."""
    return (
        [t for t in trackers if all(t in r.trackers for r in results)],
        {k: v for k, v in vparams.items() if all(k in r.scores for r in results)},
    )


def _progress_bar(total: int) -> Any:
    from tqdm import tqdm

    return tqdm(
        total=total,
        desc="clips",
        unit="clip",
        dynamic_ncols=True,
        file=sys.stderr,
        mininterval=1.0 if sys.stderr.isatty() else 30.0,
    )


def markdown(
    table: Mapping[str, Any], tracker_names: Sequence[str], setup: Mapping[str, Any]
) -> str:
    lines = [
        "# Detectability score vs tracker success",
        "",
        f"{setup['clips_used']} clips used of {setup['clips']} ({setup['groups']} view spheres), scenes "
        f"{setup['seeds'][0]}..{setup['seeds'][-1]} ({setup['scene_kind']}), success = mean IOU.",
        "",
        "Within-sphere Spearman (mean over spheres; 95 % bootstrap interval of the tracker average):",
        "",
        "| variant | " + " | ".join(tracker_names) + " | mean | 95 % CI | pooled ρ | pooled τ |",
        "|---|" + "---|" * (len(tracker_names) + 4),
    ]
    for v, row in sorted(
        table.items(), key=lambda kv: -np.nan_to_num(kv[1]["mean_within_spearman"], nan=-9)
    ):
        cells = [f"{row['trackers'][t]['within_spearman']:.3f}" for t in tracker_names]
        ci = row["mean_within_spearman_ci"]
        lines.append(
            f"| {v} | " + " | ".join(cells) + f" | **{row['mean_within_spearman']:.3f}** | "
            f"[{ci[0]:.3f}, {ci[1]:.3f}] | {row['mean_pooled_spearman']:.3f} | "
            f"{row['mean_pooled_kendall']:.3f} |"
        )
    lines += [
        "",
        "Within-sphere Kendall τ (mean over spheres):",
        "",
        "| variant | " + " | ".join(tracker_names) + " | mean |",
        "|---|" + "---|" * (len(tracker_names) + 1),
    ]
    for v, row in table.items():
        cells = [f"{row['trackers'][t]['within_kendall']:.3f}" for t in tracker_names]
        lines.append(f"| {v} | " + " | ".join(cells) + f" | {row['mean_within_kendall']:.3f} |")
    return "\n".join(lines) + "\n"


def view_choice_markdown(choice: Mapping[str, Any], tracker_names: Sequence[str]) -> str:
    """The ``view_choice_table`` as Markdown: the chase, best, mean and worst view of each
    sphere per tracker, then each variant's pick as a gain over the chase."""
    lines = [
        "# What the choice of view is worth",
        "",
        f"{choice['spheres']} view spheres with a clip within {choice['chase_within_deg']:.0f}° "
        "of the view from behind the actor (the chase). Mean IOU of the chase view, of each "
        "sphere's best view (an oracle: no score can pick better), its mean and worst view:",
        "",
        "| view | " + " | ".join(tracker_names) + " |",
        "|---|" + "---|" * len(tracker_names),
    ]
    v = choice["views"]
    for key, label in (
        ("chase", "chase (behind)"),
        ("best", "best (oracle)"),
        ("mean", "mean"),
        ("worst", "worst"),
        ("best_gain", "oracle gain over chase"),
        ("chase_at_least_mean", "share of spheres: chase >= mean"),
    ):
        lines.append(f"| {label} | " + " | ".join(f"{v[t][key]:.3f}" for t in tracker_names) + " |")
    lines += [
        "",
        "Each variant's first-ranked view, gain in mean IOU over the chase view:",
        "",
        "| variant | " + " | ".join(tracker_names) + " |",
        "|---|" + "---|" * len(tracker_names),
    ]
    for name, per in choice["picked"].items():
        lines.append(
            f"| {name} | " + " | ".join(f"{per[t]['gain']:+.3f}" for t in tracker_names) + " |"
        )
    return "\n".join(lines) + "\n"


def scatter_plots(
    out: Path,
    results: Sequence[ClipResult],
    variant_names: Sequence[str],
    tracker_names: Sequence[str],
) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    for v in variant_names:
        x = np.array([score_of(r, v) for r in results])
        fig, axes = plt.subplots(
            1, len(tracker_names), figsize=(3.0 * len(tracker_names), 3.0), squeeze=False
        )
        for ax, t in zip(axes[0], tracker_names):
            y = np.array([r.trackers[t]["mean_iou"] for r in results])
            ax.scatter(x, y, s=4, alpha=0.4)
            ax.set_xscale("symlog", linthresh=1.0)
            ax.set_title(t, fontsize=9)
            ax.set_xlabel(f"{v} score", fontsize=8)
            ax.set_ylim(-0.02, 1.02)
        axes[0][0].set_ylabel("mean IOU")
        fig.tight_layout()
        f = out / f"scatter_{v}.png"
        fig.savefig(f, dpi=80)
        plt.close(fig)
        files.append(f)
    return files


class MetricError(ValueError):
    """The clips give nothing to correlate (fewer than 2 usable view spheres)."""


@dataclass(frozen=True, slots=True)
class MetricSpec:
    """What ``measure_metric`` runs (``darhp evaluate metric`` builds it from its options).

    Attributes
    ----------
    out : report folder (created).
    seeds : scene seeds (``make_clip_specs``); ``split`` names where they came from
        ("heldout", "train" or "explicit").
    clips, scene_kind, points, frames, fps, camera_attitude : the clips (``make_clip_specs``).
    seed : seed of the clip sampling, the noise and the bootstrap.
    trackers : tracker names (``sim.eval.trackers.ALL_TRACKER_NAMES``).
    variants : score variant names (``variants()``), or None for all.
    bootstrap : bootstrap resamples of the mean-IOU table (a fifth, at least 50, for the
        fraction-of-frames one).
    analyse : a run's ``clips.jsonl`` to recompute the tables from instead of running clips.
    rescore : with ``analyse``: recompute the planner-render scores of ``variants`` for the
        recorded clips (``rescore_clip``), keeping their footage and tracker results.
    resume : continue a stopped run in ``out``: the clips already in its ``clips.jsonl``
        are kept (each must be the clip these options make under its id, else
        ``MetricError``) and only the missing ones run, appended to the file.
    detector_model : the Detector's model file, or None for the cached default model.
    workers, scheduler : where the clips go (``sim.eval.parallel.TaskRunner``).
    """

    out: Path
    seeds: tuple[int, ...]
    split: str = "heldout"
    clips: int = 2000
    scene_kind: str = "mixed"
    points: int = 200_000
    frames: int = 12
    fps: float = 10.0
    camera_attitude: str = "body"
    seed: int = 0
    trackers: tuple[str, ...] = ()
    variants: tuple[str, ...] | None = None
    bootstrap: int = 1000
    analyse: Path | None = None
    rescore: bool = False
    resume: bool = False
    detector_model: Path | None = None
    workers: int | None = None
    scheduler: str | None = None


def measure_metric(spec: MetricSpec) -> dict[str, Any]:
    """Run the clips (or read them back, ``spec.analyse``), correlate every score variant with
    every tracker's success, and write ``clips.jsonl``, ``results.json``, ``results.md`` and
    the scatter plots into ``spec.out``. The clips go to every core or to a Dask cluster.

    Returns
    -------
    ``{"setup": {...}, "mean_iou": table, "frac_iou_ge_0_4": table}``, as in ``results.json``.

    Raises
    ------
    MetricError
        Fewer than 2 usable view spheres.
    ValueError
        An unknown score variant.
    sim.eval.parallel.ParallelError, sim.eval.detector.DetectorError
        The workers failed, or the Detector's model could not be loaded.
    """
    from . import detector as det
    from .parallel import TaskRunner
    from .trackers import DETECTOR_NAME

    trackers = list(spec.trackers)
    vparams = variant_params(None if spec.variants is None else list(spec.variants))
    model = None
    if DETECTOR_NAME in trackers and spec.analyse is None:
        # loaded (or trained) once here, then sent with the tasks: no worker trains it
        model = (
            det.ActorDetector.load(spec.detector_model)
            if spec.detector_model is not None
            else det.default_model()
        )
    seeds = list(spec.seeds)
    out = spec.out
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if spec.analyse is not None:
        specs, results = read_clips(spec.analyse)
        seeds = sorted({s.scene_seed for s in specs})
        if spec.rescore:
            by_spec = {s.clip_id: s for s in specs}
            fn = functools.partial(rescore_clip, variant_params=dict(vparams))
            with (
                TaskRunner(spec.workers, spec.scheduler) as runner,
                _progress_bar(len(results)) as bar,
            ):
                rescored = []
                # scene by scene: a worker builds each scene's assets once, not once per
                # clip (the recorded order takes turns over the scenes)
                order = sorted(results, key=lambda r: (by_spec[r.clip_id].scene_seed, r.clip_id))
                for r in runner.map(fn, [(by_spec[r.clip_id], r) for r in order], chunksize=8):
                    rescored.append(r)
                    bar.update(1)
            results = sorted(rescored, key=lambda r: r.clip_id)
        trackers, vparams = _in_every_clip(results, trackers, vparams)
    else:
        specs = make_clip_specs(
            seeds,
            spec.clips,
            scene_kind=spec.scene_kind,
            points=spec.points,
            n_frames=spec.frames,
            fps=spec.fps,
            camera_attitude=spec.camera_attitude,
            seed=spec.seed,
        )
        by_id = {s.clip_id: s for s in specs}
        kept = _resumed_clips(out / "clips.jsonl", by_id) if spec.resume else []
        done_ids = {r.clip_id for r in kept}
        todo = [s for s in specs if s.clip_id not in done_ids]
        with (
            TaskRunner(spec.workers, spec.scheduler) as runner,
            _progress_bar(len(todo)) as bar,
            open(out / "clips.jsonl", "a" if spec.resume else "w") as fh,
        ):

            def done(r: ClipResult) -> None:
                fh.write(
                    json.dumps({**r.as_dict(), "spec": dataclasses.asdict(by_id[r.clip_id])}) + "\n"
                )
                fh.flush()
                bar.update(1)

            # one view sphere per message (the specs come group by group): a worker then
            # builds each scene it needs about once per sphere, not once per clip
            results = evaluate_clips(
                todo,
                vparams,
                trackers,
                map_fn=functools.partial(runner.map, chunksize=8),
                progress=done,
                detector=model,
            )
        if kept:
            results = sorted([*kept, *results], key=lambda r: r.clip_id)
            # a resumed run may join clips scored with other variant sets or trackers
            trackers, vparams = _in_every_clip(results, trackers, vparams)
    used = usable(results)
    if len({r.group for r in used}) < 2:
        raise MetricError("fewer than 2 usable view spheres; nothing to correlate")
    oracles = sorted({k for r in used for k in r.footage_scores})
    oracles = [k for k in oracles if all(k in r.footage_scores for r in used)]
    names = [*vparams, *oracles]
    table = correlation_table(used, names, trackers, n_boot=spec.bootstrap, seed=spec.seed)
    table_frac = correlation_table(
        used,
        names,
        trackers,
        success="frac_iou_ge_0_4",
        n_boot=max(spec.bootstrap // 5, 50),
        seed=spec.seed,
    )
    for tb in (table, table_frac):
        for row in tb.values():
            row.pop("_per_group_mean", None)
    setup = {
        "clips": len(results),
        "clips_used": len(used),
        "groups": len({r.group for r in used}),
        "seeds": seeds,
        "split": spec.split,
        "scene_kind": specs[0].scene_kind,
        "points": specs[0].points,
        "frames": specs[0].n_frames,
        "fps": specs[0].fps,
        "camera_attitude": specs[0].camera_attitude,
        "trackers": trackers,
        "variants": {k: v for k, v in variants().items() if k in vparams},
        "seed": spec.seed,
        "wall_s": time.perf_counter() - t0,
        "motions": {m: sum(s.motion == m for s in specs) for m in MOTIONS},
    }
    spec_of = {s.clip_id: s for s in specs}
    choice = view_choice_table(
        used, {r.clip_id: bearing_from_behind(spec_of[r.clip_id]) for r in used}, names, trackers
    )
    result = {
        "setup": setup,
        "mean_iou": table,
        "frac_iou_ge_0_4": table_frac,
        "view_choice": choice,
    }
    from . import report

    report.write_json(out / "results.json", result)
    (out / "results.md").write_text(
        markdown(table, trackers, setup) + "\n" + view_choice_markdown(choice, trackers)
    )
    scatter_plots(out, used, list(vparams), trackers)
    return result
