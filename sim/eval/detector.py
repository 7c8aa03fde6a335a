"""The trained actor detector ("Detector" in ``darhp evaluate``): HOG features and a
linear SVM (Dalal and Triggs, 2005) trained on footage of training scenes, with
hard-negative mining, a box regressor and calibrated confidences.

The paper trained YOLOv3 and DSFD as single-class detectors on 500 images taken from the
drone around the actor and counted detections with confidence >= 0.5. This module does the
same with OpenCV's own machinery (``cv2.HOGDescriptor`` for the features and the sliding
window, ``cv2.ml.SVM`` for the classifier), which needs no new dependency, trains on two
CPU cores in minutes and is deterministic:

1. ``footage_images``: 500 footage frames (``sim.eval.footage.FootageCamera``, 320 x 240, 120 deg,
   the evaluation's camera) from random viewpoints around the walking actor of *training*
   scenes (``TRAIN_SEEDS``, disjoint from every seed ``darhp evaluate`` flies by default
   and from the held-out seeds): azimuth uniform, elevation 10-60 deg, distance 3-8 m, the
   aim point jittered so that the actor appears anywhere in the image, the camera rolled
   up to 10 deg (a body-fixed camera tilts), at a random time of the walk (mid-stride).
2. Positives: the window around each true box (the box fills ``fill`` of the window's
   height or its width), mirrored and jittered; negatives: random windows away from the
   actor, then ``hard_negative_rounds`` rounds of the windows the current model scores
   highest away from the actor (hard-negative mining).
3. A linear C-SVM on the HOG vectors; a ridge box regressor from the HOG vector of a
   positive window to the true box (as R-CNN's bounding-box regression); the detections'
   confidence is Platt's sigmoid of the SVM score, fitted on extra calibration images of
   the training scenes (a detection counts as right at IOU >= 0.5), so that
   ``confidence >= 0.5`` means "more likely right than wrong", as a network's class score.

Detection runs the window over an image pyramid that covers actors ``min_actor_px`` to
``max_actor_px`` tall, keeps the windows that survive non-maximum suppression, regresses
their boxes and returns them with their confidence (``detect``). The model is a small NPZ
(weights, bias, regressor, sigmoid, parameters) under the user cache directory, keyed by
the training recipe, this module's source and a few probe images of the world, so a
changed world retrains (``load_or_train``, ``model_key``). It is never committed.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

log = logging.getLogger(__name__)

Box = tuple[float, float, float, float]

FORMAT_VERSION = 1

# Scene seeds the detector learns from and is calibrated on: inside the scene generator's
# training seeds (``sim.world.scene.TRAIN_SEEDS``, 0-999) and far from the seeds ``darhp evaluate``
# flies by default (0, 1, ...). Its accuracy is reported on images of held-out scenes
# (``TEST_SEEDS``, inside ``sim.world.scene.HELD_OUT_SEEDS``, 1000-1999, and far from the first
# held-out seeds the evaluation flies), never used for any choice.
TRAIN_SEEDS: tuple[int, ...] = tuple(range(500, 550))
CALIBRATION_SEEDS: tuple[int, ...] = tuple(range(550, 560))
TEST_SEEDS: tuple[int, ...] = tuple(range(1900, 1920))


def scene_kind(seed: int, kinds: Sequence[str]) -> str:
    """The scene kind (``sim.world.scene.SCENE_KINDS``) a detector image of scene ``seed`` shows:
    the kinds take turns over the seeds."""
    return kinds[int(seed) % len(kinds)]


def default_kinds() -> tuple[str, ...]:
    """Every scene kind the generator makes (the detector sees them all)."""
    from ..world.scene import SCENE_KINDS

    return tuple(SCENE_KINDS)


class DetectorError(RuntimeError):
    """The detector cannot be trained or loaded (no positives, a bad model file)."""


@dataclass(frozen=True, slots=True)
class ViewSampling:
    """Where the training cameras are: around the actor's centre (``target_height_m`` above
    its feet) at a uniform azimuth, ``elevation_deg`` and ``distance_m`` ranges, aimed at
    a point up to ``aim_jitter_deg`` (horizontal, vertical) off the actor and rolled by up
    to ``roll_deg``; at a uniform time of the walk."""

    distance_m: tuple[float, float] = (3.0, 8.0)
    elevation_deg: tuple[float, float] = (10.0, 60.0)
    aim_jitter_deg: tuple[float, float] = (35.0, 22.0)
    roll_deg: float = 10.0
    target_height_m: float = 0.9
    min_eye_height_m: float = 0.5


@dataclass(frozen=True, slots=True)
class DetectorParams:
    """HOG window and training settings.

    Attributes
    ----------
    window_px : (width, height) of the detection window, pixels.
    cell_px, block_cells, nbins : HOG cell size, cells per block side, orientation bins
        (block stride = one cell).
    fill : the true box's height (or width x window aspect, whichever is larger) over
        the window's height in a positive window.
    min_actor_px, max_actor_px : actor box heights the pyramid covers, pixels.
    scale_step : pyramid level ratio.
    stride_px : window stride in the scaled image, pixels (a multiple of ``cell_px``).
    svm_c : C of the linear SVM.
    positive_weight : class weight of the positives (there are far fewer).
    jitter_copies : jittered copies of each positive (shift up to 6 % of the window,
        scale up to 8 %), each also mirrored.
    random_negatives : random negative windows per image.
    hard_negative_rounds, hard_negatives_per_image : mining rounds, and the highest-scoring
        false windows taken per image and round.
    negative_iou : a window whose implied box overlaps the truth less than this is negative.
    ridge : regularisation of the box regressor.
    nms_iou : non-maximum suppression overlap.
    confidence : the confidence at or above which a window is a detection (the paper: 0.5).
    max_detections : detections kept per image (after NMS).
    """

    window_px: tuple[int, int] = (24, 48)
    cell_px: int = 4
    block_cells: int = 2
    nbins: int = 9
    fill: float = 0.7
    min_actor_px: float = 18.0
    max_actor_px: float = 90.0
    scale_step: float = 1.2
    stride_px: int = 4
    svm_c: float = 0.01
    positive_weight: float = 3.0
    jitter_copies: int = 2
    random_negatives: int = 30
    hard_negative_rounds: int = 2
    hard_negatives_per_image: int = 12
    negative_iou: float = 0.3
    ridge: float = 10.0
    nms_iou: float = 0.3
    confidence: float = 0.5
    max_detections: int = 5

    def __post_init__(self) -> None:
        w, h = self.window_px
        if w % self.cell_px or h % self.cell_px or self.stride_px % self.cell_px:
            raise ValueError(
                f"window {self.window_px} and stride {self.stride_px} must be multiples of "
                f"cell_px {self.cell_px}"
            )
        if not 0.1 < self.fill <= 1.0:
            raise ValueError(f"fill must be in (0.1, 1], got {self.fill}")
        if not 0 < self.min_actor_px < self.max_actor_px or self.scale_step <= 1.0:
            raise ValueError("need 0 < min_actor_px < max_actor_px and scale_step > 1")


@dataclass(frozen=True, slots=True)
class TrainingSpec:
    """What a model is trained on: ``images`` footage frames spread over ``train_seeds``
    (the same number per scene), ``calibration_images`` over ``calibration_seeds``, the
    scene ``kinds`` taking turns over the seeds, the camera's size and field of view, and
    the sampling seed."""

    images: int = 500
    calibration_images: int = 100
    train_seeds: tuple[int, ...] = TRAIN_SEEDS
    calibration_seeds: tuple[int, ...] = CALIBRATION_SEEDS
    kinds: tuple[str, ...] = field(default_factory=default_kinds)
    width_px: int = 320
    height_px: int = 240
    hfov_deg: float = 120.0
    seed: int = 0
    views: ViewSampling = field(default_factory=ViewSampling)


@dataclass(frozen=True, slots=True)
class LabelledImage:
    """A footage frame and its actor's true box ((x, y, w, h) px, None when not seen)."""

    rgb: np.ndarray
    box: tuple[int, int, int, int] | None
    scene_seed: int


@dataclass(frozen=True, slots=True)
class Detection:
    """One detection: box (x, y, w, h) px, SVM score, calibrated confidence in [0, 1]."""

    box: Box
    score: float
    confidence: float


# ----------------------------------------------------------------------------- geometry


def box_iou(a: Box | None, b: Box | None) -> float:
    """Intersection over union of two (x, y, w, h) boxes (0 when either is None)."""
    from .trackers import iou

    return iou(a, b)


def ious_with(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(N,) IOU of one (x, y, w, h) box with each row of ``boxes`` (N, 4)."""
    x0 = np.maximum(box[0], boxes[:, 0])
    y0 = np.maximum(box[1], boxes[:, 1])
    x1 = np.minimum(box[0] + box[2], boxes[:, 0] + boxes[:, 2])
    y1 = np.minimum(box[1] + box[3], boxes[:, 1] + boxes[:, 3])
    inter = np.clip(x1 - x0, 0.0, None) * np.clip(y1 - y0, 0.0, None)
    union = box[2] * box[3] + boxes[:, 2] * boxes[:, 3] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def _implied_boxes(windows: np.ndarray, p: DetectorParams) -> np.ndarray:
    """``_implied_box`` of each row of ``windows`` (N, 4)."""
    bh = p.fill * windows[:, 3]
    bw = 0.5 * bh
    return np.stack(
        [
            windows[:, 0] + 0.5 * (windows[:, 2] - bw),
            windows[:, 1] + 0.5 * (windows[:, 3] - bh),
            bw,
            bh,
        ],
        axis=1,
    )


def _window_for_box(box: Box, p: DetectorParams) -> Box:
    """The window (x, y, w, h) a positive is cut from: centred on the box, the box filling
    ``fill`` of the window's height (or of its width, for a wide box)."""
    x, y, w, h = (float(v) for v in box)
    ww, wh = p.window_px
    s = max(h, w * wh / ww) / p.fill
    return (x + 0.5 * w - 0.5 * s * ww / wh, y + 0.5 * h - 0.5 * s, s * ww / wh, s)


def _implied_box(window: Box, p: DetectorParams) -> Box:
    """The box a window stands for before regression (centred, ``fill`` of its height)."""
    x, y, w, h = window
    bh = p.fill * h
    bw = 0.5 * bh
    return (x + 0.5 * (w - bw), y + 0.5 * (h - bh), bw, bh)


def _regression_target(window: Box, box: Box) -> np.ndarray:
    x, y, w, h = window
    bx, by, bw, bh = box
    return np.array(
        [
            (bx + 0.5 * bw - x - 0.5 * w) / w,
            (by + 0.5 * bh - y - 0.5 * h) / h,
            math.log(bw / w),
            math.log(bh / h),
        ]
    )


def _apply_regression(window: Box, t: np.ndarray) -> Box:
    x, y, w, h = window
    cx = x + 0.5 * w + float(t[0]) * w
    cy = y + 0.5 * h + float(t[1]) * h
    bw = w * math.exp(float(np.clip(t[2], -3.0, 1.0)))
    bh = h * math.exp(float(np.clip(t[3], -3.0, 1.0)))
    return (cx - 0.5 * bw, cy - 0.5 * bh, bw, bh)


def _clip_to_image(box: Box, width: int, height: int) -> Box | None:
    x, y, w, h = box
    x0, y0 = max(x, 0.0), max(y, 0.0)
    x1, y1 = min(x + w, float(width)), min(y + h, float(height))
    if x1 - x0 < 1.0 or y1 - y0 < 1.0:
        return None
    return (x0, y0, x1 - x0, y1 - y0)


# ----------------------------------------------------------------------------- features


def _hog(p: DetectorParams) -> cv2.HOGDescriptor:
    c = p.cell_px
    b = c * p.block_cells
    return cv2.HOGDescriptor(tuple(p.window_px), (b, b), (c, c), (c, c), p.nbins)


def _scaled(img: np.ndarray, scale: float) -> np.ndarray:
    """The image resized by ``scale`` (area filter when shrinking, bilinear when growing),
    as the pyramid and the training windows both see it."""
    if abs(scale - 1.0) < 1e-9:
        return img
    interp = cv2.INTER_AREA if scale < 1.0 else cv2.INTER_LINEAR
    h, w = img.shape[:2]
    return cv2.resize(
        img, (max(round(w * scale), 1), max(round(h * scale), 1)), interpolation=interp
    )


def _patch(img: np.ndarray, window: Box, p: DetectorParams) -> np.ndarray:
    """The window cut out of ``img`` and resized to ``window_px`` (edges reflected)."""
    x, y, w, h = window
    ww, wh = p.window_px
    s = wh / h
    src = img
    if s < 1.0:  # shrink the whole image as the pyramid does, then cut at that scale
        src = _scaled(img, s)
        sy = src.shape[0] / img.shape[0]
        sx = src.shape[1] / img.shape[1]
        x, y, w, h = x * sx, y * sy, w * sx, h * sy
    m = np.array([[ww / w, 0.0, -x * ww / w], [0.0, wh / h, -y * wh / h]])
    return cv2.warpAffine(src, m, (ww, wh), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def _box4(b: Sequence[float] | np.ndarray) -> tuple[float, float, float, float]:
    """A box (x, y, w, h) as four floats."""
    return (float(b[0]), float(b[1]), float(b[2]), float(b[3]))


def _features(hog: cv2.HOGDescriptor, patches: Sequence[np.ndarray]) -> np.ndarray:
    if not patches:
        return np.zeros((0, int(hog.getDescriptorSize())), np.float32)
    return np.stack([np.asarray(hog.compute(q)).ravel() for q in patches]).astype(np.float32)


def _bgr(rgb: np.ndarray) -> np.ndarray:
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise ValueError(f"image has shape {a.shape} dtype {a.dtype}; expected (H, W, 3) uint8 RGB")
    return cv2.cvtColor(a, cv2.COLOR_RGB2BGR)


# ----------------------------------------------------------------------------- the model


@dataclass(frozen=True)
class ActorDetector:
    """A trained HOG + linear SVM actor detector.

    Attributes
    ----------
    params : DetectorParams it was trained with.
    weights : (D,) float32 SVM weights over the HOG vector; ``bias`` its offset
        (score = weights . hog + bias).
    regressor : (D + 1, 4) float64 ridge box regressor (last row: intercept).
    platt : (a, b): confidence = 1 / (1 + exp(a * score + b)).
    info : training summary (times, counts, recipe).
    """

    params: DetectorParams
    weights: np.ndarray
    bias: float
    regressor: np.ndarray
    platt: tuple[float, float]
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        d = int(_hog(self.params).getDescriptorSize())
        if self.weights.shape != (d,) or self.regressor.shape != (d + 1, 4):
            raise DetectorError(
                f"model shapes {self.weights.shape}, {self.regressor.shape} do not fit a "
                f"HOG vector of {d} values"
            )

    # ---- inference -------------------------------------------------------------------
    def confidence(self, score: np.ndarray | float) -> np.ndarray:
        a, b = self.platt
        return 1.0 / (1.0 + np.exp(np.clip(a * np.asarray(score) + b, -50.0, 50.0)))

    def _levels(self, height_px: int) -> list[float]:
        p = self.params
        target = p.fill * p.window_px[1]
        hi = target / p.min_actor_px
        lo = target / p.max_actor_px
        out = []
        s = hi
        while s >= lo * 0.999:
            if height_px * s >= p.window_px[1]:
                out.append(s)
            s /= p.scale_step
        return out

    def windows(self, rgb: np.ndarray, min_score: float) -> tuple[np.ndarray, np.ndarray]:
        """Every window scoring at least ``min_score`` over the pyramid: boxes (N, 4)
        (x, y, w, h) in image pixels and their SVM scores (N,)."""
        img = _bgr(rgb)
        p = self.params
        hog = _hog(p)
        hog.setSVMDetector(np.append(self.weights, np.float32(self.bias)).astype(np.float32))
        ww, wh = p.window_px
        boxes: list[np.ndarray] = [np.zeros((0, 4))]
        scores: list[np.ndarray] = [np.zeros(0)]
        for s in self._levels(img.shape[0]):
            level = _scaled(img, s)
            if level.shape[1] < ww or level.shape[0] < wh:
                continue
            sy = level.shape[0] / img.shape[0]
            sx = level.shape[1] / img.shape[1]
            locs, weights = hog.detect(
                level, hitThreshold=float(min_score), winStride=(p.stride_px, p.stride_px)
            )
            if len(locs) == 0:
                continue
            uv = np.asarray(locs, np.float64).reshape(-1, 2)
            n = len(uv)
            boxes.append(
                np.column_stack(
                    [uv[:, 0] / sx, uv[:, 1] / sy, np.full(n, ww / sx), np.full(n, wh / sy)]
                )
            )
            scores.append(np.asarray(weights, np.float64).ravel())
        return np.vstack(boxes), np.concatenate(scores)

    def _nms(self, boxes: np.ndarray, scores: np.ndarray, limit: int) -> list[int]:
        """Indices of the best-scoring boxes (N, 4), each overlapping every better kept one
        by at most ``nms_iou``, at most ``limit``."""
        if len(boxes) == 0:
            return []
        arr = np.asarray(boxes, np.float64)
        order = np.argsort(-scores, kind="stable")
        keep: list[int] = []
        alive = np.ones(len(arr), bool)
        for i in order:
            if not alive[i] or not np.isfinite(scores[i]):
                continue
            keep.append(int(i))
            if len(keep) >= limit:
                break
            alive &= ious_with(arr[i], arr) <= self.params.nms_iou
        return keep

    def detect(self, rgb: np.ndarray, min_confidence: float | None = None) -> list[Detection]:
        """Detections in one RGB (H, W, 3) uint8 image, best first, with confidence at or
        above ``min_confidence`` (default: the model's ``params.confidence``)."""
        thr = self.params.confidence if min_confidence is None else float(min_confidence)
        a, b = self.platt
        # the score at which the confidence reaches thr (a < 0 for a useful model)
        if a < 0 and 0.0 < thr < 1.0:
            min_score = (math.log(1.0 / thr - 1.0) - b) / a
        else:
            min_score = -1.0
        boxes, scores = self.windows(rgb, min_score=min(min_score, 1e9))
        return self._finish(rgb, boxes, scores, thr)

    def _finish(
        self, rgb: np.ndarray, boxes: np.ndarray, scores: np.ndarray, min_confidence: float
    ) -> list[Detection]:
        keep = self._nms(boxes, scores, self.params.max_detections)
        if not keep:
            return []
        img = _bgr(rgb)
        hog = _hog(self.params)
        wins: list[Box] = [tuple(float(v) for v in boxes[i]) for i in keep]  # type: ignore[misc]
        feats = _features(hog, [_patch(img, w, self.params) for w in wins])
        t = np.hstack([feats, np.ones((len(keep), 1), np.float32)]) @ self.regressor
        conf = self.confidence(scores[keep])
        out = []
        for k, i in enumerate(keep):
            if conf[k] < min_confidence:
                continue
            box = _clip_to_image(_apply_regression(wins[k], t[k]), img.shape[1], img.shape[0])
            if box is not None:
                out.append(Detection(box, float(scores[i]), float(conf[k])))
        return out

    def best_box(self, rgb: np.ndarray) -> Box | None:
        """The most confident detection's box at the model's confidence, or None."""
        d = self.detect(rgb)
        return d[0].box if d else None

    # ---- files -----------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + f".tmp{os.getpid()}.npz")
        np.savez(
            tmp,
            format_version=np.int64(FORMAT_VERSION),
            weights=self.weights.astype(np.float32),
            bias=np.float64(self.bias),
            regressor=self.regressor.astype(np.float64),
            platt=np.asarray(self.platt, np.float64),
            params=json.dumps(asdict(self.params)),
            info=json.dumps(self.info),
        )
        os.replace(tmp, path)  # atomic: a concurrent reader sees the old or the new file
        return path

    @classmethod
    def load(cls, path: str | Path) -> ActorDetector:
        try:
            with np.load(path, allow_pickle=False) as z:
                if int(z["format_version"]) != FORMAT_VERSION:
                    raise DetectorError(
                        f"{path}: model format {int(z['format_version'])}, expected "
                        f"{FORMAT_VERSION}; retrain it (darhp evaluate train-detector)"
                    )
                pd = json.loads(str(z["params"]))
                pd["window_px"] = tuple(pd["window_px"])
                return cls(
                    DetectorParams(**pd),
                    np.asarray(z["weights"], np.float32),
                    float(z["bias"]),
                    np.asarray(z["regressor"], np.float64),
                    (float(z["platt"][0]), float(z["platt"][1])),
                    json.loads(str(z["info"])),
                )
        except (OSError, KeyError, ValueError, TypeError) as exc:
            raise DetectorError(f"cannot load detector model {path}: {exc}") from exc


class Detector:
    """The trained detector as a per-frame "tracker" for ``sim.eval.trackers``: it ignores the
    initial box (a detector keeps no state) and reports, on every frame, the most
    confident detection at or above the model's confidence (0.5), else None."""

    name = "Detector"
    per_frame = True  # scored on every frame, the first included (see sim.eval.trackers)

    def __init__(self, model: ActorDetector) -> None:
        self.model = model

    def init(self, rgb: np.ndarray, box: Box) -> None:
        return None

    def update(self, rgb: np.ndarray) -> Box | None:
        return self.model.best_box(rgb)


# ----------------------------------------------------------------------------- data


def random_view(world: Any, rng: np.random.Generator, views: ViewSampling) -> tuple[Any, float]:
    """(camera pose, time) of one random training view of ``world``'s walking actor whose
    eye is above ``min_eye_height_m`` and outside every solid of the scene."""
    from ...planner.camera import CameraPose
    from ..world.scene import Kind

    prims = [q for q in world.scene.primitives if q.kind != Kind.PLANE]
    for _ in range(100):
        t = float(rng.uniform(0.0, world.track.duration_s))
        feet = world.track.pose_at(t).p_enu_m
        centre = np.asarray(feet, np.float64) + np.array([0.0, 0.0, views.target_height_m])
        az = rng.uniform(-math.pi, math.pi)
        el = math.radians(rng.uniform(*views.elevation_deg))
        d = rng.uniform(*views.distance_m)
        eye = centre + d * np.array(
            [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)]
        )
        if eye[2] < views.min_eye_height_m:
            continue
        if any(bool(q.inside(eye[None, :], 0.1)[0]) for q in prims):
            continue
        base = CameraPose.look_at(eye, centre)
        # aim off the actor: turn the optical axis by (yaw, pitch) in the camera frame
        jy = math.radians(rng.uniform(-1.0, 1.0) * views.aim_jitter_deg[0])
        jp = math.radians(rng.uniform(-1.0, 1.0) * views.aim_jitter_deg[1])
        roll = math.radians(rng.uniform(-1.0, 1.0) * views.roll_deg)
        R = base.R_world_cam @ _rot_y(jy) @ _rot_x(jp) @ _rot_z(roll)
        return CameraPose(R, eye), t
    raise DetectorError("no free viewpoint found around the actor in 100 tries")


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def scene_images(
    scene_seed: int,
    count: int,
    *,
    kind: str = "snow",
    sampling_seed: int = 0,
    width_px: int = 320,
    height_px: int = 240,
    hfov_deg: float = 120.0,
    views: ViewSampling | None = None,
) -> list[LabelledImage]:
    """``count`` footage frames of scene ``scene_seed`` of ``kind`` from random views
    (deterministic from ``(sampling_seed, scene_seed)``)."""
    from ..world.world import make_world
    from .footage import FootageCamera

    views = views or ViewSampling()
    world = make_world(seed=int(scene_seed), points=1000, kind=kind)
    cam = FootageCamera(width_px, height_px, hfov_deg, seed=int(scene_seed))
    rng = np.random.default_rng([int(sampling_seed), int(scene_seed), 7])
    out = []
    for _ in range(int(count)):
        pose, t = random_view(world, rng, views)
        f = cam.render(world, pose, t)
        out.append(LabelledImage(f.rgb, f.actor_box, int(scene_seed)))
    return out


def _per_scene(total: int, seeds: Sequence[int]) -> list[tuple[int, int]]:
    n = len(seeds)
    if n == 0 or total < 1:
        raise DetectorError(f"need scene seeds and at least one image (got {n} seeds, {total})")
    base, extra = divmod(int(total), n)
    return [
        (int(s), base + (1 if i < extra else 0)) for i, s in enumerate(seeds) if base or i < extra
    ]


def footage_images(
    total: int,
    seeds: Sequence[int],
    *,
    kinds: Sequence[str] = ("snow",),
    sampling_seed: int = 0,
    width_px: int = 320,
    height_px: int = 240,
    hfov_deg: float = 120.0,
    views: ViewSampling | None = None,
    map_fn: Callable[..., list[Any]] | None = None,
) -> list[LabelledImage]:
    """``total`` footage frames spread evenly over the scenes ``seeds`` (of the kinds
    ``scene_kind(seed, kinds)``), in seed order.
    ``map_fn(fn, items)`` (e.g. ``sim.eval.parallel.run_tasks``) may spread the scenes over
    processes; the images do not depend on it."""
    jobs = [
        (s, scene_kind(s, kinds), n, sampling_seed, width_px, height_px, hfov_deg, views)
        for s, n in _per_scene(total, seeds)
    ]
    parts = (map_fn or _serial_map)(_scene_job, jobs)
    return [im for part in parts for im in part]


def _serial_map(fn: Callable[[Any], Any], items: Sequence[Any]) -> list[Any]:
    return [fn(x) for x in items]


def _scene_job(job: tuple[Any, ...]) -> list[LabelledImage]:
    s, kind, n, sampling_seed, w, h, fov, views = job
    return scene_images(
        s,
        n,
        kind=kind,
        sampling_seed=sampling_seed,
        width_px=w,
        height_px=h,
        hfov_deg=fov,
        views=views,
    )


# ----------------------------------------------------------------------------- training


def _usable_box(
    box: tuple[int, int, int, int] | None, shape: tuple[int, ...], p: DetectorParams
) -> bool:
    """A box the detector is trained and tested to find: seen, not cut by the image edge,
    at least ``min_actor_px`` tall."""
    if box is None:
        return False
    x, y, w, h = box
    return x > 0 and y > 0 and x + w < shape[1] and y + h < shape[0] and h >= p.min_actor_px


def _positive_windows(
    im: LabelledImage, p: DetectorParams, rng: np.random.Generator
) -> list[tuple[np.ndarray, np.ndarray]]:
    """(patch, regression target) of the actor's window, its jittered copies and their
    mirror images."""
    assert im.box is not None
    img = _bgr(im.rgb)
    box = _box4(im.box)
    out: list[tuple[np.ndarray, np.ndarray]] = []
    wins = [_window_for_box(box, p)]
    for _ in range(p.jitter_copies):
        x, y, w, h = wins[0]
        s = math.exp(rng.uniform(-0.08, 0.08))
        dx, dy = rng.uniform(-0.06, 0.06, 2)
        nw, nh = w * s, h * s
        wins.append((x + 0.5 * (w - nw) + dx * w, y + 0.5 * (h - nh) + dy * h, nw, nh))
    for win in wins:
        q = _patch(img, win, p)
        t = _regression_target(win, box)
        out.append((q, t))
        tm = t.copy()
        tm[0] = -tm[0]  # mirrored: the box's horizontal offset changes sign
        out.append((cv2.flip(q, 1), tm))
    return out


def _random_negatives(
    im: LabelledImage, p: DetectorParams, rng: np.random.Generator, count: int
) -> list[np.ndarray]:
    img = _bgr(im.rgb)
    H, W = img.shape[:2]
    ww, wh = p.window_px
    out: list[np.ndarray] = []
    tries = 0
    while len(out) < count and tries < 20 * count:
        tries += 1
        ah = math.exp(rng.uniform(math.log(p.min_actor_px), math.log(p.max_actor_px)))
        h = ah / p.fill
        w = h * ww / wh
        if h > H or w > W:
            continue
        win = (rng.uniform(0, W - w), rng.uniform(0, H - h), w, h)
        if im.box is not None and box_iou(_implied_box(win, p), im.box) >= p.negative_iou:
            continue
        out.append(_patch(img, win, p))
    return out


def _train_svm(x: np.ndarray, y: np.ndarray, p: DetectorParams) -> tuple[np.ndarray, float]:
    """Linear C-SVM (``cv2.ml.SVM``) on features ``x`` (N, D), labels ``y`` in {-1, 1}:
    (weights (D,), bias) with score = weights . x + bias (> 0 for the actor)."""
    svm = cv2.ml.SVM.create()
    svm.setType(cv2.ml.SVM_C_SVC)
    svm.setKernel(cv2.ml.SVM_LINEAR)
    svm.setC(p.svm_c)
    svm.setClassWeights(np.array([[1.0], [p.positive_weight]], np.float64))  # labels -1, 1
    svm.setTermCriteria((cv2.TERM_CRITERIA_MAX_ITER + cv2.TERM_CRITERIA_EPS, 20000, 1e-4))
    svm.train(
        np.ascontiguousarray(x, np.float32), cv2.ml.ROW_SAMPLE, y.astype(np.int32).reshape(-1, 1)
    )
    sv = svm.getSupportVectors()  # linear kernel: OpenCV compresses to one weight vector
    rho, alpha, _ = svm.getDecisionFunction(0)
    w = (-float(alpha[0, 0]) * sv[0]).astype(np.float32)
    b = float(rho)
    # OpenCV's decision is sign(sum(alpha sv . x) - rho) with class order as sorted labels;
    # orient so that the positive class scores > 0, checked on the data
    s = x @ w + b
    if np.mean(s[y > 0]) < np.mean(s[y < 0]):
        w, b = -w, -b
    return w, b


def _fit_ridge(x: np.ndarray, t: np.ndarray, ridge: float) -> np.ndarray:
    xa = np.hstack([x.astype(np.float64), np.ones((len(x), 1))])
    reg = ridge * np.eye(xa.shape[1])
    reg[-1, -1] = 0.0  # no penalty on the intercept
    return np.linalg.solve(xa.T @ xa + reg, xa.T @ t)


def fit_platt(scores: np.ndarray, labels: np.ndarray, iterations: int = 100) -> tuple[float, float]:
    """Platt's sigmoid P(right | score) = 1 / (1 + exp(a score + b)) by Newton's method on
    the regularised targets of Platt (1999) / Lin, Lin and Weng (2007)."""
    s = np.asarray(scores, np.float64)
    y = np.asarray(labels, bool)
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        raise DetectorError(
            f"cannot calibrate confidences from {n_pos} right and {n_neg} wrong detections"
        )
    t = np.where(y, (n_pos + 1.0) / (n_pos + 2.0), 1.0 / (n_neg + 2.0))
    a, b = 0.0, math.log((n_neg + 1.0) / (n_pos + 1.0))
    for _ in range(iterations):
        z = np.clip(a * s + b, -50, 50)
        pr = 1.0 / (1.0 + np.exp(z))  # P(right)
        # d/dz of the cross-entropy with p = 1/(1+e^z) is (t - p)
        g = t - pr
        w = pr * (1.0 - pr)
        ga, gb = float(np.dot(g, s)), float(g.sum())
        haa = float(np.dot(w, s * s)) + 1e-12
        hab = float(np.dot(w, s))
        hbb = float(w.sum()) + 1e-12
        det = haa * hbb - hab * hab
        if det <= 0:
            break
        da = (hbb * ga - hab * gb) / det
        db = (haa * gb - hab * ga) / det
        a, b = a - da, b - db
        if abs(da) < 1e-10 and abs(db) < 1e-10:
            break
    return float(a), float(b)


def _hard_negatives(job: tuple[ActorDetector, LabelledImage, int]) -> np.ndarray:
    """HOG vectors (k, D) of one image's ``per_image`` highest-scoring windows (score > -1,
    after non-maximum suppression) whose implied box misses the actor."""
    model, im, per_image = job
    p = model.params
    boxes, scores = model.windows(im.rgb, min_score=-1.0)
    if len(boxes) == 0:
        return _features(_hog(p), [])
    if im.box is not None:
        near = ious_with(np.asarray(im.box, np.float64), _implied_boxes(boxes, p)) >= p.negative_iou
        scores = np.where(near, -np.inf, scores)
    keep = model._nms(boxes, scores, per_image)
    img = _bgr(im.rgb)
    return _features(_hog(p), [_patch(img, _box4(boxes[k]), p) for k in keep])


def _scored_detections(
    job: tuple[ActorDetector, LabelledImage, float],
) -> tuple[list[tuple[float, float, bool]], bool, float]:
    """One image's detections at any confidence as (score, confidence, right at
    ``iou_threshold``; at most one right per actor, best first), whether the image has a
    usable actor, and the IOU of the best detection at the model's confidence (0: none)."""
    model, im, iou_threshold = job
    p = model.params
    usable = _usable_box(im.box, im.rgb.shape, p)
    boxes, scores = model.windows(im.rgb, min_score=-1.5)
    dets = model._finish(im.rgb, boxes, scores, min_confidence=0.0)
    out = []
    matched = False
    for d in dets:
        right = usable and not matched and box_iou(d.box, im.box) >= iou_threshold
        matched = matched or right
        out.append((d.score, d.confidence, right))
    top = [d for d in dets if d.confidence >= p.confidence]
    best = box_iou(top[0].box, im.box) if (usable and top) else 0.0
    return out, usable, best


def train(
    images: Sequence[LabelledImage],
    calibration: Sequence[LabelledImage],
    params: DetectorParams | None = None,
    *,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
    map_fn: Callable[..., list[Any]] | None = None,
) -> ActorDetector:
    """Train the detector on ``images`` and calibrate its confidence on ``calibration``.
    ``map_fn(fn, items)`` may spread the per-image work (mining, calibration) over
    processes; the model does not depend on it."""
    p = params or DetectorParams()
    say = progress or (lambda _m: None)
    mapper = map_fn or _serial_map
    t0 = time.perf_counter()
    c0 = time.process_time()
    rng = np.random.default_rng([int(seed), 11])
    hog = _hog(p)
    pos = [im for im in images if _usable_box(im.box, im.rgb.shape, p)]
    if not pos:
        raise DetectorError(f"none of the {len(images)} training images shows a usable actor box")
    pw = [pt for im in pos for pt in _positive_windows(im, p, rng)]
    x_pos = _features(hog, [q for q, _ in pw])
    t_pos = np.stack([t for _, t in pw])
    x_neg = _features(
        hog, [q for im in images for q in _random_negatives(im, p, rng, p.random_negatives)]
    )
    say(f"{len(pos)} positive images ({len(x_pos)} windows), {len(x_neg)} random negatives")
    rounds = []
    model = None
    for r in range(p.hard_negative_rounds + 1):
        x = np.vstack([x_pos, x_neg])
        y = np.concatenate([np.ones(len(x_pos)), -np.ones(len(x_neg))])
        ts = time.perf_counter()
        w, b = _train_svm(x, y, p)
        svm_s = time.perf_counter() - ts
        s = x @ w + b
        rounds.append(
            {
                "negatives": int(len(x_neg)),
                "svm_s": svm_s,
                "train_pos_recall": float(np.mean(s[y > 0] > 0)),
                "train_neg_rejected": float(np.mean(s[y < 0] < 0)),
            }
        )
        model = ActorDetector(p, w, b, np.zeros((len(w) + 1, 4)), (-1.0, 0.0))
        say(f"round {r}: {len(x_neg)} negatives, SVM {svm_s:.1f} s")
        if r < p.hard_negative_rounds:
            tm = time.perf_counter()
            hard = mapper(
                _hard_negatives, [(model, im, p.hard_negatives_per_image) for im in images]
            )
            hard_x = np.vstack([x_neg[:0], *hard])
            rounds[-1]["mining_s"] = time.perf_counter() - tm
            if len(hard_x) == 0:
                break
            x_neg = np.vstack([x_neg, hard_x])
    assert model is not None
    reg = _fit_ridge(x_pos, t_pos, p.ridge)
    model = ActorDetector(p, model.weights, model.bias, reg, (-1.0, 0.0))
    # calibration: the detector's own detections on unseen images of the training scenes
    per_image = mapper(_scored_detections, [(model, im, 0.5) for im in calibration])
    cs = [sc for dets, _, _ in per_image for sc, _, _ in dets]
    cy = [right for dets, _, _ in per_image for _, _, right in dets]
    platt = fit_platt(np.asarray(cs), np.asarray(cy, bool))
    info = {
        "train_images": len(images),
        "positive_images": len(pos),
        "positive_windows": int(len(x_pos)),
        "calibration_images": len(calibration),
        "calibration_detections": len(cs),
        "calibration_right": int(np.sum(cy)),
        "rounds": rounds,
        "train_wall_s": time.perf_counter() - t0,
        "train_cpu_s_main_process": time.process_time() - c0,
        "descriptor_size": int(hog.getDescriptorSize()),
    }
    return ActorDetector(p, model.weights, model.bias, reg, platt, info)


# ----------------------------------------------------------------------------- scoring


def evaluate_detector(
    model: ActorDetector,
    images: Sequence[LabelledImage],
    iou_threshold: float = 0.5,
    map_fn: Callable[..., list[Any]] | None = None,
) -> dict[str, Any]:
    """Precision and recall at ``iou_threshold`` of the detections at the model's
    confidence, average precision over all confidences (VOC all-point), and the mean IOU
    of the best detection per image with a usable actor (0 when none), over ``images``."""
    p = model.params
    t0 = time.perf_counter()
    per_image = (map_fn or _serial_map)(
        _scored_detections, [(model, im, iou_threshold) for im in images]
    )
    records = [(conf, right) for dets, _, _ in per_image for _, conf, right in dets]
    n_truth = sum(int(usable) for _, usable, _ in per_image)
    best_ious = [best for _, usable, best in per_image if usable]
    at = [r for c, r in records if c >= p.confidence]
    tp = int(sum(at))
    precision = tp / len(at) if at else 0.0
    recall = tp / n_truth if n_truth else 0.0
    return {
        "images": len(images),
        "actors": n_truth,
        "detections_at_confidence": len(at),
        "true_positives": tp,
        "precision": precision,
        "recall": recall,
        "average_precision": average_precision(records, n_truth),
        "mean_best_iou": float(np.mean(best_ious)) if best_ious else 0.0,
        "confidence": p.confidence,
        "iou_threshold": iou_threshold,
        "wall_ms_per_image": 1e3 * (time.perf_counter() - t0) / max(len(images), 1),
    }


def average_precision(records: Sequence[tuple[float, bool]], n_truth: int) -> float:
    """VOC all-point average precision of (confidence, right) detections against
    ``n_truth`` objects: the area under the precision envelope over recall."""
    if n_truth == 0 or not records:
        return 0.0
    order = sorted(range(len(records)), key=lambda i: -records[i][0])
    right = np.array([records[i][1] for i in order], float)
    tp = np.cumsum(right)
    prec = tp / np.arange(1, len(right) + 1)
    rec = tp / n_truth
    mrec = np.concatenate([[0.0], rec, [1.0]])
    mpre = np.concatenate([[0.0], prec, [0.0]])
    for i in range(len(mpre) - 2, -1, -1):
        mpre[i] = max(mpre[i], mpre[i + 1])
    idx = np.nonzero(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1]))


# ----------------------------------------------------------------------------- cache


def cache_dir() -> Path:
    """Where trained models live: ``$DARHP_CACHE_DIR``, else ``$XDG_CACHE_HOME/darhp``,
    else ``~/.cache/darhp``; models under its ``detector/``."""
    root = os.environ.get("DARHP_CACHE_DIR")
    if root:
        return Path(root) / "detector"
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "darhp" / "detector"


@functools.lru_cache(maxsize=8)
def model_key(spec: TrainingSpec, params: DetectorParams) -> str:
    """A hash of the recipe, of this file's source and of what the world looks like: the
    first training image of each scene kind, rendered now (about a second). A change of the
    scenes, the actor or the footage camera that shows in those images, or of the recipe or
    the training code, gets a new model; a refactoring that renders the same does not."""
    h = hashlib.sha256()
    h.update(json.dumps([FORMAT_VERSION, asdict(spec), asdict(params)], sort_keys=True).encode())
    h.update(Path(__file__).read_bytes())
    for kind in spec.kinds:
        seed = next((s for s in spec.train_seeds if scene_kind(s, spec.kinds) == kind), None)
        if seed is None:
            continue
        for im in scene_images(
            seed,
            1,
            kind=kind,
            sampling_seed=spec.seed,
            width_px=spec.width_px,
            height_px=spec.height_px,
            hfov_deg=spec.hfov_deg,
            views=spec.views,
        ):
            h.update(im.rgb.tobytes())
            h.update(repr(im.box).encode())
    return h.hexdigest()[:16]


def model_path(spec: TrainingSpec, params: DetectorParams) -> Path:
    return cache_dir() / f"actor-hog-{model_key(spec, params)}.npz"


def train_from_spec(
    spec: TrainingSpec,
    params: DetectorParams | None = None,
    *,
    map_fn: Callable[..., list[Any]] | None = None,
    progress: Callable[[str], None] | None = None,
) -> ActorDetector:
    """Render the training and calibration images of ``spec`` and train on them."""
    p = params or DetectorParams()
    say = progress or (lambda _m: None)
    t0 = time.perf_counter()
    cam = {"width_px": spec.width_px, "height_px": spec.height_px, "hfov_deg": spec.hfov_deg}
    common: dict[str, Any] = {
        "kinds": spec.kinds,
        "sampling_seed": spec.seed,
        "views": spec.views,
        "map_fn": map_fn,
        **cam,
    }
    imgs = footage_images(spec.images, spec.train_seeds, **common)
    cal = footage_images(spec.calibration_images, spec.calibration_seeds, **common)
    render_s = time.perf_counter() - t0
    say(f"rendered {len(imgs)} training and {len(cal)} calibration images in {render_s:.0f} s")
    model = train(imgs, cal, p, seed=spec.seed, progress=say, map_fn=map_fn)
    info = dict(model.info)
    info.update({"render_wall_s": render_s, "spec": asdict(spec)})
    return ActorDetector(
        model.params, model.weights, model.bias, model.regressor, model.platt, info
    )


def load_or_train(
    spec: TrainingSpec | None = None,
    params: DetectorParams | None = None,
    *,
    retrain: bool = False,
    map_fn: Callable[..., list[Any]] | None = None,
    progress: Callable[[str], None] | None = None,
) -> tuple[ActorDetector, Path, bool]:
    """(model, its cache path, whether it was trained now): the cached model of this
    recipe, trained and cached first if there is none (or ``retrain``)."""
    spec = spec or TrainingSpec()
    p = params or DetectorParams()
    path = model_path(spec, p)
    if path.exists() and not retrain:
        try:
            return ActorDetector.load(path), path, False
        except DetectorError as exc:
            log.warning("%s; retraining", exc)
    model = train_from_spec(spec, p, map_fn=map_fn, progress=progress)
    model.save(path)
    return model, path, True


# ----------------------------------------------------------------------------- command


@functools.lru_cache(maxsize=4)
def _cached_model(path: str, mtime_ns: int) -> ActorDetector:
    return ActorDetector.load(path)


def default_model(spec: TrainingSpec | None = None) -> ActorDetector:
    """The model of ``spec`` (default: the paper's recipe), once per process: loaded from
    the cache, trained and cached first if missing. ``$DARHP_DETECTOR_MODEL`` names a
    model file to use instead."""
    override = os.environ.get("DARHP_DETECTOR_MODEL")
    if override:
        path = Path(override)
    else:
        spec = spec or TrainingSpec()
        path = model_path(spec, DetectorParams())
        if not path.exists():
            log.warning("no cached detector model at %s: training it now (minutes)", path)
            load_or_train(spec)
    try:
        return _cached_model(str(path), path.stat().st_mtime_ns)
    except OSError as exc:
        raise DetectorError(f"cannot read detector model {path}: {exc}") from exc
