"""Z-buffered point-splat renderer of the map P_b and the actor P_a(T) (paper section III).

What goes in: a map cloud (ENU metres) prepared once by ``prepare_background``, the actor
cloud already placed in the world (``RgbCloud.transformed(pose)``), a ``PinholeCamera`` and
a ``CameraPose``. What comes out: a ``RenderedView`` with the colour image, a per-pixel
label (``LABEL_EMPTY``, ``LABEL_BACKGROUND``, ``LABEL_ACTOR``) and the optical depth.

How it renders
--------------
- Each point becomes a screen-aligned square splat at its optical depth z, of half-size
  ``fx * r / z`` pixels (capped at ``max_splat_fraction`` of the image width), where ``r``
  is half the local point spacing times ``splat_scale``; the spacing is estimated per point
  from its k-th nearest neighbour (``knn_k``). So a sparse near surface closes at any resolution and
  far points cannot leak through it. The splat covers every pixel whose centre is in the
  square and always the pixel that contains the projected point.
- Near points hide far ones (z-buffer on the optical depth, float32; the first drawn wins
  a tie). Points with z < ``near_m`` are culled, and so are points whose splat misses the
  image entirely.
- Level of detail: the map is stored at ``n_lod_levels`` voxel sizes
  ``base_voxel_m * 2**l`` in blocks of ``block_m``. Per view, blocks outside the frustum or
  beyond ``max_range_m`` are skipped and each visible block is drawn at the coarsest level
  whose voxel is at most ``lod_factor`` pixels wide at the block's nearest point, or a
  little coarser where the block's surface is seen at a grazing angle (see
  ``lod_points_per_px``). Work per view therefore scales with the number of pixels and
  visible blocks, not with the map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from . import _render_kernels as _k
from .camera import CameraPose, PinholeCamera
from .cloud import RgbCloud
from .errors import InputError

LABEL_EMPTY = 0
LABEL_BACKGROUND = 1
LABEL_ACTOR = 2

Backend = Literal["numba", "numpy"]
MAX_RENDER_SIDE_PX = 1024  # a scoring render larger than this is a configuration mistake
MAX_RENDER_PIXELS = 640 * 480


@dataclass(frozen=True, slots=True)
class RenderParams:
    """Renderer settings (TOML table ``[planner.render]``).

    Attributes
    ----------
    width_px, height_px, hfov_deg : the planner's scoring camera (``camera()``). 64x48 keeps
        the ranking of views of a 320x240 render (see README) at a fraction of the cost.
    near_m : points nearer than this optical depth are culled.
    max_range_m : map blocks farther than this from the eye are not drawn.
    base_voxel_m : voxel of LOD level 0 (the finest map the planner keeps).
    n_lod_levels : number of levels; level l has voxel ``base_voxel_m * 2**l``.
    lod_factor : a block is drawn at the coarsest level whose voxel spans at most this many
        pixels at the block's nearest point (distance rule) ...
    lod_points_per_px : ... or up to ``lod_max_extra_levels`` coarser while that level keeps
        at least this many points per pixel of the block's projected area (density rule,
        for surfaces seen at grazing angles; 0 disables it).
    lod_max_extra_levels : see ``lod_points_per_px``.
    block_m : edge of the cubic blocks used for culling and LOD selection.
    splat_scale : splat edge in units of the local point spacing (>= 2 closes randomly
        sampled surfaces; see README).
    max_splat_fraction : cap on the splat half-size, as a fraction of the image width (so
        the same at every resolution; it only keeps a point just in front of the lens
        from covering the whole image).
    knn_k : neighbour rank used to estimate the local spacing (at most 8).
    max_point_spacing_m : map spacing estimates are capped at this (also the search cell).
    actor_voxel_m : the actor cloud is voxel-downsampled to this before scoring (0: keep).
    actor_max_spacing_m : cap (and search cell) for the actor's spacing estimate.
    max_map_points : most points of LOD level 0. A denser map is voxel-downsampled coarser
        than ``base_voxel_m`` (every level's voxel grows by the same factor) until level 0
        fits, so ``prepare_background``'s cost (linear in level 0's size, mostly the splat
        radii) stays bounded whatever map arrives.
    """

    width_px: int = 64
    height_px: int = 48
    hfov_deg: float = 120.0
    near_m: float = 0.1
    max_range_m: float = 150.0
    base_voxel_m: float = 0.05
    n_lod_levels: int = 7
    lod_factor: float = 2.0
    lod_points_per_px: float = 1.0
    lod_max_extra_levels: int = 2
    block_m: float = 4.0
    splat_scale: float = 2.0
    max_splat_fraction: float = 0.125
    knn_k: int = 6
    max_point_spacing_m: float = 0.6
    actor_voxel_m: float = 0.04
    actor_max_spacing_m: float = 0.15
    max_map_points: int = 1_000_000

    def __post_init__(self) -> None:
        positive = {
            "width_px": self.width_px,
            "height_px": self.height_px,
            "near_m": self.near_m,
            "max_range_m": self.max_range_m,
            "base_voxel_m": self.base_voxel_m,
            "n_lod_levels": self.n_lod_levels,
            "lod_factor": self.lod_factor,
            "block_m": self.block_m,
            "splat_scale": self.splat_scale,
            "max_splat_fraction": self.max_splat_fraction,
            "knn_k": self.knn_k,
            "max_point_spacing_m": self.max_point_spacing_m,
            "actor_max_spacing_m": self.actor_max_spacing_m,
            "max_map_points": self.max_map_points,
        }
        for name, value in positive.items():
            if not (value > 0 and math.isfinite(value)):
                raise InputError(
                    f"render parameter {name} = {value}; expected a positive finite value"
                )
        if self.knn_k > _k.KNN_K_MAX:
            raise InputError(f"render parameter knn_k = {self.knn_k}; expected 1..{_k.KNN_K_MAX}")
        if not (self.lod_points_per_px >= 0 and self.lod_max_extra_levels >= 0):
            raise InputError("lod_points_per_px and lod_max_extra_levels must be >= 0")
        if not (self.actor_voxel_m >= 0 and math.isfinite(self.actor_voxel_m)):
            raise InputError(
                f"render parameter actor_voxel_m = {self.actor_voxel_m}; expected >= 0"
            )
        if not (
            self.width_px <= MAX_RENDER_SIDE_PX
            and self.height_px <= MAX_RENDER_SIDE_PX
            and self.width_px * self.height_px <= MAX_RENDER_PIXELS
        ):
            raise InputError(
                f"render size width_px x height_px = {self.width_px} x {self.height_px}; allowed: each "
                f"side <= {MAX_RENDER_SIDE_PX} px and at most {MAX_RENDER_PIXELS} pixels (the planner "
                "renders every candidate view each replan; 64 x 48 ranks views like 320 x 240)"
            )
        if not (0 < self.hfov_deg < 180):
            raise InputError(f"render parameter hfov_deg = {self.hfov_deg}; expected in (0, 180)")

    def camera(self) -> PinholeCamera:
        """The scoring camera (intrinsics) these parameters describe."""
        return PinholeCamera(self.width_px, self.height_px, math.radians(self.hfov_deg))

    def max_half_px(self, camera: PinholeCamera) -> float:
        """The splat half-size cap in pixels for ``camera``."""
        return self.max_splat_fraction * camera.width_px

    def lod_array(self, camera: PinholeCamera) -> np.ndarray:
        """(4,) float64 LOD settings as the kernels take them."""
        return np.array(
            [
                self.lod_factor,
                self.lod_points_per_px,
                float(self.lod_max_extra_levels),
                float(camera.width_px * camera.height_px),
            ]
        )


@dataclass(frozen=True, slots=True)
class PreparedBackground:
    """A map cloud made ready for fast rendering (built by ``prepare_background``).

    Attributes
    ----------
    xyz : (P, 3) float32 ENU metres, the points of every LOD level, grouped by level then
        by block.
    rgb : (P, 3) uint8 colours.
    radius_m : (P,) float32 splat radius of each point (metres).
    offsets : (L, B + 1) int64; level l of block b is ``xyz[offsets[l, b]:offsets[l, b + 1]]``.
    box_min, box_max : (B, 3) float64 bounds of each block's points (all levels).
    box_pad_m : (B,) float64 largest splat radius in each block (grows the culling sphere).
    level_voxel_m : (L,) float64 voxel edge of each level.
    params : the ``RenderParams`` used.
    n_input_points : size of the cloud it was built from.
    chunk_offsets : (L, B + 1) int64; the culling chunks of level l of block b are
        ``chunk_offsets[l, b]:chunk_offsets[l, b + 1]`` (runs of at most
        ``_render_kernels.CHUNK`` points, so a block seen in part is drawn in part).
    chunk_start : (K + 1,) int64; chunk j holds ``xyz[chunk_start[j]:chunk_start[j + 1]]``.
    chunk_sphere : (K, 4) float64 centre and radius of a sphere holding every splat of
        chunk j.
    """

    xyz: np.ndarray
    rgb: np.ndarray
    radius_m: np.ndarray
    offsets: np.ndarray
    box_min: np.ndarray
    box_max: np.ndarray
    box_pad_m: np.ndarray
    level_voxel_m: np.ndarray
    params: RenderParams
    n_input_points: int
    chunk_offsets: np.ndarray
    chunk_start: np.ndarray
    chunk_sphere: np.ndarray

    @property
    def n_blocks(self) -> int:
        return int(self.box_min.shape[0])

    def level_size(self, level: int) -> int:
        """Number of points stored at LOD ``level``."""
        return int(self.offsets[level, -1] - self.offsets[level, 0])


@dataclass(frozen=True, slots=True)
class RenderedView:
    """One rendered image.

    Attributes
    ----------
    rgb : (H, W, 3) uint8 colour (0 where empty).
    label : (H, W) uint8, LABEL_EMPTY / LABEL_BACKGROUND / LABEL_ACTOR.
    depth_m : (H, W) float32 optical depth (camera z) of the visible point, inf where empty.
    """

    rgb: np.ndarray
    label: np.ndarray
    depth_m: np.ndarray

    @property
    def actor_mask(self) -> np.ndarray:
        return self.label == LABEL_ACTOR

    @property
    def valid_mask(self) -> np.ndarray:
        return self.label != LABEL_EMPTY


_KNN_PILOT_MIN_POINTS = 20_000  # splat_radii pilots its first pass on larger clouds
_KNN_PILOT_SLABS = 8  # ... on this many slabs across the cloud's x order
_KNN_PILOT_SLAB_CELLS = 6.0  # ... each this many cells wide in x


def _first_pass_settles_few(pts: np.ndarray, cell: float, knn_k: int, max_m: float) -> bool:
    """Whether a first ``knn_pass`` with ``cell`` would settle under 80 % of the points of
    ``pts`` (P, 3) float32, sorted by voxel (x first, as ``voxel_downsample`` leaves them):
    the pass is tried on a few slabs of consecutive points about ``_KNN_PILOT_SLAB_CELLS``
    cells wide in x, on every 8th point at least two cells inside a slab's x-range. Only a
    guess of the cost, never of a result: every pass is exact whatever cell it uses."""
    n = len(pts)
    extent = float(pts[-1, 0] - pts[0, 0])
    if not extent > 0:
        return False
    width = max(64, int(n * _KNN_PILOT_SLAB_CELLS * cell / extent))
    if _KNN_PILOT_SLABS * width > n // 4:
        return False  # a small or narrow cloud: the pilot would cost a pass
    settled = tried = 0
    for j in range(_KNN_PILOT_SLABS):
        a = (2 * j + 1) * n // (2 * _KNN_PILOT_SLABS) - width // 2
        slab = np.ascontiguousarray(pts[a : a + width])
        x = slab[:, 0]
        todo = (x >= x[0] + 2.0 * cell) & (x <= x[-1] - 2.0 * cell)
        todo[np.arange(len(slab)) % 8 != 0] = False
        m = int(np.count_nonzero(todo))
        if m == 0:
            continue
        out = np.full(len(slab), np.nan, np.float32)
        settled += max(
            _k.knn_pass(slab, todo, float(cell), int(knn_k), float(max_m), out, False), 0
        )
        tried += m
    return tried > 0 and settled < 0.8 * tried


def splat_radii(
    xyz: np.ndarray,
    *,
    splat_scale: float,
    knn_k: int,
    max_spacing_m: float,
    min_spacing_m: float = 0.0,
) -> np.ndarray:
    """Splat radius (P,) float32 metres of each point of ``xyz`` (P, 3) float32:
    ``0.5 * splat_scale * spacing``, the spacing estimated from the distance r_k to the
    k-th nearest other point (``r_k / sqrt(k / pi)``) and ``max_spacing_m`` where r_k
    exceeds ``max_spacing_m`` (or the cloud has at most k points).

    The search is exact (``_render_kernels.knn_pass``): one pass with cells of
    4 * ``min_spacing_m`` (the voxel of a downsampled cloud; twice that where a pilot on a
    few slabs finds the cloud sparser) settles the points whose k neighbours lie within
    their 27 cells, and searches wider cubes of the same grid for the few others."""
    if not 1 <= knn_k <= _k.KNN_K_MAX:
        raise InputError(f"knn_k = {knn_k}; expected 1..{_k.KNN_K_MAX}")
    pts = np.ascontiguousarray(xyz, dtype=np.float32)
    spacing = np.full(len(pts), max_spacing_m, np.float32)
    small = 4.0 * min_spacing_m
    cell = small if 0 < small < max_spacing_m else max_spacing_m
    if len(pts) > knn_k:
        todo = np.ones(len(pts), bool)
        out = np.full(len(pts), np.nan, np.float32)
        if len(pts) >= _KNN_PILOT_MIN_POINTS and cell < max_spacing_m:
            if _first_pass_settles_few(pts, cell, knn_k, max_spacing_m):
                cell *= 2.0  # a sparse cloud: its first pass would settle few points
        while True:
            last = cell >= max_spacing_m
            if last:  # every point settles: its 27 cells reach beyond max_spacing_m
                cell = max_spacing_m * (1.0 + 1e-6)
            n_done = _k.knn_pass(
                pts, todo, float(cell), int(knn_k), float(max_spacing_m), out, True
            )
            if n_done < 0:
                raise InputError(
                    "cloud too extended for the spacing search (over 2^20 cells per axis)"
                )
            if last or not todo.any():
                break
            cell *= 2.0
        done = out >= 0
        spacing[done] = np.minimum(out[done], max_spacing_m)
    return (0.5 * splat_scale * spacing).astype(np.float32)


def voxel_downsample(cloud: RgbCloud, voxel_m: float) -> RgbCloud:
    """``RgbCloud.voxel_downsample``: centroid and mean colour (rounded half to even) per
    occupied voxel of the grid ``floor(xyz / float32(voxel_m))``, voxels in key order (x,
    then y, then z), sums in float64 (``_render_kernels.voxel_means``: a radix sort
    instead of ``np.unique``, the same result as its ``np.unique`` / ``np.bincount``
    formulation bit for bit)."""
    if not (voxel_m > 0 and np.isfinite(voxel_m)):
        raise InputError(f"voxel size must be positive and finite, got {voxel_m}")
    xyz = np.ascontiguousarray(cloud.xyz, dtype=np.float32)
    rgb = np.ascontiguousarray(cloud.rgb, dtype=np.uint8)
    out_xyz, out_rgb, ok = _k.voxel_means(xyz, rgb, np.float32(voxel_m))
    if not ok:
        raise InputError(f"cloud too extended for voxel {voxel_m} m (over 2^21 voxels per axis)")
    return RgbCloud(out_xyz, out_rgb)


def prepare_background(cloud: RgbCloud, params: RenderParams) -> PreparedBackground:
    """Build the LOD pyramid, splat radii and block index of a map cloud (once per map).

    Parameters
    ----------
    cloud : the map P_b, ENU metres.
    params : renderer settings.

    The planner's obstacle clearance is not built here: ``planner.rhp.prepare_map`` builds
    the map's ``planner.clearance.ClearanceField`` next to this.
    """
    if not isinstance(cloud, RgbCloud):
        raise InputError(f"background must be an RgbCloud, got {type(cloud).__name__}")
    base = params.base_voxel_m
    cur = voxel_downsample(cloud, base)
    while len(cur) > params.max_map_points:
        # a sampled surface keeps ~1/voxel^2 points: grow the voxel by the square root of the
        # excess (and a little more), from the level-0 cloud (a few steps at most)
        base *= max(1.05, 1.02 * math.sqrt(len(cur) / params.max_map_points))
        cur = voxel_downsample(cur, base)
    levels: list[RgbCloud] = [cur]
    voxels: list[float] = [base]
    for lv in range(1, params.n_lod_levels):
        voxel = base * 2.0**lv
        cur = voxel_downsample(cur, voxel)
        levels.append(cur)
        voxels.append(voxel)
    radii = [
        splat_radii(
            c.xyz,
            splat_scale=params.splat_scale,
            knn_k=params.knn_k,
            max_spacing_m=max(params.max_point_spacing_m, 2.0 * v),
            min_spacing_m=v,
        )
        for c, v in zip(levels, voxels)
    ]
    level_start = np.cumsum([0] + [len(c) for c in levels]).astype(np.int64)
    # by level, then block (blocks numbered in key order), keeping the voxel order inside
    xyz, rgb, rad, offsets, ok = _k.organize_blocks(
        np.concatenate([c.xyz for c in levels]),
        np.concatenate([c.rgb for c in levels]),
        np.concatenate(radii),
        level_start,
        np.float32(params.block_m),
    )
    if not ok:
        raise InputError(f"map too extended for block_m {params.block_m} m (over 2^21 blocks)")
    box_min, box_max, pad = _k.block_bounds(xyz, rad, offsets)
    chunk_offsets, chunk_start, chunk_sphere = _k.chunk_spheres(xyz, rad, offsets)
    lvox = np.array(voxels, dtype=np.float64)
    for a in (xyz, rgb, rad, offsets, box_min, box_max, pad, lvox):
        a.flags.writeable = False
    for a in (chunk_offsets, chunk_start, chunk_sphere):
        a.flags.writeable = False
    return PreparedBackground(
        xyz,
        rgb,
        rad,
        offsets,
        box_min,
        box_max,
        pad,
        lvox,
        params,
        len(cloud),
        chunk_offsets,
        chunk_start,
        chunk_sphere,
    )


def prepare_actor(
    cloud: RgbCloud, params: RenderParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The actor's points as the renderer draws them: (xyz (P, 3) float32, rgb (P, 3)
    uint8, radius_m (P,) float32), downsampled to ``actor_voxel_m`` when that is > 0.
    Radii do not depend on the frame, so a body-frame result can be transformed later."""
    c = voxel_downsample(cloud, params.actor_voxel_m) if params.actor_voxel_m > 0 else cloud
    rad = splat_radii(
        c.xyz,
        splat_scale=params.splat_scale,
        knn_k=params.knn_k,
        max_spacing_m=params.actor_max_spacing_m,
        min_spacing_m=params.actor_voxel_m,
    )
    return np.ascontiguousarray(c.xyz), np.ascontiguousarray(c.rgb), rad


def _frustum_tans(camera: PinholeCamera) -> tuple[float, float]:
    return camera.cx / camera.fx, camera.cy / camera.fy


def render_view(
    camera: PinholeCamera,
    cam_pose: CameraPose,
    background: PreparedBackground,
    actor_world: RgbCloud | None,
    *,
    backend: Backend = "numba",
    draw_background: bool = True,
) -> RenderedView:
    """Render background ∪ actor from one camera pose.

    Parameters
    ----------
    camera : intrinsics (image size, field of view).
    cam_pose : camera -> ENU world.
    background : the prepared map.
    actor_world : the actor cloud already in the ENU world (P_a(T)), or None.
    backend : "numba" (compiled, default) or "numpy" (reference; slow, for tests).
    draw_background : False renders the actor alone (the map's points are skipped; the
        map still supplies the ``RenderParams``): its actor pixels are the ones the actor
        would cover unoccluded (``detectability.ViewScores.unoccluded_px``).

    Returns
    -------
    RenderedView with rgb (H, W, 3), label (H, W) and depth_m (H, W).
    """
    p = background.params
    if actor_world is not None:
        act_xyz, act_rgb, act_rad = prepare_actor(actor_world, p)
    else:
        act_xyz = np.zeros((0, 3), np.float32)
        act_rgb = np.zeros((0, 3), np.uint8)
        act_rad = np.zeros(0, np.float32)
    return render_prepared(
        camera,
        cam_pose,
        background,
        act_xyz,
        act_rgb,
        act_rad,
        backend=backend,
        draw_background=draw_background,
    )


def render_prepared(
    camera: PinholeCamera,
    cam_pose: CameraPose,
    background: PreparedBackground,
    actor_xyz: np.ndarray,
    actor_rgb: np.ndarray,
    actor_radius_m: np.ndarray,
    *,
    backend: Backend = "numba",
    draw_background: bool = True,
) -> RenderedView:
    """``render_view`` of actor points already prepared (``prepare_actor``) and placed in
    the ENU world: ``actor_xyz`` (P, 3) float32, ``actor_rgb`` (P, 3) uint8,
    ``actor_radius_m`` (P,) float32 (P may be 0)."""
    if backend == "numba":
        return _render_numba(
            camera, cam_pose, background, actor_xyz, actor_rgb, actor_radius_m, draw_background
        )
    if backend == "numpy":
        return _render_numpy(
            camera, cam_pose, background, actor_xyz, actor_rgb, actor_radius_m, draw_background
        )
    raise InputError(f"unknown render backend {backend!r}; expected 'numba' or 'numpy'")


def _render_numba(
    camera: PinholeCamera,
    cam_pose: CameraPose,
    bg: PreparedBackground,
    act_xyz: np.ndarray,
    act_rgb: np.ndarray,
    act_rad: np.ndarray,
    draw_background: bool = True,
) -> RenderedView:
    p = bg.params
    H, W = camera.height_px, camera.width_px
    depth = np.empty((H, W), np.float32)
    img = np.empty((H, W, 3), np.uint8)
    label = np.empty((H, W), np.uint8)
    n_keys = (H + _k.KEY_PAD) * (W + _k.KEY_PAD)
    R = np.ascontiguousarray(cam_pose.R_world_cam)
    eye = np.ascontiguousarray(cam_pose.eye_enu_m)
    tan_h, tan_v = _frustum_tans(camera)
    codes = np.empty(_k.max_drawn(bg.offsets, len(act_xyz)), np.int64)
    _k.render_one(
        bg.xyz,
        bg.rgb,
        bg.radius_m,
        bg.offsets,
        bg.box_min,
        bg.box_max,
        _k.block_geometry(bg.box_min, bg.box_max, bg.box_pad_m),
        bg.chunk_offsets,
        bg.chunk_start,
        bg.chunk_sphere,
        bg.level_voxel_m,
        np.ascontiguousarray(act_xyz, np.float32),
        np.ascontiguousarray(act_rgb, np.uint8),
        np.ascontiguousarray(act_rad, np.float32),
        0,
        len(act_xyz),
        R,
        eye,
        camera.fx,
        camera.fy,
        camera.cx,
        camera.cy,
        tan_h,
        tan_v,
        p.near_m,
        p.max_range_m,
        p.lod_array(camera),
        p.max_half_px(camera),
        draw_background,
        np.empty(n_keys, np.uint64),
        codes,
        np.empty(n_keys, np.uint8),
        np.empty((2, len(bg.chunk_sphere) + 1), np.int64),
        depth,
        img,
        label,
    )
    return RenderedView(img, label, depth)


# --------------------------------------------------------------------------------------
# numpy reference (same arithmetic, vectorised; used by tests to check the kernels)
# --------------------------------------------------------------------------------------


def select_blocks_numpy(
    camera: PinholeCamera, cam_pose: CameraPose, bg: PreparedBackground
) -> np.ndarray:
    """LOD level (B,) int of every block for this view, -1 where culled (numpy twin of
    the kernel ``visible_ranges``)."""
    p = bg.params
    R = cam_pose.R_world_cam
    eye = cam_pose.eye_enu_m
    tan_h, tan_v = _frustum_tans(camera)
    c = 0.5 * (bg.box_min + bg.box_max)
    e = bg.box_max - bg.box_min
    half_diag = 0.5 * np.sqrt(e[:, 0] * e[:, 0] + e[:, 1] * e[:, 1] + e[:, 2] * e[:, 2])
    rad = half_diag + bg.box_pad_m
    d = c - eye
    z = R[0, 2] * d[:, 0] + R[1, 2] * d[:, 1] + R[2, 2] * d[:, 2]
    x = R[0, 0] * d[:, 0] + R[1, 0] * d[:, 1] + R[2, 0] * d[:, 2]
    y = R[0, 1] * d[:, 0] + R[1, 1] * d[:, 1] + R[2, 1] * d[:, 2]
    nh = 1.0 / math.sqrt(1.0 + tan_h * tan_h)
    nv = 1.0 / math.sqrt(1.0 + tan_v * tan_v)
    culled = (z < p.near_m - rad) | ((x - z * tan_h) * nh > rad) | ((-x - z * tan_h) * nh > rad)
    culled |= ((y - z * tan_v) * nv > rad) | ((-y - z * tan_v) * nv > rad)
    q = np.maximum(np.maximum(bg.box_min - eye, 0.0), eye - bg.box_max)
    dmin = np.sqrt(q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2])
    culled |= dmin > p.max_range_m
    allowed = p.lod_factor * dmin / camera.fx
    level = np.zeros(len(c), np.int64)
    n_levels = len(bg.level_voxel_m)
    for lv in range(1, n_levels):
        level = np.where((level == lv - 1) & (bg.level_voxel_m[lv] <= allowed), lv, level)
    if p.lod_points_per_px > 0:
        zs = np.where(z > half_diag, z, 1.0)
        area = (
            (
                e[:, 1] * e[:, 2] * np.abs(d[:, 0])
                + e[:, 0] * e[:, 2] * np.abs(d[:, 1])
                + e[:, 0] * e[:, 1] * np.abs(d[:, 2])
            )
            * camera.fx
            * camera.fx
            / (zs * zs * zs)
        )
        area = np.minimum(area, float(camera.width_px * camera.height_px))
        top = np.minimum(n_levels - 1, level + p.lod_max_extra_levels)
        counts = np.diff(bg.offsets, axis=1)  # (L, B)
        blocks = np.arange(len(c))
        go = z > half_diag
        for _ in range(n_levels):
            nxt = np.minimum(level + 1, n_levels - 1)
            step = go & (level < top) & (counts[nxt, blocks] >= p.lod_points_per_px * area)
            go = step
            level = np.where(step, level + 1, level)
    return np.where(culled, -1, level)


def _splat_numpy(
    xyz: np.ndarray,
    rgb: np.ndarray,
    radius_m: np.ndarray,
    labels: np.ndarray,
    camera: PinholeCamera,
    cam_pose: CameraPose,
    near_m: float,
    max_half_px: float,
) -> RenderedView:
    """Z-buffer points in drawing order (the first drawn wins a depth tie)."""
    H, W = camera.height_px, camera.width_px
    depth = np.full((H, W), np.inf, np.float32)
    img = np.zeros((H, W, 3), np.uint8)
    label = np.zeros((H, W), np.uint8)
    R = cam_pose.R_world_cam
    d = xyz.astype(np.float64) - cam_pose.eye_enu_m
    z = R[0, 2] * d[:, 0] + R[1, 2] * d[:, 1] + R[2, 2] * d[:, 2]
    keep = z >= near_m
    idx = np.nonzero(keep)[0]
    d, z = d[keep], z[keep]
    x = R[0, 0] * d[:, 0] + R[1, 0] * d[:, 1] + R[2, 0] * d[:, 2]
    y = R[0, 1] * d[:, 0] + R[1, 1] * d[:, 1] + R[2, 1] * d[:, 2]
    iz = 1.0 / z
    u = camera.fx * x * iz + camera.cx
    v = camera.fy * y * iz + camera.cy
    half = np.minimum(camera.fx * radius_m[idx].astype(np.float64) * iz, max_half_px)
    inside = ~((u + half < 0.0) | (v + half < 0.0) | (u - half >= W) | (v - half >= H))
    idx, z, u, v, half = idx[inside], z[inside], u[inside], v[inside], half[inside]
    fu, fv = np.floor(u), np.floor(v)
    c0 = np.maximum(np.minimum(fu, np.ceil(u - half - 0.5)), 0).astype(np.int64)
    c1 = np.minimum(np.maximum(fu, np.floor(u + half - 0.5)), W - 1).astype(np.int64)
    r0 = np.maximum(np.minimum(fv, np.ceil(v - half - 0.5)), 0).astype(np.int64)
    r1 = np.minimum(np.maximum(fv, np.floor(v + half - 0.5)), H - 1).astype(np.int64)
    ok = (c0 <= c1) & (r0 <= r1)
    idx, z, c0, c1, r0, r1 = idx[ok], z[ok], c0[ok], c1[ok], r0[ok], r1[ok]
    if len(idx) == 0:
        return RenderedView(img, label, depth)
    nc = c1 - c0 + 1
    nr = r1 - r0 + 1
    cnt = nc * nr
    rep = np.repeat(np.arange(len(idx)), cnt)
    k = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    rows = r0[rep] + k // nc[rep]
    cols = c0[rep] + k % nc[rep]
    pix = rows * W + cols
    zf = z[rep].astype(np.float32)
    order = np.lexsort((rep, zf, pix))  # by pixel, then depth, then drawing order
    pix_s = pix[order]
    first = np.ones(len(order), bool)
    first[1:] = pix_s[1:] != pix_s[:-1]
    win = order[first]
    src = idx[rep[win]]
    pw = pix[win]
    depth.reshape(-1)[pw] = zf[win]
    img.reshape(-1, 3)[pw] = rgb[src]
    label.reshape(-1)[pw] = labels[src]
    return RenderedView(img, label, depth)


def _render_numpy(
    camera: PinholeCamera,
    cam_pose: CameraPose,
    bg: PreparedBackground,
    act_xyz: np.ndarray,
    act_rgb: np.ndarray,
    act_rad: np.ndarray,
    draw_background: bool = True,
) -> RenderedView:
    levels = select_blocks_numpy(camera, cam_pose, bg)
    ranges = [
        np.arange(bg.offsets[lv, b], bg.offsets[lv, b + 1])
        for b, lv in enumerate(levels)
        if lv >= 0
    ]
    sel = np.concatenate(ranges) if ranges and draw_background else np.zeros(0, np.int64)
    xyz = np.concatenate([bg.xyz[sel], act_xyz])
    rgb = np.concatenate([bg.rgb[sel], act_rgb])
    rad = np.concatenate([bg.radius_m[sel], act_rad])
    labels = np.concatenate(
        [
            np.full(len(sel), LABEL_BACKGROUND, np.uint8),
            np.full(len(act_xyz), LABEL_ACTOR, np.uint8),
        ]
    )
    return _splat_numpy(
        xyz, rgb, rad, labels, camera, cam_pose, bg.params.near_m, bg.params.max_half_px(camera)
    )
