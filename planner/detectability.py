"""Colour detectability of the actor in a rendered view (paper section III).

``variance_ratio`` is the paper's score R(I_s), computed exactly as written:

1. RGB 3-D binning with ``bins_per_channel`` bins per channel; the densities
   phi(c | U) = |Q(c | U)| / |U| of the actor pixels U_a and the background pixels U_b.
2. The log-likelihood ratio image I_l(u) = log(max(phi(c|U_a), eps) / max(phi(c|U_b), eps)).
3. Histograms of I_l over ``n_llr_bins`` equal bins of [-log(1/eps), log(1/eps)] (the whole
   range I_l can take): unweighted for U_a; for U_b each pixel weighs
   w(u) = w_max (1 - d/d_c) + d/d_c if d <= d_c else 1, d = |u - centroid(U_a)| in pixels.
   Both are normalised to sum to 1 (p_a, p_b).
4. R = Var(h; (p_a + p_b)/2) / (Var(h; p_a) + Var(h; p_b) + variance_floor), with h the bin
   centres. ``variance_floor`` (default: the quantisation variance of two histograms,
   2 * step**2 / 12) only keeps R finite when both histograms are single spikes; the paper
   leaves that case undefined.

``weighted=False`` gives the unweighted score of Collins et al. (2005) in RGB.

``score_viewpoints`` is the per-replan hot path: it renders and scores every candidate
viewpoint of a horizon in one compiled call. ``score_viewpoints_detail`` is the same call
returning, per step, ``ViewScores`` with the actor's visibility: pixels visible after the
z-test against the map, pixels it would cover with no map, and their ratio. The score only
ever sees the visible actor pixels, so a partly hidden actor is scored on what shows, and
fewer than ``min_actor_px`` of them count as hidden (score 0, cost 1).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from . import _render_kernels as _k
from . import _stage_kernels as _sk
from .camera import CameraPose, PinholeCamera
from .cloud import RgbCloud
from .errors import InputError
from .geometry import Pose
from .render import (
    LABEL_ACTOR,
    LABEL_EMPTY,
    Backend,
    PreparedBackground,
    RenderedView,
    prepare_actor,
    render_prepared,
)

METRICS: tuple[str, ...] = ("paper", "collins", "window", "window_weighted", "actor_scaled")
COSTS: tuple[str, ...] = ("range", "inverse")


@dataclass(frozen=True, slots=True)
class DetectabilityParams:
    """Settings of the variance-ratio score (TOML table ``[planner.detectability]``).

    Attributes
    ----------
    bins_per_channel : RGB bins per channel (the 3-D binning has this cubed bins).
    epsilon : the eps of I_l (Collins et al. use 0.001).
    w_max : background weight at the actor's centroid (w(u) at d = 0); 1 disables it.
    d_c_fraction : d_c as a fraction of the image width (resolution independent).
    d_c_px : d_c in pixels; overrides ``d_c_fraction`` when set.
    n_llr_bins : bins of the I_l histograms.
    variance_floor : added to the within-class variance; None means 2 * step**2 / 12 with
        step the I_l bin width.
    min_actor_px : a view with fewer visible actor pixels (after the z-test against the
        map) scores exactly 0, i.e. cost 1, the worst: the actor counts as hidden
        (``score_view``, ``score_viewpoints``). Default 5, from measurements at the
        default 64x48 / 120 deg camera and r_d = 5 m: a clear view shows 12-29 actor
        pixels at 25 deg elevation (8 or more from 10 to 60 deg; three actor clouds over
        flat ground, where ground splats hide a few pixels of the feet); an actor fully
        behind a wall leaks 0-1 stray pixels through the splat gaps; head and shoulders
        over a wall show 2-6. Below 5 pixels the colour histograms are too few samples
        for a meaningful variance ratio (4 pixels can spike it), and a tracker would not
        hold such a view either. The count is in pixels of the scoring camera: scale it
        with the pixel count at another resolution (the crop render scales it itself).
    metric : which background support the score uses (``METRICS``):
        ``"paper"``: every background pixel, weighted by w(u) with d_c = ``d_c_px`` or
        ``d_c_fraction`` x the image width (the paper's weighted variance ratio);
        ``"collins"``: every background pixel, unweighted (Collins et al. 2005, in RGB);
        ``"window"``: only the background pixels inside a window ``window_factor`` times the
        actor's projected box (per axis, centred on the box; what a tracker's search window
        sees), unweighted;
        ``"window_weighted"``: the same window, weighted by w(u) with d_c =
        ``d_c_actor_factor`` x the box height;
        ``"actor_scaled"``: every background pixel, weighted by w(u) with d_c =
        ``d_c_actor_factor`` x the box height (d_c follows the actor's size, not the image's).
    window_factor : window side / actor box side, per axis (``"window*"`` metrics), >= 1.
    d_c_actor_factor : d_c / actor box height in pixels (``"window_weighted"``,
        ``"actor_scaled"``).
    crop_factor : 0 renders the scoring camera as given; > 0 renders instead a square crop
        around the actor, ``crop_px`` x ``crop_px`` pixels, whose field of view spans
        ``crop_factor`` x the actor's height at the viewpoint's distance (the camera looks at
        the actor's centre, so the crop is centred on it): a finer render where it matters.
        ``min_actor_px`` is scaled by the crop's pixel area per solid angle over the scoring
        camera's, but never asks for more than ``crop_visible_fraction`` of the actor's
        unoccluded footprint in the crop (nor less than ``min_actor_px`` crop pixels).
    crop_px : side of the crop render, pixels.
    crop_visible_fraction : with a crop, a view whose visible actor pixels reach this
        fraction of its unoccluded footprint is never hidden. The crop zooms on the actor,
        so the actor's footprint in crop pixels is about constant (about 35 px) while the
        solid-angle threshold grows with the distance squared: without this cap every view
        farther than about 6.5 m counted as hidden, however clear (17 of 35 px needed at
        5 m, 33 at 7 m). 0.5 leaves the threshold unchanged up to about 5 m.
    cost : how a replan turns scores into the costs L the DAG weighs by lambda
        (``detectability_costs``): ``"range"`` (default) L = (R_best - R) / span over the
        replan's visible candidates, span = max(R_best - R_worst, ``cost_span_floor_fraction`` x
        R_best), so L is 0 at the best view and 1 at the worst of a clearly spread replan,
        whatever the scene's score scale (scores x 10 give the same costs); lambda is then
        metres of travel per time step worth moving from the replan's worst view to its
        best. ``"inverse"``: the paper's form 1 / (1 + R), whose spread (and so what lambda
        means) changes with the scene's score scale.
    cost_span_floor_fraction : the ``"range"`` span is at least this fraction of the best score, so
        views that differ by noise (a flat replan) are not stretched to the full [0, 1].
    hidden_cost_factor : ``"range"`` cost of a view without the actor (score 0: hidden, out of
        frame, fewer than ``min_actor_px``) or not scored; above every visible view's.
    size_exponent : gamma >= 0: a visible view's score is the variance ratio times
        ``(actor_px / min_actor_px) ** gamma``, its visible actor pixels in the scoring render
        (after occlusion) over the hidden threshold, so that among views of the same colour
        contrast the one showing more of the actor wins (what trackers and detectors
        measurably prefer: a bigger, less occluded target). 0: the variance ratio alone (the
        paper). The ``"range"`` cost is scale-free, so the reference only sets the units.
    """

    bins_per_channel: int = 8
    epsilon: float = 1e-3
    w_max: float = 4.0
    d_c_fraction: float = 0.25
    d_c_px: float | None = None
    n_llr_bins: int = 64
    variance_floor: float | None = None
    min_actor_px: int = 5
    metric: str = "paper"
    window_factor: float = 3.0
    d_c_actor_factor: float = 1.0
    crop_factor: float = 4.0
    crop_px: int = 48
    crop_visible_fraction: float = 0.5
    cost: str = "range"
    cost_span_floor_fraction: float = 0.25
    hidden_cost_factor: float = 1.5
    size_exponent: float = 2.0

    def __post_init__(self) -> None:
        if not (self.size_exponent >= 0 and math.isfinite(self.size_exponent)):
            raise InputError(f"size_exponent = {self.size_exponent}; expected >= 0")
        if self.cost not in COSTS:
            raise InputError(f"cost = {self.cost!r}; expected one of {', '.join(COSTS)}")
        if not (0 < self.cost_span_floor_fraction <= 1):
            raise InputError(
                f"cost_span_floor_fraction = {self.cost_span_floor_fraction}; expected in (0, 1]"
            )
        if not (self.hidden_cost_factor >= 1 and math.isfinite(self.hidden_cost_factor)):
            raise InputError(f"hidden_cost_factor = {self.hidden_cost_factor}; expected >= 1")
        if self.metric not in METRICS:
            raise InputError(f"metric = {self.metric!r}; expected one of {', '.join(METRICS)}")
        if not (self.window_factor >= 1 and math.isfinite(self.window_factor)):
            raise InputError(f"window_factor = {self.window_factor}; expected >= 1")
        if not (self.d_c_actor_factor > 0 and math.isfinite(self.d_c_actor_factor)):
            raise InputError(f"d_c_actor_factor = {self.d_c_actor_factor}; expected > 0")
        if not (
            self.crop_factor == 0 or (self.crop_factor >= 1 and math.isfinite(self.crop_factor))
        ):
            raise InputError(f"crop_factor = {self.crop_factor}; expected 0 (off) or >= 1")
        if not (8 <= self.crop_px <= 1024):
            raise InputError(f"crop_px = {self.crop_px}; expected 8..1024")
        if not (0 < self.crop_visible_fraction <= 1):
            raise InputError(
                f"crop_visible_fraction = {self.crop_visible_fraction}; expected in (0, 1]"
            )
        if not (1 <= self.bins_per_channel <= 64):
            raise InputError(f"bins_per_channel = {self.bins_per_channel}; expected 1..64")
        if not (0 < self.epsilon < 1):
            raise InputError(f"epsilon = {self.epsilon}; expected in (0, 1)")
        if not (self.w_max >= 1 and math.isfinite(self.w_max)):
            raise InputError(f"w_max = {self.w_max}; expected >= 1")
        if not (self.d_c_fraction > 0 and math.isfinite(self.d_c_fraction)):
            raise InputError(f"d_c_fraction = {self.d_c_fraction}; expected > 0")
        if self.d_c_px is not None and not (self.d_c_px > 0 and math.isfinite(self.d_c_px)):
            raise InputError(f"d_c_px = {self.d_c_px}; expected > 0")
        if self.n_llr_bins < 2:
            raise InputError(f"n_llr_bins = {self.n_llr_bins}; expected >= 2")
        if self.variance_floor is not None and not (self.variance_floor >= 0):
            raise InputError(f"variance_floor = {self.variance_floor}; expected >= 0")
        if self.min_actor_px < 1:
            raise InputError(f"min_actor_px = {self.min_actor_px}; expected >= 1")

    @property
    def weighted(self) -> bool:
        """Whether background pixels are weighted by w(u)."""
        return self.metric in ("paper", "window_weighted", "actor_scaled")

    @property
    def windowed(self) -> bool:
        """Whether the background is restricted to the window around the actor's box."""
        return self.metric in ("window", "window_weighted")

    @property
    def actor_scaled_d_c(self) -> bool:
        """Whether d_c follows the actor's box height (else the image width)."""
        return self.metric in ("window_weighted", "actor_scaled")

    @property
    def llr_max(self) -> float:
        """|I_l| never exceeds log(1/eps)."""
        return math.log(1.0 / self.epsilon)

    @property
    def llr_step(self) -> float:
        return 2.0 * self.llr_max / self.n_llr_bins

    def floor(self) -> float:
        """The variance floor actually used."""
        if self.variance_floor is not None:
            return float(self.variance_floor)
        return 2.0 * self.llr_step**2 / 12.0

    def d_c_for(self, width_px: int) -> float:
        """d_c in pixels for an image ``width_px`` wide."""
        return float(self.d_c_px) if self.d_c_px is not None else self.d_c_fraction * width_px


def rgb_bin_index(image_rgb: np.ndarray, bins_per_channel: int) -> np.ndarray:
    """Flat RGB bin (..., ) int64 of each colour (..., 3) uint8: channel bin floor(c B / 256)."""
    q = (image_rgb.astype(np.int64) * bins_per_channel) >> 8
    return (q[..., 0] * bins_per_channel + q[..., 1]) * bins_per_channel + q[..., 2]


def likelihood_image(
    image_rgb: np.ndarray,
    target_mask: np.ndarray,
    valid_mask: np.ndarray,
    params: DetectabilityParams,
) -> np.ndarray:
    """The log-likelihood ratio image I_l (H, W) float64 (NaN outside ``valid_mask``)."""
    bins = rgb_bin_index(image_rgb, params.bins_per_channel)
    a = target_mask & valid_mask
    b = ~target_mask & valid_mask
    nb = params.bins_per_channel**3
    phi_a = np.bincount(bins[a], minlength=nb) / max(int(a.sum()), 1)
    phi_b = np.bincount(bins[b], minlength=nb) / max(int(b.sum()), 1)
    eps = params.epsilon
    llr = np.log(np.maximum(phi_a, eps) / np.maximum(phi_b, eps))
    out = np.full(target_mask.shape, np.nan)
    out[valid_mask] = llr[bins[valid_mask]]
    return out


def background_weights(
    shape: tuple[int, int], centroid_rc: np.ndarray, d_c_px: float, w_max: float
) -> np.ndarray:
    """w(u) (H, W) of the paper for every pixel, with d measured from ``centroid_rc``
    (row, col) in pixels."""
    rows, cols = np.indices(shape)
    d = np.hypot(rows - centroid_rc[0], cols - centroid_rc[1])
    return np.where(d <= d_c_px, w_max * (1.0 - d / d_c_px) + d / d_c_px, 1.0)


def actor_at_poses(xyz_body: np.ndarray, poses: Sequence[Pose]) -> np.ndarray:
    """The actor's points (P, 3) float32 (body frame) at each of the N ``poses``: (N * P, 3)
    float32, pose i in rows ``i * P:(i + 1) * P``, with ``Pose.apply``'s arithmetic (the
    float32 product with the rotation's float32 transpose, then the float32 offset), every
    pose in one matrix product (each output element is the same three-term product
    whatever the other columns; ``tests/planner/test_detectability.py`` checks it), the
    rotations and offsets in compiled passes."""
    n, m = len(poses), len(xyz_body)
    if n == 0 or m == 0:
        return np.empty((n * m, 3), np.float32)
    rt = _k.rotations_t_f32(np.array([pose.q_wxyz for pose in poses]))
    return _k.offset_poses(
        np.matmul(np.ascontiguousarray(xyz_body, dtype=np.float32), rt),
        np.array([pose.p_enu_m for pose in poses]),
    )


def actor_box_rc(target_mask: np.ndarray) -> tuple[int, int, int, int]:
    """(row_min, row_max, col_min, col_max) of the True pixels (inclusive); the mask must
    have one."""
    rows = np.nonzero(target_mask.any(axis=1))[0]
    cols = np.nonzero(target_mask.any(axis=0))[0]
    return int(rows[0]), int(rows[-1]), int(cols[0]), int(cols[-1])


def window_mask(
    shape: tuple[int, int], box_rc: tuple[int, int, int, int], factor: float
) -> np.ndarray:
    """(H, W) bool: pixels whose row and column lie within ``factor`` / 2 box sides of the
    box's centre (the box (row_min, row_max, col_min, col_max), sides counted in pixels,
    max - min + 1)."""
    r0, r1, c0, c1 = box_rc
    rc, cc = 0.5 * (r0 + r1), 0.5 * (c0 + c1)
    hr, hc = 0.5 * factor * (r1 - r0 + 1), 0.5 * factor * (c1 - c0 + 1)
    rows, cols = np.indices(shape)
    return (np.abs(rows - rc) <= hr) & (np.abs(cols - cc) <= hc)


def variance_ratio(
    image_rgb: np.ndarray,
    target_mask: np.ndarray,
    *,
    weighted: bool | None = None,
    valid_mask: np.ndarray | None = None,
    params: DetectabilityParams | None = None,
) -> float:
    """Variance ratio R(I_s) of the actor pixels against the background pixels.

    Parameters
    ----------
    image_rgb : (H, W, 3) uint8 image.
    target_mask : (H, W) bool, True on actor pixels (U_a).
    weighted : None (default) follows ``params.metric``; True / False force the w(u)
        weighting on / off (False with the default metric: Collins et al.'s unweighted
        score).
    valid_mask : (H, W) bool, pixels that take part (e.g. not empty); default all.
        Background U_b = valid & ~target (& inside the window for the windowed metrics).
    params : score settings (default ``DetectabilityParams()``, the paper's metric).

    Returns
    -------
    float, R >= 0 (larger: the actor's colours stand out more).

    Raises
    ------
    InputError (ValueError) on bad shapes or when there is no actor or no background pixel.
    """
    params = params or DetectabilityParams()
    img = np.asarray(image_rgb)
    if img.ndim != 3 or img.shape[2] != 3:
        raise InputError(f"image has shape {img.shape}; expected (H, W, 3) rgb")
    if img.dtype != np.uint8:
        raise InputError(f"image has dtype {img.dtype}; expected uint8")
    tm = np.asarray(target_mask, dtype=bool)
    if tm.shape != img.shape[:2]:
        raise InputError(f"target mask has shape {tm.shape}; expected {img.shape[:2]}")
    vm = np.ones(tm.shape, bool) if valid_mask is None else np.asarray(valid_mask, dtype=bool)
    if vm.shape != tm.shape:
        raise InputError(f"valid mask has shape {vm.shape}; expected {tm.shape}")
    a = tm & vm
    n_a = int(a.sum())
    if n_a == 0:
        raise InputError("no actor pixels in the view; the variance ratio is undefined")
    box = actor_box_rc(a)
    if params.windowed:
        vm = vm & (window_mask(tm.shape, box, params.window_factor) | a)
    b = ~tm & vm
    n_b = int(b.sum())
    if n_b == 0:
        raise InputError("no background pixels in the view; the variance ratio is undefined")
    llr = likelihood_image(img, tm, vm, params)
    hmax, n = params.llr_max, params.n_llr_bins
    k = np.clip(np.floor((llr + hmax) / (2.0 * hmax) * n), 0, n - 1)
    centres = -hmax + (np.arange(n) + 0.5) * params.llr_step
    p_a = np.bincount(k[a].astype(np.int64), minlength=n) / n_a
    if params.weighted if weighted is None else weighted:
        rows, cols = np.nonzero(a)
        centroid = np.array([rows.mean(), cols.mean()])
        d_c = (
            params.d_c_actor_factor * (box[1] - box[0] + 1)
            if params.actor_scaled_d_c
            else params.d_c_for(tm.shape[1])
        )
        w = background_weights(tm.shape, centroid, d_c, params.w_max)[b]
    else:
        w = np.ones(n_b)
    p_b = np.bincount(k[b].astype(np.int64), weights=w, minlength=n) / w.sum()
    return float(
        _var(centres, 0.5 * (p_a + p_b))
        / (_var(centres, p_a) + _var(centres, p_b) + params.floor())
    )


def _var(h: np.ndarray, p: np.ndarray) -> float:
    """Var(h; p) of values h under the probabilities p (sum 1)."""
    m = float(np.sum(p * h))
    return float(np.sum(p * (h - m) ** 2))


def score_view(
    view: RenderedView,
    params: DetectabilityParams | None = None,
    *,
    weighted: bool | None = None,
    min_actor_px: int | None = None,
) -> float:
    """Score of a rendered view: its variance ratio over the non-empty pixels, and 0 when
    fewer than ``min_actor_px`` (default ``params.min_actor_px``) actor pixels (occluded or
    out of view) or no background pixel (in the window, for the windowed metrics) are
    visible."""
    params = params or DetectabilityParams()
    valid = view.label != LABEL_EMPTY
    actor = view.label == LABEL_ACTOR
    n_a = int(actor.sum())
    if n_a < (params.min_actor_px if min_actor_px is None else min_actor_px) or n_a == int(
        valid.sum()
    ):
        return 0.0
    try:
        return variance_ratio(view.rgb, actor, weighted=weighted, valid_mask=valid, params=params)
    except InputError:  # no background pixel inside the window
        return 0.0


def detectability_cost(score: float | np.ndarray, *, scale: float = 1.0) -> float | np.ndarray:
    """The paper's detection cost L(x | T) from a variance ratio: 1 / (1 + score / scale).

    Positive, strictly decreasing, 1 for a view without the actor (score 0), tending to 0
    for a perfectly separable one. See planner/README.md for why lambda = 20 is meaningful
    with it.
    """
    s = np.maximum(np.asarray(score, dtype=np.float64), 0.0) / scale
    c = 1.0 / (1.0 + s)
    return float(c) if c.ndim == 0 else c


def detectability_costs(
    scores: Sequence[np.ndarray], params: DetectabilityParams | None = None
) -> list[np.ndarray]:
    """The costs L (per step, arrays like ``scores``) of one replan's candidates.

    Parameters
    ----------
    scores : per horizon step an array (M_i,) of scores; 0 where the actor is hidden, NaN
        where the candidate was not scored (unreachable).
    params : ``cost``, ``cost_span_floor_fraction``, ``hidden_cost_factor`` (see ``DetectabilityParams``).

    Returns
    -------
    list of float64 arrays (M_i,): ``"inverse"``: 1 / (1 + R), 1 for hidden and unscored;
    ``"range"``: (R_best - R) / span in [0, 1] for visible views (R > 0, finite), R_best and
    span over every step's visible views together, ``hidden_cost_factor`` for the others.
    """
    params = params or DetectabilityParams()
    arrs = [np.asarray(s, dtype=np.float64).reshape(-1) for s in scores]
    if params.cost == "inverse":
        return [
            np.asarray(detectability_cost(np.nan_to_num(a, nan=0.0)), dtype=np.float64).reshape(-1)
            for a in arrs
        ]
    # every step at once (one replan's few dozen candidates), then a view per step
    flat = np.concatenate(arrs) if arrs else np.zeros(0)
    c = _sk.range_costs(
        flat, float(params.hidden_cost_factor), float(params.cost_span_floor_fraction)
    )
    bounds = [0, *itertools.accumulate(a.shape[0] for a in arrs)]
    return [c[lo:hi] for lo, hi in zip(bounds[:-1], bounds[1:])]


@dataclass(frozen=True, slots=True)
class PreparedActor:
    """The actor's body-frame cloud as the renderer draws it (built by ``prepare_actor_cloud``).

    Attributes
    ----------
    xyz : (P, 3) float32 body frame, metres (origin at the feet).
    rgb : (P, 3) uint8.
    radius_m : (P,) float32 splat radii.
    """

    xyz: np.ndarray
    rgb: np.ndarray
    radius_m: np.ndarray


def prepare_actor_cloud(actor_body: RgbCloud, background: PreparedBackground) -> PreparedActor:
    """Downsample the actor and estimate its splat radii once (when the actor cloud
    changes), so that ``score_viewpoints`` does not redo it every replan."""
    xyz, rgb, rad = prepare_actor(actor_body, background.params)
    return PreparedActor(xyz, rgb, rad)


def look_at_rotations(eyes_enu_m: np.ndarray, targets_enu_m: np.ndarray) -> np.ndarray:
    """R_world_cam (V, 3, 3) of cameras at ``eyes`` (V, 3) looking at ``targets`` (V, 3),
    identical to ``CameraPose.look_at`` (no roll; looking straight down, image x is east).
    One compiled pass (``_render_kernels.look_at_rotations``), bit for bit
    ``look_at_rotations_numpy``."""
    ok, out = _k.look_at_rotations(
        np.ascontiguousarray(eyes_enu_m, dtype=np.float64),
        np.ascontiguousarray(targets_enu_m, dtype=np.float64),
    )
    if not ok:
        raise InputError("a viewpoint coincides with its look-at target")
    return out


def look_at_rotations_numpy(eyes_enu_m: np.ndarray, targets_enu_m: np.ndarray) -> np.ndarray:
    """``look_at_rotations`` in numpy (the reference the tests compare the kernel with)."""
    d = targets_enu_m - eyes_enu_m
    n = np.linalg.norm(d, axis=1)
    if np.any(~(n > 1e-9)):
        raise InputError("a viewpoint coincides with its look-at target")
    z = d / n[:, None]
    z0, z1, z2 = z[:, 0], z[:, 1], z[:, 2]
    # x = z x up and y = z x x, written out as np.cross computes them (same rounding)
    x = np.column_stack([z1 * 1.0 - z2 * 0.0, z2 * 0.0 - z0 * 1.0, z0 * 0.0 - z1 * 0.0])
    nx = np.sqrt(np.einsum("ij,ij->i", x, x))
    flat = nx < 1e-9
    x = np.where(flat[:, None], np.array([1.0, 0.0, 0.0]), x / np.where(flat, 1.0, nx)[:, None])
    x0, x1, x2 = x[:, 0], x[:, 1], x[:, 2]
    y = np.column_stack([z1 * x2 - z2 * x1, z2 * x0 - z0 * x2, z0 * x1 - z1 * x0])
    out = np.empty((len(z), 3, 3))
    out[:, :, 0] = x
    out[:, :, 1] = y
    out[:, :, 2] = z
    return out


@dataclass(frozen=True, slots=True)
class ViewScores:
    """Scores and actor visibility of the M candidate viewpoints of one horizon step
    (``score_viewpoints_detail``). Arrays are read-only.

    Attributes
    ----------
    scores : (M,) float64 variance ratio, exactly 0 where fewer than ``min_actor_px``
        actor pixels are visible (hidden or out of frame) or no background pixel is.
    actor_px : (M,) int64 actor pixels visible after the z-test against the map.
    unoccluded_px : (M,) int64 actor pixels the same render would have with no map at all
        (the actor's footprint in the image; 0 when it is out of frame).
    visible_fraction : (M,) float64 ``actor_px / unoccluded_px`` in [0, 1]; NaN where
        ``unoccluded_px`` is 0.
    """

    scores: np.ndarray
    actor_px: np.ndarray
    unoccluded_px: np.ndarray
    visible_fraction: np.ndarray

    @staticmethod
    def from_counts(
        scores: np.ndarray, actor_px: np.ndarray, unoccluded_px: np.ndarray
    ) -> ViewScores:
        """Build from per-view scores and pixel counts (M,) (copies; the fraction derived)."""
        sc = np.array(scores, dtype=np.float64)
        a = np.array(actor_px, dtype=np.int64)
        u = np.array(unoccluded_px, dtype=np.int64)
        f = np.divide(a, u, out=np.full(u.shape, np.nan), where=u > 0)
        for x in (sc, a, u, f):
            x.flags.writeable = False
        return ViewScores(sc, a, u, f)

    def __len__(self) -> int:
        return int(self.scores.shape[0])


def size_weighted(
    scores: np.ndarray, actor_px: np.ndarray, min_actor_px: int, size_exponent: float
) -> np.ndarray:
    """``scores * (actor_px / min_actor_px) ** size_exponent`` (``DetectabilityParams.size_exponent``);
    ``scores`` unchanged (the same array) when the exponent is 0. Hidden views (score 0) stay 0."""
    if size_exponent == 0:
        return scores
    px = np.asarray(actor_px, dtype=np.float64)
    return np.asarray(scores, dtype=np.float64) * (px / float(min_actor_px)) ** size_exponent


def scoring_camera(
    camera: PinholeCamera,
    params: DetectabilityParams,
    actor: PreparedActor,
    eyes_enu_m: np.ndarray,
    targets_enu_m: np.ndarray,
) -> tuple[PinholeCamera, int]:
    """The camera the score renders with and its ``min_actor_px``.

    Without a crop (``crop_factor`` 0): ``camera`` and ``params.min_actor_px``. With one: a
    ``crop_px`` square camera whose field of view spans ``crop_factor`` x the actor cloud's
    height at the mean eye-target distance (every candidate of a view sphere is r_d away),
    and ``min_actor_px`` scaled by its pixels per steradian over ``camera``'s (fx ratio
    squared), so "hidden" means the same solid angle.
    """
    if params.crop_factor <= 0 or len(eyes_enu_m) == 0:
        return camera, params.min_actor_px
    dist_m = float(np.mean(np.linalg.norm(targets_enu_m - eyes_enu_m, axis=1)))
    return _crop_camera(camera, params, actor, dist_m)


def _crop_camera(
    camera: PinholeCamera, params: DetectabilityParams, actor: PreparedActor, dist_m: float
) -> tuple[PinholeCamera, int]:
    """``scoring_camera`` with a crop, from the mean eye-target distance ``dist_m``."""
    height_m = float(actor.xyz[:, 2].max() - actor.xyz[:, 2].min()) if len(actor.xyz) else 1.75
    half = 0.5 * params.crop_factor * max(height_m, 0.1)
    fov = 2.0 * math.atan2(half, max(dist_m, 1e-3))
    crop = PinholeCamera(params.crop_px, params.crop_px, min(fov, math.radians(170.0)))
    scale = (crop.fx / camera.fx) ** 2
    return crop, max(int(round(params.min_actor_px * max(scale, 1.0))), 1)


def crop_hidden_threshold(
    min_px: int, unoccluded_px: np.ndarray, params: DetectabilityParams
) -> np.ndarray:
    """(M,) visible actor pixels a crop-rendered view needs not to count as hidden: the
    solid-angle threshold ``min_px`` (``scoring_camera``), capped at
    ``crop_visible_fraction`` of the view's unoccluded actor footprint, and at least
    ``min_actor_px``."""
    cap = np.ceil(params.crop_visible_fraction * np.asarray(unoccluded_px, dtype=np.float64))
    return np.maximum(np.minimum(float(min_px), cap), float(params.min_actor_px))


def score_viewpoints(
    camera: PinholeCamera,
    background: PreparedBackground,
    actor_body: RgbCloud | PreparedActor,
    actor_poses: Sequence[Pose],
    viewpoints: Sequence[np.ndarray],
    params: DetectabilityParams | None = None,
    *,
    target_height_m: float = 0.9,
    weighted: bool | None = None,
) -> list[np.ndarray]:
    """Render and score every candidate viewpoint of a horizon (the replan hot path).

    Parameters
    ----------
    camera : scoring intrinsics (e.g. ``RenderParams.camera()``).
    background : the prepared map.
    actor_body : the actor cloud in its body frame, or its ``PreparedActor`` (faster: the
        actor's downsampling and radii are then not recomputed).
    actor_poses : N predicted poses (body origin at the feet -> ENU).
    viewpoints : N arrays (M_i, 3), candidate camera centres (ENU metres) for pose i.
    params : score settings.
    target_height_m : the camera at a viewpoint of pose i looks at
        ``pose_i.p_enu_m + (0, 0, target_height_m)`` (the actor's centre; use
        ``ViewSphereParams.target_height_m``).
    weighted : as in ``variance_ratio`` (None: as ``params.metric`` says).

    Returns
    -------
    list of N arrays (M_i,) float64: the variance ratio of each viewpoint, 0 where the
    actor is absent or hidden (fewer than ``params.min_actor_px`` visible pixels). The
    ``scores`` of ``score_viewpoints_detail``.
    """
    detail = score_viewpoints_detail(
        camera,
        background,
        actor_body,
        actor_poses,
        viewpoints,
        params,
        target_height_m=target_height_m,
        weighted=weighted,
    )
    return [np.array(d.scores) for d in detail]


def score_viewpoints_detail(
    camera: PinholeCamera,
    background: PreparedBackground,
    actor_body: RgbCloud | PreparedActor,
    actor_poses: Sequence[Pose],
    viewpoints: Sequence[np.ndarray],
    params: DetectabilityParams | None = None,
    *,
    target_height_m: float = 0.9,
    weighted: bool | None = None,
    backend: Backend = "numba",
) -> list[ViewScores]:
    """``score_viewpoints`` with the actor's visibility: per step a ``ViewScores`` with the
    scores, visible and unoccluded actor pixels and their ratio, all from one render per
    view (the unoccluded footprint is marked while the actor is splatted).

    Parameters are those of ``score_viewpoints``, plus ``backend``: "numba" (one compiled
    call for every view, default) or "numpy" (the reference: ``render_view(...,
    backend="numpy")`` with and without the map, scored by ``score_view``; slow, for
    tests). Both draw the same actor points (the prepared body-frame actor moved to each
    pose).

    Returns
    -------
    list of N ``ViewScores`` (M_i views each).
    """
    params = params or DetectabilityParams()
    if backend not in ("numba", "numpy"):
        raise InputError(f"unknown backend {backend!r}; expected 'numba' or 'numpy'")
    if not isinstance(camera, PinholeCamera):
        raise InputError(f"camera must be a PinholeCamera, got {type(camera).__name__}")
    if not isinstance(background, PreparedBackground):
        raise InputError(
            f"background must come from prepare_background, got {type(background).__name__}"
        )
    if not all(isinstance(p, Pose) for p in actor_poses):
        raise InputError("actor_poses must be planner.geometry.Pose objects")
    if len(actor_poses) != len(viewpoints):
        raise InputError(f"{len(actor_poses)} actor poses but {len(viewpoints)} viewpoint sets")
    actor = (
        actor_body
        if isinstance(actor_body, PreparedActor)
        else prepare_actor_cloud(actor_body, background)
    )
    vps = [np.asarray(v, dtype=np.float64) for v in viewpoints]
    for i, a in enumerate(vps):
        if a.ndim != 2 or a.shape[1] != 3:
            raise InputError(f"viewpoints[{i}] has shape {a.shape}; expected (M, 3)")
    counts = [len(a) for a in vps]
    if sum(counts) == 0:
        return [ViewScores.from_counts(np.zeros(0), np.zeros(0), np.zeros(0)) for _ in vps]
    eyes = np.ascontiguousarray(np.concatenate(vps))
    if not np.isfinite(eyes).all():
        bad = next(i for i, a in enumerate(vps) if not np.isfinite(a).all())
        raise InputError(f"viewpoints[{bad}] contains NaN or inf")
    n_act = len(actor.xyz)
    act_xyz = actor_at_poses(actor.xyz, actor_poses)
    centres = np.array([pose.p_enu_m for pose in actor_poses])
    centres[:, 2] += target_height_m
    # per view: its target (the repeated centres), rotation, distance and actor pose
    ok, all_targets, Rs, dists, view_actor = _k.view_setup(
        eyes, centres, np.array(counts, dtype=np.int64)
    )
    if not ok:
        raise InputError("a viewpoint coincides with its look-at target")
    if params.crop_factor > 0:  # scoring_camera, with the distances computed above
        camera, min_px = _crop_camera(camera, params, actor, float(np.mean(dists)))
    else:
        min_px = params.min_actor_px
    # the renders score every view with at least params.min_actor_px actor pixels (min_px
    # itself without a crop); with one, the hidden test per view follows them
    use_weights = params.weighted if weighted is None else bool(weighted)
    act_offsets = (np.arange(len(actor_poses) + 1) * n_act).astype(np.int64)
    if backend == "numpy":
        scores, actor_px, unoccluded_px = _score_views_numpy(
            camera,
            background,
            actor,
            act_xyz,
            act_offsets,
            view_actor,
            Rs,
            eyes,
            params,
            use_weights,
            params.min_actor_px,
        )
    else:
        p = background.params
        fx = camera.fx
        scores, _, actor_px, unoccluded_px = _k.score_views(
            background.xyz,
            background.rgb,
            background.radius_m,
            background.offsets,
            background.box_min,
            background.box_max,
            background.box_pad_m,
            background.chunk_offsets,
            background.chunk_start,
            background.chunk_sphere,
            background.level_voxel_m,
            act_xyz,
            np.ascontiguousarray(actor.rgb),
            np.ascontiguousarray(actor.radius_m),
            act_offsets,
            view_actor,
            Rs,
            eyes,
            camera.width_px,
            camera.height_px,
            fx,
            fx,
            camera.cx,
            camera.cy,
            camera.cx / fx,
            camera.cy / fx,
            p.near_m,
            p.max_range_m,
            p.lod_array(camera),
            p.max_half_px(camera),
            params.bins_per_channel,
            params.epsilon,
            params.w_max,
            params.d_c_for(camera.width_px),
            params.n_llr_bins,
            use_weights,
            params.floor(),
            params.min_actor_px,
            params.window_factor if params.windowed else 0.0,
            params.d_c_actor_factor if params.actor_scaled_d_c else 0.0,
        )
    # the crop's hidden test (crop_hidden_threshold) and the visible fractions, compiled
    scores, fraction = _k.finish_views(
        scores,
        actor_px,
        unoccluded_px,
        params.crop_factor > 0,
        float(min_px),
        float(params.crop_visible_fraction),
        float(params.min_actor_px),
    )
    scores = size_weighted(scores, actor_px, min_px, params.size_exponent)
    for x in (scores, actor_px, unoccluded_px, fraction):  # fresh arrays: read-only, sliced
        x.flags.writeable = False
    out = []
    e = 0
    for m in counts:
        out.append(
            ViewScores(
                scores[e : e + m],
                actor_px[e : e + m],
                unoccluded_px[e : e + m],
                fraction[e : e + m],
            )
        )
        e += m
    return out


def _score_views_numpy(
    camera: PinholeCamera,
    background: PreparedBackground,
    actor: PreparedActor,
    act_xyz: np.ndarray,
    act_offsets: np.ndarray,
    view_actor: np.ndarray,
    Rs: np.ndarray,
    eyes: np.ndarray,
    params: DetectabilityParams,
    weighted: bool,
    min_actor_px: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Reference for ``_k.score_views``: (scores, actor_px, unoccluded_px) (V,) from two
    numpy renders per view (with and without the map)."""
    n = len(Rs)
    scores = np.zeros(n)
    actor_px = np.zeros(n, np.int64)
    unoccluded_px = np.zeros(n, np.int64)
    for v in range(n):
        pose = CameraPose(Rs[v], eyes[v])
        a = int(view_actor[v])
        xyz = act_xyz[act_offsets[a] : act_offsets[a + 1]]
        full = render_prepared(
            camera, pose, background, xyz, actor.rgb, actor.radius_m, backend="numpy"
        )
        bare = render_prepared(
            camera,
            pose,
            background,
            xyz,
            actor.rgb,
            actor.radius_m,
            backend="numpy",
            draw_background=False,
        )
        actor_px[v] = int(np.count_nonzero(full.label == LABEL_ACTOR))
        unoccluded_px[v] = int(np.count_nonzero(bare.label == LABEL_ACTOR))
        scores[v] = score_view(full, params, weighted=weighted, min_actor_px=min_actor_px)
    return scores, actor_px, unoccluded_px
