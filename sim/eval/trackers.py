"""Visual trackers and a colour detector run on simulated footage, and IOU scoring.

Every tracker here is initialised on the first frame's true actor box and then sees only
the images (no re-initialisation), as in the paper's validation:

- ``KCF``, ``CSRT``, ``MIL``: OpenCV's trackers (KCF and CSRT come from opencv-contrib;
  ``cv2.legacy`` is used when a build only exposes them there).
- ``CamShift``: an RGB ratio histogram of the first box, back-projected on each frame and
  followed with ``cv2.CamShift``.
- ``ColorDetector``: a per-frame detector standing in for the paper's learning-based ones
  (YOLOv3, DSFD need trained weights and are not reproduced): the actor's colour model (a
  RGB ratio histogram of the first box against the whole first frame),
  back-projected, thresholded, cleaned and reduced to its largest blob. It keeps no state
  between frames.
- ``Detector``: the trained actor detector (``sim.eval.detector``: HOG + linear SVM trained on
  footage of training scenes, as the paper trained YOLOv3 and DSFD): on every frame, the
  most confident detection at confidence >= 0.5, else nothing. It ignores the initial box.

Boxes are ``(x, y, w, h)`` in pixels of the image (x = column of the left edge, y = row of
the top edge). Images are RGB uint8 (H, W, 3); OpenCV is fed BGR internally.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import cv2
import numpy as np

log = logging.getLogger(__name__)

Box = tuple[float, float, float, float]

TRACKER_NAMES: tuple[str, ...] = ("KCF", "CSRT", "MIL", "CamShift", "ColorDetector")
# ... and the trained detector, which needs a model (trained once and cached: sim.eval.detector)
DETECTOR_NAME = "Detector"
ALL_TRACKER_NAMES: tuple[str, ...] = (*TRACKER_NAMES, DETECTOR_NAME)


class TrackerError(RuntimeError):
    """A tracker could not be created or initialised (e.g. a missing OpenCV module)."""


def iou(a: Box | None, b: Box | None) -> float:
    """Intersection over union of two ``(x, y, w, h)`` boxes; 0 when either is ``None``
    or empty."""
    if a is None or b is None:
        return 0.0
    ax, ay, aw, ah = (float(v) for v in a)
    bx, by, bw, bh = (float(v) for v in b)
    if aw <= 0 or ah <= 0 or bw <= 0 or bh <= 0:
        return 0.0
    iw = min(ax + aw, bx + bw) - max(ax, bx)
    ih = min(ay + ah, by + bh) - max(ay, by)
    if iw <= 0 or ih <= 0:
        return 0.0
    inter = iw * ih
    return float(inter / (aw * ah + bw * bh - inter))


class FrameLike(Protocol):
    """What the trackers read from a footage frame (``sim.eval.footage.Frame`` fits)."""

    @property
    def rgb(self) -> np.ndarray: ...

    @property
    def actor_box(self) -> tuple[int, int, int, int] | None: ...


class Tracker(Protocol):
    """A single-target tracker: ``init`` on the first frame's box, then ``update``."""

    name: str

    def init(self, rgb: np.ndarray, box: Box) -> None: ...

    def update(self, rgb: np.ndarray) -> Box | None: ...


def _check_rgb(rgb: np.ndarray) -> np.ndarray:
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise ValueError(f"image has shape {a.shape} dtype {a.dtype}; expected (H, W, 3) uint8 RGB")
    return a


def _clip_box(
    box: Box | Sequence[int], width: int, height: int
) -> tuple[int, int, int, int] | None:
    x, y, w, h = (float(v) for v in box)
    x0 = int(np.clip(np.floor(x), 0, width - 1))
    y0 = int(np.clip(np.floor(y), 0, height - 1))
    x1 = int(np.clip(np.ceil(x + w), x0 + 1, width))
    y1 = int(np.clip(np.ceil(y + h), y0 + 1, height))
    if x1 - x0 < 1 or y1 - y0 < 1:
        return None
    return x0, y0, x1 - x0, y1 - y0


def _opencv_factory(name: str) -> Callable[[], object]:
    attr = f"Tracker{name}_create"
    for ns in (cv2, getattr(cv2, "legacy", None)):
        if ns is not None and hasattr(ns, attr):
            return getattr(ns, attr)
    raise TrackerError(
        f"OpenCV has no {attr} (needs opencv-contrib-python-headless; found cv2 {cv2.__version__})"
    )


class OpenCvTracker:
    """One of OpenCV's trackers (``KCF``, ``CSRT``, ``MIL``).

    A failed update returns ``None`` for that frame and the tracker keeps going; an OpenCV
    exception (e.g. its box left the image, or an initial box too small for its features,
    such as 1 x 1 px) ends the track and is counted in ``errors``: the tracker then reports
    nothing, as a lost tracker would. A tracker is not started on an initial box with a
    side under ``MIN_INIT_SIDE_PX`` (MIL would hang in OpenCV): counted the same way.
    """

    # the smallest initial box side each one starts on (measured with OpenCV 5.1: CSRT
    # raises on a 1-px side; MIL's init never returns on 4 x 4 or 1 x 30 px boxes)
    MIN_INIT_SIDE_PX = {"KCF": 1, "CSRT": 2, "MIL": 5}

    def __init__(self, name: str) -> None:
        self.name = name
        self._factory = _opencv_factory(name)
        self._tracker: object | None = None
        self.errors = 0

    def init(self, rgb: np.ndarray, box: Box) -> None:
        img = _check_rgb(rgb)
        b = _clip_box(box, img.shape[1], img.shape[0])
        if b is None:
            raise TrackerError(f"{self.name}: initial box {box} is empty inside the image")
        side = self.MIN_INIT_SIDE_PX.get(self.name, 1)
        if min(b[2], b[3]) < side:
            self._fail("cannot start", ValueError(f"initial box {b} has a side under {side} px"))
            return
        self._tracker = self._factory()
        try:
            self._tracker.init(cv2.cvtColor(img, cv2.COLOR_RGB2BGR), b)  # type: ignore[attr-defined]
        except cv2.error as exc:
            self._fail("could not start", exc)

    def _fail(self, what: str, exc: Exception) -> None:
        self.errors += 1
        log.warning(
            "%s tracker %s and stops: %s", self.name, what, str(exc).strip().splitlines()[-1]
        )
        self._tracker = None

    def update(self, rgb: np.ndarray) -> Box | None:
        if self._tracker is None:
            return None
        img = cv2.cvtColor(_check_rgb(rgb), cv2.COLOR_RGB2BGR)
        try:
            ok, box = self._tracker.update(img)  # type: ignore[attr-defined]
        except cv2.error as exc:
            self._fail("failed", exc)
            return None
        if not ok:
            return None
        return tuple(float(v) for v in box)  # type: ignore[return-value]


@dataclass(frozen=True, slots=True)
class ColorModelParams:
    """Colour model shared by CamShift and the colour detector: a 3-D RGB histogram, as the
    paper's detectability metric uses (hue is undefined for the white-clad actor, so the
    classic hue/saturation model is not used).

    Attributes
    ----------
    bins_per_channel : histogram bins per RGB channel.
    detect_threshold : back-projection threshold (0..255) of the colour detector.
    min_blob_px : smallest blob area (pixels) the detector reports.
    """

    bins_per_channel: int = 16
    detect_threshold: int = 64
    min_blob_px: int = 4


def _bin_index(rgb: np.ndarray, p: ColorModelParams) -> np.ndarray:
    """(H, W) flat RGB bin index of every pixel.

    Histograms are computed in numpy: OpenCV's Python binding passes a (b, b, b) float
    array to ``calcBackProject`` as a 2-D b-channel matrix, which silently drops the third
    dimension (seen with OpenCV 5.1).
    """
    b = p.bins_per_channel
    q = (rgb.astype(np.int32) * b) >> 8
    return (q[..., 0] * b + q[..., 1]) * b + q[..., 2]


def _rgb_hist(rgb: np.ndarray, mask: np.ndarray | None, p: ColorModelParams) -> np.ndarray:
    idx = _bin_index(rgb, p)
    if mask is not None:
        idx = idx[mask > 0]
    return np.bincount(idx.ravel(), minlength=p.bins_per_channel**3).astype(np.float64)


def _ratio_histogram(
    rgb: np.ndarray, box: tuple[int, int, int, int], p: ColorModelParams
) -> np.ndarray:
    """Object/frame likelihood ratio histogram (Swain and Ballard's ratio histogram), scaled
    so that its largest bin is 255: colours common in the whole frame are suppressed."""
    x, y, w, h = box
    obj_mask = np.zeros(rgb.shape[:2], np.uint8)
    obj_mask[y : y + h, x : x + w] = 255
    obj = _rgb_hist(rgb, obj_mask, p)
    scene = _rgb_hist(rgb, None, p)
    obj /= max(float(obj.sum()), 1.0)
    scene /= max(float(scene.sum()), 1.0)
    ratio = np.where(scene > 0, obj / np.maximum(scene, 1e-12), 0.0)
    top = float(ratio.max())
    if top > 0:
        ratio = np.minimum(ratio / top, 1.0)
    return np.round(ratio * 255.0).astype(np.uint8)


def _backproject(rgb: np.ndarray, hist: np.ndarray, p: ColorModelParams) -> np.ndarray:
    """(H, W) uint8 back-projection: each pixel's bin value of ``hist`` (0..255)."""
    return hist[_bin_index(rgb, p)]


class CamShiftTracker:
    """CamShift on the back-projection of the first box's RGB ratio histogram."""

    name = "CamShift"

    def __init__(self, params: ColorModelParams | None = None) -> None:
        self.params = params or ColorModelParams()
        self._hist: np.ndarray | None = None
        self._window: tuple[int, int, int, int] | None = None

    def init(self, rgb: np.ndarray, box: Box) -> None:
        img = _check_rgb(rgb)
        b = _clip_box(box, img.shape[1], img.shape[0])
        if b is None:
            raise TrackerError(f"CamShift: initial box {box} is empty inside the image")
        self._hist = _ratio_histogram(img, b, self.params)
        self._window = b

    def update(self, rgb: np.ndarray) -> Box | None:
        if self._hist is None or self._window is None:
            return None
        img = _check_rgb(rgb)
        prob = _backproject(img, self._hist, self.params)
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 10, 1.0)
        if (
            prob[
                self._window[1] : self._window[1] + self._window[3],
                self._window[0] : self._window[0] + self._window[2],
            ].sum()
            == 0
        ):
            # CamShift degenerates on an empty window; report the target lost this frame
            return None
        _, window = cv2.CamShift(prob, self._window, crit)
        b = _clip_box(window, img.shape[1], img.shape[0])
        if b is None or b[2] * b[3] <= 1:
            return None
        self._window = b
        return tuple(float(v) for v in b)  # type: ignore[return-value]


class ColorDetector:
    """Per-frame colour detection: back-projection of the actor's colour model, threshold,
    morphological opening, largest connected blob's bounding box (``None`` if none)."""

    name = "ColorDetector"

    def __init__(self, params: ColorModelParams | None = None) -> None:
        self.params = params or ColorModelParams()
        self._hist: np.ndarray | None = None
        self._kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))

    def init(self, rgb: np.ndarray, box: Box) -> None:
        img = _check_rgb(rgb)
        b = _clip_box(box, img.shape[1], img.shape[0])
        if b is None:
            raise TrackerError(f"ColorDetector: initial box {box} is empty inside the image")
        self._hist = _ratio_histogram(img, b, self.params)

    def update(self, rgb: np.ndarray) -> Box | None:
        if self._hist is None:
            return None
        img = _check_rgb(rgb)
        prob = _backproject(img, self._hist, self.params)
        _, mask = cv2.threshold(prob, self.params.detect_threshold, 255, cv2.THRESH_BINARY)
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, self._kernel)
        n, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        if n <= 1:
            return None
        areas = stats[1:, cv2.CC_STAT_AREA]
        k = int(np.argmax(areas)) + 1
        if stats[k, cv2.CC_STAT_AREA] < self.params.min_blob_px:
            return None
        x, y, w, h = (
            float(stats[k, i])
            for i in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT)
        )
        return (x, y, w, h)


class TruthTracker:
    """An oracle that replays given boxes (tests and sanity checks: its IOU is 1)."""

    name = "Truth"

    def __init__(self, boxes: Sequence[Box | None]) -> None:
        self._boxes = list(boxes)
        self._i = 0

    def init(self, rgb: np.ndarray, box: Box) -> None:
        self._i = 1

    def update(self, rgb: np.ndarray) -> Box | None:
        b = self._boxes[self._i] if self._i < len(self._boxes) else None
        self._i += 1
        return b


def make_tracker(
    name: str, params: ColorModelParams | None = None, detector: object | None = None
) -> Tracker:
    """A fresh tracker by name (one of ``ALL_TRACKER_NAMES``). ``Detector`` uses the
    ``sim.eval.detector.ActorDetector`` given as ``detector``, else the default model (loaded
    from the cache, trained first if missing)."""
    if name == DETECTOR_NAME:
        from .detector import Detector, default_model

        return Detector(detector if detector is not None else default_model())  # type: ignore[arg-type]
    if name in ("KCF", "CSRT", "MIL"):
        return OpenCvTracker(name)
    if name == "CamShift":
        return CamShiftTracker(params)
    if name == "ColorDetector":
        return ColorDetector(params)
    raise ValueError(f"unknown tracker {name!r}; expected one of {ALL_TRACKER_NAMES}")


@dataclass(slots=True)
class TrackResult:
    """One tracker's output on one footage.

    Attributes
    ----------
    name : tracker name.
    boxes : per frame, the tracker's box or ``None`` (lost / before init).
    iou : (F,) float64 IOU with the true box; NaN where the frame has no true box (actor
        out of view), and on frames before the tracker was initialised.
    init_frame : index of the frame the tracker was initialised on (first frame with a
        true box), or -1 if the actor never appears.
    errors : OpenCV exceptions caught.
    """

    name: str
    boxes: list[Box | None] = field(default_factory=list)
    iou: np.ndarray = field(default_factory=lambda: np.zeros(0))
    init_frame: int = -1
    errors: int = 0

    @property
    def mean_iou(self) -> float:
        """Mean IOU over frames with a true box after initialisation (0 if none)."""
        v = self.iou[np.isfinite(self.iou)]
        return float(v.mean()) if v.size else 0.0

    def frac_iou_ge(self, threshold: float = 0.4) -> float:
        """Fraction of scored frames with IOU >= ``threshold``."""
        v = self.iou[np.isfinite(self.iou)]
        return float(np.mean(v >= threshold)) if v.size else 0.0


def run_tracker(tracker: Tracker, frames: Sequence[FrameLike]) -> TrackResult:
    """Run ``tracker`` over ``frames``: init on the first frame with a true box, update on
    every later frame, score IOU against each frame's true box.

    The initialisation frame itself is scored with the init box (IOU 1), as the tracker
    was given it; a per-frame detector (``tracker.per_frame``) is scored on its own output
    on every frame from that one on. Frames without a true box are not scored (NaN).
    """
    res = TrackResult(tracker.name)
    n = len(frames)
    ious = np.full(n, np.nan)
    boxes: list[Box | None] = [None] * n
    start = next((i for i, f in enumerate(frames) if f.actor_box is not None), -1)
    res.init_frame = start
    if start >= 0:
        first = frames[start]
        assert first.actor_box is not None
        init_box: Box = tuple(float(v) for v in first.actor_box)  # type: ignore[assignment]
        tracker.init(first.rgb, init_box)
        per_frame = bool(getattr(tracker, "per_frame", False))
        if per_frame:
            boxes[start] = tracker.update(first.rgb)
            ious[start] = iou(boxes[start], init_box)
        else:
            boxes[start] = init_box
            ious[start] = 1.0
        for i in range(start + 1, n):
            b = tracker.update(frames[i].rgb)
            boxes[i] = b
            truth = frames[i].actor_box
            if truth is not None:
                ious[i] = iou(b, truth)
    res.boxes = boxes
    res.iou = ious
    res.errors = int(getattr(tracker, "errors", 0))
    return res


def run_trackers(
    frames: Sequence[FrameLike],
    names: Sequence[str] = TRACKER_NAMES,
    params: ColorModelParams | None = None,
    progress: Callable[[str], None] | None = None,
    detector: object | None = None,
) -> dict[str, TrackResult]:
    """Run each named tracker (a fresh instance) over the same footage (``detector``: the
    model ``Detector`` uses, see ``make_tracker``)."""
    out: dict[str, TrackResult] = {}
    for name in names:
        out[name] = run_tracker(make_tracker(name, params, detector), frames)
        if progress is not None:
            progress(name)
    return out
