"""The footage camera: what the drone's camera sees, with the actor's true mask and box.

It is independent of the planner's point renderer (``planner/render.py`` is never imported):

- Scenes made of primitives are **ray cast**: one ray per pixel centre, analytic
  intersections with every primitive (plane, ellipsoid, box, cylinder, cone; nearest hit),
  procedural texture of the hit point filtered by the pixel footprint, Lambert shading
  from the sun plus ambient light, distance haze and a sky gradient. Primitives are culled
  per frame by projecting their bounding spheres to a pixel rectangle; only the rays in
  that rectangle are tested. All in float32 numpy.
- Point-only scenes (loaded from PLY/NPZ) are **splatted**: each point is a disk whose
  radius is its local spacing scaled by focal length / depth, drawn into a z-buffer (a
  compiled numba loop); each point is relief-shaded by the sun with a normal fitted to
  its neighbourhood (PCA per 0.5 m voxel), so it is drawn as a small lit surfel.
- The actor is always ray cast from its primitives at its true pose, and composited by
  depth. The ground-truth mask is the set of pixels whose nearest surface is the actor.

Shadows, reflections and motion blur are not modelled. Sensor noise is Gaussian, seeded
per frame from (seed, t_s), so frames are reproducible.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numba
import numpy as np

from ...planner.camera import CameraPose, PinholeCamera
from ...planner.cloud import RgbCloud
from ..world.actor import posed_parts
from ..world.scene import (
    SUN_DIR_ENU,
    Kind,
    Material,
    Primitive,
    SceneError,
    albedo,
    intersect,
    lambert,
    normal_local,
    rmul,
)

if TYPE_CHECKING:
    from ..world.world import World

SKY_ZENITH = np.array([0.55, 0.67, 0.84], np.float32)
SKY_HORIZON = np.array([0.84, 0.87, 0.91], np.float32)
NEAR_M = 0.05
_UNIT_CORNERS = np.array([[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)])


@dataclass(frozen=True, slots=True)
class Frame:
    """One rendered footage frame.

    Attributes
    ----------
    rgb : (H, W, 3) uint8 image.
    actor_mask : (H, W) bool, pixels whose nearest surface is the actor.
    actor_box : (x, y, w, h) ints, the tight bounding box of ``actor_mask`` in pixels
        (column, row of the top-left pixel, width, height), or None when no pixel is actor.
    depth_m : (H, W) float32 depth along the optical axis, inf where nothing is hit.
    t_s : the time the frame shows.
    """

    rgb: np.ndarray
    actor_mask: np.ndarray
    actor_box: tuple[int, int, int, int] | None
    depth_m: np.ndarray
    t_s: float


def mask_box(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """Tight (x, y, w, h) bounding box of a boolean mask, None if empty."""
    rows = np.nonzero(mask.any(axis=1))[0]
    if rows.size == 0:
        return None
    cols = np.nonzero(mask.any(axis=0))[0]
    return int(cols[0]), int(rows[0]), int(cols[-1] - cols[0] + 1), int(rows[-1] - rows[0] + 1)


def estimate_spacing(xyz: np.ndarray, voxel_m: float = 0.5) -> np.ndarray:
    """(N,) float32 local point spacing (m): voxel edge / sqrt(points in the voxel), i.e.
    the spacing of a surface that crosses the voxel with its points evenly spread."""
    keys = np.floor(np.asarray(xyz, np.float64) / voxel_m).astype(np.int64)
    keys -= keys.min(axis=0)
    flat = (keys[:, 0] << 42) | (keys[:, 1] << 21) | keys[:, 2]
    _, inv, counts = np.unique(flat, return_inverse=True, return_counts=True)
    return (voxel_m / np.sqrt(counts[inv.reshape(-1)])).astype(np.float32)


def estimate_normals(xyz: np.ndarray, voxel_m: float = 0.5) -> np.ndarray:
    """(N, 3) float32 unit surface normals: the least-variance axis of the points sharing
    each point's voxel (PCA); +z where a voxel has fewer than 3 points. Sign arbitrary."""
    p = np.asarray(xyz, np.float64)
    keys = np.floor(p / voxel_m).astype(np.int64)
    keys -= keys.min(axis=0)
    flat = (keys[:, 0] << 42) | (keys[:, 1] << 21) | keys[:, 2]
    _, inv, counts = np.unique(flat, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    m = len(counts)
    mean = np.stack([np.bincount(inv, p[:, k], m) for k in range(3)], 1) / counts[:, None]
    q = p - mean[inv]
    cov = np.empty((m, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            cov[:, a, b] = cov[:, b, a] = np.bincount(inv, q[:, a] * q[:, b], m)
    _, vecs = np.linalg.eigh(cov)
    n = vecs[:, :, 0]
    n[counts < 3] = (0.0, 0.0, 1.0)
    return n[inv].astype(np.float32)


@numba.njit(cache=True)
def _splat(xyz, rgb, spacing, normals, eye, R, intr, sun, zbuf, cbuf, sbuf):  # pragma: no cover
    """Project, relief-shade and z-buffer every point as a disk (compiled loop).

    xyz (N, 3) world points; R (3, 3) camera -> world (columns = camera axes in ENU);
    intr = (fx, fy, cx, cy, near, r_min_px, r_max_px, disk_scale)."""
    H, W = zbuf.shape
    fx, fy, cx, cy, near, r_min, r_max, k = intr
    for i in range(xyz.shape[0]):
        vx = xyz[i, 0] - eye[0]
        vy = xyz[i, 1] - eye[1]
        vz = xyz[i, 2] - eye[2]
        z = vx * R[0, 2] + vy * R[1, 2] + vz * R[2, 2]
        if z <= near:
            continue
        x = vx * R[0, 0] + vy * R[1, 0] + vz * R[2, 0]
        y = vx * R[0, 1] + vy * R[1, 1] + vz * R[2, 1]
        u = fx * x / z + cx
        v = fy * y / z + cy
        r = min(max(k * spacing[i] * fx / z, r_min), r_max)
        if u < -r or u > W + r or v < -r or v > H + r:
            continue
        nx, ny, nz = normals[i, 0], normals[i, 1], normals[i, 2]
        ns = nx * sun[0] + ny * sun[1] + nz * sun[2]
        if nx * vx + ny * vy + nz * vz > 0:  # turn the normal towards the camera
            ns = -ns
        shade = 0.82 + 0.25 * max(ns, 0.0)
        cr = min(rgb[i, 0] * shade, 255.0)
        cg = min(rgb[i, 1] * shade, 255.0)
        cb = min(rgb[i, 2] * shade, 255.0)
        y0 = max(int(np.floor(v - r)), 0)
        y1 = min(int(np.ceil(v + r)), H - 1)
        x0 = max(int(np.floor(u - r)), 0)
        x1 = min(int(np.ceil(u + r)), W - 1)
        r2 = r * r
        for yy in range(y0, y1 + 1):
            dy = yy + 0.5 - v
            for xx in range(x0, x1 + 1):
                dx = xx + 0.5 - u
                if dx * dx + dy * dy <= r2 and z < zbuf[yy, xx]:
                    zbuf[yy, xx] = z
                    sbuf[yy, xx] = spacing[i]
                    cbuf[yy, xx, 0] = cr
                    cbuf[yy, xx, 1] = cg
                    cbuf[yy, xx, 2] = cb


class FootageCamera:
    """A pinhole camera rendering footage of a :class:`sim.world.World`.

    Parameters
    ----------
    width_px, height_px : image size (default 320 x 240).
    hfov_deg : horizontal field of view (paper: 120 degrees).
    noise_std : Gaussian sensor noise, grey levels (0 disables).
    seed : noise seed; frame noise is drawn from ``default_rng([seed, round(t_s * 1e6)])``.
    haze_m : distance at which haze reaches 63 % (1 - 1/e) of the horizon colour.
    animate : show the actor mid-stride (limbs swinging with the walked distance, see
        ``sim.world.actor.posed_parts``); False renders the rigid standing figure.
    """

    def __init__(
        self,
        width_px: int = 320,
        height_px: int = 240,
        hfov_deg: float = 120.0,
        *,
        noise_std: float = 2.0,
        seed: int = 0,
        haze_m: float = 250.0,
        animate: bool = True,
    ) -> None:
        self.animate = bool(animate)
        self.camera = PinholeCamera(int(width_px), int(height_px), float(np.deg2rad(hfov_deg)))
        self.noise_std = float(noise_std)
        self.seed = int(seed)
        self.haze_m = float(haze_m)
        cam = self.camera
        jj, ii = np.meshgrid(np.arange(cam.width_px), np.arange(cam.height_px))
        d = np.stack(
            [(jj + 0.5 - cam.cx) / cam.fx, (ii + 0.5 - cam.cy) / cam.fy, np.ones(jj.shape)], axis=-1
        )
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        self._dirs_cam = d.astype(np.float32)  # (H, W, 3) unit rays in the camera frame
        self._pix_angle = np.float32(1.0 / cam.fx)
        # (cloud, spacing (N,), normals (N, 3)) of the last point scene rendered
        self._spacing_cache: tuple[RgbCloud, np.ndarray, np.ndarray] | None = None

    @property
    def width_px(self) -> int:
        return self.camera.width_px

    @property
    def height_px(self) -> int:
        return self.camera.height_px

    # ---- culling -------------------------------------------------------------------------
    def _rect(self, prim: Primitive, cam_pose: CameraPose) -> tuple[int, int, int, int] | None:
        """(row0, row1, col0, col1) pixel rectangle that may see ``prim``; None if none."""
        H, W = self.camera.height_px, self.camera.width_px
        c, r = prim.bounding_sphere()
        if not np.isfinite(r):
            return 0, H, 0, W
        cc = cam_pose.world_to_cam(c[None, :])[0]
        if cc[2] + r < NEAR_M:
            return None
        if cc[2] - r <= NEAR_M:
            return 0, H, 0, W
        cam = self.camera
        # tighter: the 8 corners of the primitive's local bounding box, when all are in
        # front of the camera (their projections' hull contains the primitive's image)
        s = prim.size_m
        if prim.kind in (Kind.CYLINDER, Kind.CONE):
            off, half = np.array([0.0, 0.0, 0.5 * s[2]]), np.array([s[0], s[1], 0.5 * s[2]])
        else:
            off, half = np.zeros(3), s
        corners = prim.center_m + (off + _UNIT_CORNERS * half) @ prim.R.T
        pc = (corners - cam_pose.eye_enu_m) @ cam_pose.R_world_cam
        if pc[:, 2].min() > NEAR_M:
            u = cam.fx * pc[:, 0] / pc[:, 2] + cam.cx
            v = cam.fy * pc[:, 1] / pc[:, 2] + cam.cy
        else:  # the bounding sphere's cube, all in front (checked above)
            xs = np.array([cc[0] - r, cc[0] + r])
            ys = np.array([cc[1] - r, cc[1] + r])
            zs = np.array([cc[2] - r, cc[2] + r])
            u = cam.fx * xs[:, None] / zs[None, :] + cam.cx
            v = cam.fy * ys[:, None] / zs[None, :] + cam.cy
        c0 = max(int(np.floor(u.min())), 0)
        c1 = min(int(np.ceil(u.max())) + 1, W)
        r0 = max(int(np.floor(v.min())), 0)
        r1 = min(int(np.ceil(v.max())) + 1, H)
        if c0 >= c1 or r0 >= r1:
            return None
        return r0, r1, c0, c1

    # ---- rendering -----------------------------------------------------------------------
    def render(self, world: World, cam_pose: CameraPose, t_s: float) -> Frame:
        """Render the world at time ``t_s`` from ``cam_pose`` (camera -> ENU).

        Returns
        -------
        Frame with rgb, the actor's true mask and box, and depth.
        """
        if not isinstance(cam_pose, CameraPose):
            raise SceneError(
                f"cam_pose must be a planner.camera.CameraPose, got {type(cam_pose).__name__}"
            )
        if not np.isfinite(t_s):
            raise SceneError(f"frame time {t_s} is not finite")
        H, W = self.camera.height_px, self.camera.width_px
        R = cam_pose.R_world_cam.astype(np.float32)
        eye = cam_pose.eye_enu_m.astype(np.float32)
        dirs = rmul(self._dirs_cam, R.T)  # (H, W, 3) world-frame unit rays
        tbuf = np.full((H, W), np.inf, np.float32)
        ids = np.full((H, W), -1, np.int32)
        scene = world.scene
        pose = world.track.pose_at(float(t_s))
        prims = list(scene.primitives)
        n_static = len(prims)
        parts = scene.actor_parts
        # cull the whole figure at once with a sphere around its waist that holds every
        # part (plus 0.3 m for the limbs' swing)
        waist_b = np.array([0.0, 0.0, 0.9])
        reach = (
            max(
                (
                    float(np.linalg.norm(c - waist_b)) + r
                    for c, r in (p.bounding_sphere() for p in parts)
                ),
                default=0.0,
            )
            + 0.3
        )
        waist = Primitive(
            Kind.ELLIPSOID, Material.SKIN, pose.apply(waist_b[None, :])[0], size_m=np.full(3, reach)
        )
        if parts and self._rect(waist, cam_pose) is not None:
            if self.animate:
                phase, amount = world.track.gait_at(float(t_s))
                parts = posed_parts(parts, phase, amount)
            prims += [p.transformed(pose) for p in parts]
        splat_rgb = None
        splat_t = None
        if scene.points is not None:
            splat_rgb, spacing = self._splat_points(scene.points, cam_pose, tbuf)
            ids[np.isfinite(tbuf)] = -2
            # A disk stands for a patch of surface one spacing wide but is drawn at its
            # centre's depth; a primitive (the actor) wins unless it is more than one
            # spacing behind, so the ground's disks do not swallow the feet.
            splat_t = tbuf.copy()
            tbuf += spacing
        for i, prim in enumerate(prims):
            rect = self._rect(prim, cam_pose)
            if rect is None:
                continue
            r0, r1, c0, c1 = rect
            o_l = (eye - prim.center_m.astype(np.float32)) @ prim.R.astype(np.float32)
            if prim.kind == Kind.PLANE:  # only the local z of the rays matters
                dz = rmul(dirs[r0:r1, c0:c1], prim.R[:, 2])
                with np.errstate(divide="ignore"):
                    t = -o_l[2] / dz
                t = np.where(t > 1e-4, t, np.float32(np.inf)).astype(np.float32)
            else:
                t = intersect(prim, o_l, rmul(dirs[r0:r1, c0:c1], prim.R))
            sub_t = tbuf[r0:r1, c0:c1]
            closer = t < sub_t
            if np.any(closer):
                sub_t[closer] = t[closer]
                ids[r0:r1, c0:c1][closer] = i
        if splat_t is not None:
            still = ids == -2
            tbuf[still] = splat_t[still]
        color = self._shade(prims, ids, tbuf, dirs, eye, splat_rgb)
        if self.noise_std > 0:
            g = np.random.default_rng(
                [self.seed, int(round(float(t_s) * 1e6)) & 0x7FFFFFFFFFFFFFFF]
            )
            color += g.standard_normal((H, W, 3), dtype=np.float32) * np.float32(
                self.noise_std / 255.0
            )
        rgb = np.clip(color * 255.0 + 0.5, 0, 255).astype(np.uint8)
        mask = ids >= n_static
        depth = tbuf * self._dirs_cam[..., 2]
        return Frame(rgb, mask, mask_box(mask), depth.astype(np.float32), float(t_s))

    def _shade(
        self,
        prims: list[Primitive],
        ids: np.ndarray,
        tbuf: np.ndarray,
        dirs: np.ndarray,
        eye: np.ndarray,
        splat_rgb: np.ndarray | None,
    ) -> np.ndarray:
        H, W = ids.shape
        out = np.empty((H, W, 3), np.float32)
        flat_ids = ids.reshape(-1)
        flat_t = tbuf.reshape(-1)
        flat_d = dirs.reshape(-1, 3)
        flat_out = out.reshape(-1, 3)
        # sky for misses
        sky = flat_ids == -1
        if np.any(sky):
            up = np.clip(flat_d[sky, 2], 0.0, 1.0)[:, None]
            flat_out[sky] = SKY_HORIZON * (1 - up) + SKY_ZENITH * up
        if splat_rgb is not None:
            m = flat_ids == -2
            flat_out[m] = splat_rgb.reshape(-1, 3)[m]
        order = np.argsort(flat_ids, kind="stable")
        counts = np.bincount(flat_ids + 2, minlength=len(prims) + 2)
        starts = np.concatenate([[0], np.cumsum(counts)])
        sun = SUN_DIR_ENU.astype(np.float32)
        for i, prim in enumerate(prims):
            a, b = starts[i + 2], starts[i + 3]
            if a == b:
                continue
            idx = order[a:b]
            t = flat_t[idx]
            d = flat_d[idx]
            pw = eye[None, :] + t[:, None] * d
            Rf = prim.R.astype(np.float32)
            pl = rmul(pw - prim.center_m.astype(np.float32), Rf)
            nl = normal_local(prim, pl)
            nw = rmul(nl, Rf.T)
            cos_i = np.abs(np.einsum("ij,ij->i", nw, d))
            fp = t * self._pix_angle / np.maximum(cos_i, 0.25)
            col = albedo(prim.material, pw, nw, fp, prim.tint, pl)
            col *= lambert(nw, sun)[:, None]
            fog = (1.0 - np.exp(-t / np.float32(self.haze_m)))[:, None]
            flat_out[idx] = col * (1 - fog) + SKY_HORIZON * fog
        return out

    def _splat_points(
        self, cloud: RgbCloud, cam_pose: CameraPose, tbuf: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Splat a point scene into ``tbuf`` (ray distance, in place); returns (rgb float
        (H, W, 3), spacing (H, W) of the point drawn at each pixel, 0 where none)."""
        H, W = tbuf.shape
        if self._spacing_cache is None or self._spacing_cache[0] is not cloud:
            self._spacing_cache = (cloud, estimate_spacing(cloud.xyz), estimate_normals(cloud.xyz))
        _, spacing, normals = self._spacing_cache
        cam_ = self.camera
        intr = np.array([cam_.fx, cam_.fy, cam_.cx, cam_.cy, NEAR_M, 0.6, 12.0, 1.0], np.float64)
        zbuf = np.full((H, W), np.inf, np.float32)
        cbuf = np.zeros((H, W, 3), np.float32)
        sbuf = np.zeros((H, W), np.float32)
        _splat(
            cloud.xyz,
            cloud.rgb,
            spacing,
            normals,
            cam_pose.eye_enu_m,
            cam_pose.R_world_cam,
            intr,
            SUN_DIR_ENU,
            zbuf,
            cbuf,
            sbuf,
        )
        col = cbuf / np.float32(255.0)
        tbuf[...] = zbuf / self._dirs_cam[..., 2]
        return col, sbuf
