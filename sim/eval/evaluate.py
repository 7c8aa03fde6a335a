"""``darhp evaluate``: the paper's validation, plain RHP (lambda = 0) vs DA-RHP (lambda = 20).

For each scene and each lambda the same mission is flown in sim time, in process
(``sim.eval.mission.run_mission``: the real ``RecedingHorizonPlanner`` and the simulated
vehicle's dynamics in lockstep, same seed, same world, same config except lambda). The
drone camera's footage is then rendered with sim's footage camera (``sim.eval.footage``, not
the planner's renderer) from the logged vehicle truth, with ground-truth actor boxes, and
the OpenCV trackers (KCF, CSRT, MIL, CamShift), the colour detector and the trained
actor detector ("Detector", ``sim.eval.detector``: HOG + linear SVM trained on 500 footage
images of training scenes, as the paper trained YOLOv3 and DSFD; detections at
confidence >= 0.5) run on it (``sim.eval.trackers``).

The runs are independent tasks (``sim.eval.parallel``): by default they go to a pool of one
process per core; ``--workers 1`` runs them here, ``--scheduler tcp://host:8786`` on a
Dask cluster. Each run is seeded by its own settings, so the results do not depend on
where or in which order they ran.

Outputs (``--out DIR``): ``results.json``, ``results.md``, ``paths_<scene>.png``,
``iou_<scene>.png``, ``speed_<scene>.png``, ``accel_<scene>.png``,
``detectability_<scene>.png``, ``footage_<scene>.mp4`` (the runs side by side with boxes).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

from . import report
from .mission import MissionConfig, MissionLog, flight_metrics, map_clearance_metrics, run_mission
from .trackers import ALL_TRACKER_NAMES, DETECTOR_NAME, TrackResult, run_trackers

log = logging.getLogger(__name__)

# The paper's Table I (IOU; detection IOU / AP; path length in metres).
PAPER_TABLE: dict[str, dict[str, Any]] = {
    "plain RHP": {
        "KCF": 0.0522,
        "CSR-DCF": 0.5175,
        "DSFD": "0.5332 / 0.3197",
        "YOLOv3": "0.5089 / 0.1879",
        "dist_m": 73,
    },
    "DA-RHP": {
        "KCF": 0.4663,
        "CSR-DCF": 0.5725,
        "DSFD": "0.8876 / 0.7313",
        "YOLOv3": "0.7042 / 0.3277",
        "dist_m": 91,
    },
}

NOT_REPRODUCED = (
    "YOLOv3 and DSFD (the paper's networks) are not reproduced; in their place Detector is a "
    "HOG + linear SVM actor detector trained the paper's way (500 footage images of training "
    "scenes from random viewpoints, single class, detections at confidence >= 0.5; "
    "`darhp evaluate train-detector`). ColorDetector is a colour back-projection detector."
)


@dataclass(frozen=True, slots=True)
class FootageFrame:
    """A rendered footage frame without its depth image: rgb (H, W, 3) uint8, actor_mask
    (H, W) bool, actor_box (x, y, w, h) px or None, t_s mission seconds."""

    rgb: np.ndarray
    actor_mask: np.ndarray
    actor_box: tuple[int, int, int, int] | None
    t_s: float


@dataclass(frozen=True, slots=True)
class EncodedFrame:
    """A footage frame kept for the video, JPEG-encoded (about 15 kB instead of 230 kB at
    320 x 240, so that a run's frames travel cheaply from a worker process): ``rgb``
    decodes it; ``actor_box`` and ``t_s`` as in ``FootageFrame``."""

    jpeg: bytes
    actor_box: tuple[int, int, int, int] | None
    t_s: float

    @classmethod
    def encode(cls, f: Any, quality: int = 90) -> EncodedFrame:
        import cv2

        ok, buf = cv2.imencode(
            ".jpg", cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
        )
        if not ok:
            raise ValueError("JPEG encoding of a footage frame failed")
        return cls(buf.tobytes(), f.actor_box, float(f.t_s))

    @property
    def rgb(self) -> np.ndarray:
        import cv2

        img = cv2.imdecode(np.frombuffer(self.jpeg, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError("a footage frame's JPEG does not decode")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


@dataclass(slots=True)
class RunResult:
    """One mission (one scene, one lambda) and what was measured on its footage."""

    scene: str
    lambda_detect: float
    metrics: dict[str, float]
    trackers: dict[str, TrackResult]
    detectability: np.ndarray  # (F,) per footage frame (0 where the actor is not visible)
    frame_t_s: np.ndarray
    visible_frac: float
    log: MissionLog
    frames: list[Any] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        rp = self.log.replans
        total = [r.timings_ms.get("total", r.wall_ms) for r in rp]
        wall = [r.wall_ms for r in rp]
        stages: dict[str, float] = {}
        for r in rp:
            for k, v in r.timings_ms.items():
                stages[k] = stages.get(k, 0.0) + float(v)
        det = self.detectability
        out: dict[str, Any] = {
            "lambda": self.lambda_detect,
            "scene": self.scene,
            **self.metrics,
            "detectability_mean": float(np.mean(det)) if det.size else 0.0,
            "detectability_min": float(np.min(det)) if det.size else 0.0,
            "actor_visible_frac": self.visible_frac,
            "frames": int(len(self.frame_t_s)),
            "replans": len(rp),
            "replan_ms_mean": float(np.mean(total)) if total else 0.0,
            "replan_ms_median": float(np.median(total)) if total else 0.0,
            "replan_ms_max": float(np.max(total)) if total else 0.0,
            "step_wall_ms_mean": float(np.mean(wall)) if wall else 0.0,
            "stage_ms_mean": {k: v / len(rp) for k, v in stages.items()} if rp else {},
            "replan_rate_hz": len(rp) / max(self.metrics.get("duration_s", 0.0), 1e-9),
            "planner_counters": self.log.planner_counters,
            "planner_errors": self.log.step_errors,
            "mission_wall_s": self.log.wall_s,
            "trackers": {
                name: {
                    "mean_iou": tr.mean_iou,
                    "frac_iou_ge_0_4": tr.frac_iou_ge(0.4),
                    "opencv_errors": tr.errors,
                }
                for name, tr in self.trackers.items()
            },
        }
        return out


# ----------------------------------------------------------------------------- pipeline


def _progress_bar(total: float, desc: str, unit: str, show: bool = True) -> Any:
    from tqdm import tqdm

    return tqdm(
        total=total,
        desc=desc,
        unit=unit,
        leave=False,
        disable=not (show and sys.stderr.isatty()),
        dynamic_ncols=True,
    )


def _note(text: str, show: bool = True) -> None:
    """A progress line on stderr when no progress bar is shown (not a TTY)."""
    if show and not sys.stderr.isatty():
        print(f"[evaluate] {text}", file=sys.stderr, flush=True)


def render_footage(
    world: Any, mlog: MissionLog, camera: Any, desc: str = "render", show: bool = True
) -> list[Any]:
    """Footage frames at the logged camera poses and times (``FootageFrame``: a
    ``sim.eval.footage.Frame`` without depth)."""
    frames = []
    with _progress_bar(len(mlog.frame_t_s), desc, "frame", show) as bar:
        for t, pose in zip(mlog.frame_t_s, mlog.cam_poses):
            f = camera.render(world, pose, float(t))
            # keep what the trackers and the metric read; the depth image would double the
            # memory of a 60 s footage (about 300 kB per 320 x 240 frame)
            frames.append(FootageFrame(f.rgb, f.actor_mask, f.actor_box, float(t)))
            bar.update(1)
    return frames


def footage_detectability(frames: Sequence[Any], params: Any = None) -> tuple[np.ndarray, float]:
    """(per-frame variance ratio of the footage with its true actor mask, fraction of
    frames with the actor visible). Frames without actor or background pixels score 0
    (as the planner scores an absent actor)."""
    from ...planner.detectability import variance_ratio

    out = np.zeros(len(frames))
    visible = 0
    for i, f in enumerate(frames):
        mask = np.asarray(f.actor_mask, dtype=bool)
        if not mask.any():
            continue
        visible += 1
        try:
            kw = {} if params is None else {"params": params}
            out[i] = float(variance_ratio(f.rgb, mask, **kw))
        except ValueError as exc:
            log.debug("frame %d: detectability undefined (%s); scored 0", i, exc)
    return out, visible / max(len(frames), 1)


def evaluate_run(
    world: Any,
    scene: str,
    planner_config: Any,
    mcfg: MissionConfig,
    lam: float,
    camera: Any,
    tracker_names: Sequence[str],
    keep_frames: bool = True,
    detector: Any = None,
    show: bool = True,
) -> RunResult:
    """Fly, render, track and measure one (scene, lambda). ``detector``: the
    ``sim.eval.detector.ActorDetector`` the "Detector" tracker uses (default: the cached
    model); ``keep_frames`` keeps JPEG-encoded frames for the video; ``show``: progress."""
    label = f"{scene} lambda={lam:g}"
    t0 = time.perf_counter()
    _note(f"{label}: flying {mcfg.duration_s:g} s (sim time)", show)
    with _progress_bar(mcfg.duration_s, f"fly {label}", "s", show) as bar:
        last = [0.0]

        def tick(t: float) -> None:
            bar.update(t - last[0])
            last[0] = t

        mlog = run_mission(world, planner_config, mcfg, lambda_detect=lam, progress=tick)
    _note(
        f"{label}: flown in {mlog.wall_s:.0f} s, {len(mlog.replans)} replans; rendering "
        f"{len(mlog.frame_t_s)} frames",
        show,
    )
    frames = render_footage(world, mlog, camera, desc=f"render {label}", show=show)
    _note(f"{label}: rendered; running {', '.join(tracker_names)}", show)
    det, visible = footage_detectability(frames, getattr(planner_config, "detectability", None))
    with _progress_bar(len(tracker_names), f"track {label}", "tracker", show) as bar:
        tracks = run_trackers(
            frames, tracker_names, progress=lambda _n: bar.update(1), detector=detector
        )
    _note(f"{label}: done in {time.perf_counter() - t0:.0f} s", show)
    # distance to the actor's centre (the view spheres' centre, r_d away when on the sphere)
    centre = mlog.actor_p_enu_m + np.array([0.0, 0.0, planner_config.view_sphere.target_height_m])
    metrics = flight_metrics(mlog.t_s, mlog.p_enu_m, mlog.v_enu_m_s, mlog.a_enu_m_s2, centre)
    metrics.update(
        map_clearance_metrics(
            mlog.p_enu_m, world.background.xyz, float(getattr(planner_config, "clearance_m", 0.0))
        )
    )
    return RunResult(
        scene,
        float(lam),
        metrics,
        tracks,
        det,
        mlog.frame_t_s,
        visible,
        mlog,
        [EncodedFrame.encode(f) for f in frames] if keep_frames else [],
    )


@dataclass(frozen=True, slots=True)
class RunTask:
    """One (scene, lambda) run as a task a worker process can do alone: the scene is
    rebuilt from its seed (or file) in the worker, once per process."""

    scene: str
    seed: int | None
    scene_file: str | None
    scene_kind: str
    points: int
    duration_s: float
    planner_config: Any
    mission: MissionConfig
    lambda_detect: float
    camera: tuple[int, int, float]  # footage width_px, height_px, hfov_deg
    tracker_names: tuple[str, ...]
    keep_frames: bool
    detector: Any = None
    show: bool = True


@functools.lru_cache(maxsize=1)
def _task_world(
    seed: int | None, scene_file: str | None, kind: str, points: int, duration_s: float
) -> Any:
    """A task's world, built once per process (a scene's runs share it)."""
    from ..world.world import load_world, make_world

    if scene_file is not None:
        return load_world(scene_file)
    assert seed is not None
    return make_world(seed=seed, points=points, duration_s=max(duration_s, 1.0), kind=kind)


def run_task(task: RunTask) -> RunResult:
    """``evaluate_run`` of one task (what the pool and the cluster workers run)."""
    from .footage import FootageCamera

    world = _task_world(task.seed, task.scene_file, task.scene_kind, task.points, task.duration_s)
    w, h, fov = task.camera
    return evaluate_run(
        world,
        task.scene,
        task.planner_config,
        task.mission,
        task.lambda_detect,
        FootageCamera(w, h, fov),
        task.tracker_names,
        keep_frames=task.keep_frames,
        detector=task.detector,
        show=task.show,
    )


def win_rates(summaries: Sequence[dict[str, Any]], lambdas: Sequence[float]) -> dict[str, Any]:
    """Per tracker (and for detectability and mean IOU over trackers): the fraction of
    scenes where the largest lambda beats lambda = min (ties count half)."""
    lo, hi = min(lambdas), max(lambdas)
    by_scene: dict[str, dict[float, dict[str, Any]]] = {}
    for s in summaries:
        by_scene.setdefault(s["scene"], {})[s["lambda"]] = s
    pairs = [(d[lo], d[hi]) for d in by_scene.values() if lo in d and hi in d]
    if not pairs or lo == hi:
        return {}

    def rate(key: Any) -> float:
        w = 0.0
        for a, b in pairs:
            va, vb = key(a), key(b)
            w += 1.0 if vb > va else (0.5 if vb == va else 0.0)
        return w / len(pairs)

    out: dict[str, Any] = {"scenes": len(pairs), "lambda_plain": lo, "lambda_da": hi}
    names = list(pairs[0][0]["trackers"])
    out["mean_iou"] = {n: rate(lambda s, n=n: s["trackers"][n]["mean_iou"]) for n in names}
    out["all_trackers_mean_iou"] = rate(
        lambda s: np.mean([v["mean_iou"] for v in s["trackers"].values()])
    )
    out["detectability_mean"] = rate(lambda s: s["detectability_mean"])
    ratios = [
        b["travel_distance_m"] / a["travel_distance_m"]
        for a, b in pairs
        if a["travel_distance_m"] > 0
    ]
    out["travel_ratio_mean"] = float(np.mean(ratios)) if ratios else math.nan
    return out


# ----------------------------------------------------------------------------- tables


def _run_label(lam: float, lambdas: Sequence[float]) -> str:
    if lam == 0:
        return f"plain RHP (λ={lam:g})"
    return f"DA-RHP (λ={lam:g})" if lam == max(lambdas) else f"λ={lam:g}"


def tables(
    summaries: Sequence[dict[str, Any]], lambdas: Sequence[float], tracker_names: Sequence[str]
) -> tuple[list[str], list[list[Any]], list[str], list[list[Any]]]:
    """(IOU table headers, rows; motion table headers, rows) with the paper's rows."""
    h1 = [
        "run",
        "scene",
        *[f"{n} IOU" for n in tracker_names],
        *[f"{n} ≥0.4" for n in tracker_names],
        "dist [m]",
    ]
    r1: list[list[Any]] = []
    for s in summaries:
        r1.append(
            [
                _run_label(s["lambda"], lambdas),
                s["scene"],
                *[s["trackers"][n]["mean_iou"] for n in tracker_names],
                *[s["trackers"][n]["frac_iou_ge_0_4"] for n in tracker_names],
                round(s["travel_distance_m"], 1),
            ]
        )
    for name, row in PAPER_TABLE.items():
        # the paper's trained detectors stand beside ours: its YOLOv3 IOU (of IOU / AP)
        vals = {
            "KCF": row["KCF"],
            "CSRT": row["CSR-DCF"],
            "Detector": float(str(row["YOLOv3"]).split("/")[0]),
        }
        r1.append(
            [
                f"paper: {name}",
                "AirSim snow",
                *[vals.get(n, "-") for n in tracker_names],
                *["-" for _ in tracker_names],
                row["dist_m"],
            ]
        )
    h2 = [
        "run",
        "scene",
        "detect. mean",
        "detect. min",
        "visible",
        "speed mean/max [m/s]",
        "accel mean/max [m/s²]",
        "dist. to actor [m]",
        "min dist. to map [m]",
        "replans",
        "replan ms (median/max)",
    ]
    r2: list[list[Any]] = []
    for s in summaries:
        r2.append(
            [
                _run_label(s["lambda"], lambdas),
                s["scene"],
                s["detectability_mean"],
                s["detectability_min"],
                s["actor_visible_frac"],
                f"{s['speed_mean_m_s']:.2f} / {s['speed_max_m_s']:.2f}",
                f"{s['accel_mean_m_s2']:.2f} / {s['accel_max_m_s2']:.2f}",
                s.get("mean_distance_to_actor_m", math.nan),
                s.get("min_distance_to_map_m", math.nan),
                s["replans"],
                f"{s['replan_ms_median']:.0f} / {s['replan_ms_max']:.0f}",
            ]
        )
    return h1, r1, h2, r2


def markdown_report(
    summaries: Sequence[dict[str, Any]],
    lambdas: Sequence[float],
    tracker_names: Sequence[str],
    wins: dict[str, Any],
    setup: dict[str, Any],
) -> str:
    h1, r1, h2, r2 = tables(summaries, lambdas, tracker_names)
    lines = [
        "# darhp evaluate: plain RHP vs DA-RHP",
        "",
        "Mean IOU with the true actor box per tracker, fraction of frames with IOU ≥ 0.4, and "
        "path length. The paper's rows are its Table I (AirSim snow scene, 60 s); its detection "
        f"columns are DSFD {PAPER_TABLE['plain RHP']['DSFD']} → {PAPER_TABLE['DA-RHP']['DSFD']} and "
        f"YOLOv3 {PAPER_TABLE['plain RHP']['YOLOv3']} → {PAPER_TABLE['DA-RHP']['YOLOv3']} (IOU / AP); "
        "the Detector column of its rows shows YOLOv3's IOU.",
        "",
        report.markdown_table(h1, r1),
        "",
        "Footage detectability (variance ratio of each footage frame with its true mask; 0 when "
        "the actor is not visible), motion and planner timing:",
        "",
        report.markdown_table(h2, r2),
        "",
        f"**Not reproduced:** {NOT_REPRODUCED}",
        "",
    ]
    if wins:
        lines += [
            f"## Win rate of λ={wins['lambda_da']:g} over λ={wins['lambda_plain']:g} "
            f"({wins['scenes']} scenes)",
            "",
            report.markdown_table(
                ["tracker", "win rate (mean IOU)"],
                [[n, v] for n, v in wins["mean_iou"].items()]
                + [
                    ["mean over trackers", wins["all_trackers_mean_iou"]],
                    ["footage detectability", wins["detectability_mean"]],
                    ["travel ratio (DA / plain)", wins["travel_ratio_mean"]],
                ],
            ),
            "",
        ]
    lines += ["## Setup", "", "```json", json.dumps(report.to_jsonable(setup), indent=2), "```", ""]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- outputs


def write_scene_outputs(
    out: Path,
    scene: str,
    world: Any,
    runs: Sequence[RunResult],
    lambdas: Sequence[float],
    fps: float,
    video: bool = True,
) -> list[Path]:
    """Plots and the side-by-side footage of one scene's runs."""
    files: list[Path] = []
    tag = scene.replace("/", "_").replace(" ", "_")
    labels = {r.lambda_detect: _run_label(r.lambda_detect, lambdas) for r in runs}
    bg = world.background
    files.append(
        report.plot_topdown(
            out / f"paths_{tag}.png",
            {labels[r.lambda_detect]: r.log.p_enu_m for r in runs},
            background_xyz=np.asarray(bg.xyz),
            background_rgb=np.asarray(bg.rgb),
            actor_enu_m=runs[0].log.actor_p_enu_m,
            title=f"top-down paths, {scene}",
        )
    )
    names = list(runs[0].trackers)
    files.append(
        report.plot_panels(
            out / f"iou_{tag}.png",
            {
                n: {
                    labels[r.lambda_detect]: (
                        r.frame_t_s,
                        np.nan_to_num(r.trackers[n].iou, nan=0.0),
                    )
                    for r in runs
                }
                for n in names
            },
            ylabel="IOU",
            title=f"IOU over time, {scene}",
            ylim=(-0.02, 1.02),
        )
    )
    files.append(
        report.plot_series(
            out / f"speed_{tag}.png",
            {
                labels[r.lambda_detect]: (r.log.t_s, np.linalg.norm(r.log.v_enu_m_s, axis=1))
                for r in runs
            },
            ylabel="speed [m/s]",
            title=f"drone speed, {scene}",
        )
    )
    files.append(
        report.plot_series(
            out / f"accel_{tag}.png",
            {
                labels[r.lambda_detect]: (r.log.t_s, np.linalg.norm(r.log.a_enu_m_s2, axis=1))
                for r in runs
            },
            ylabel="|a| [m/s²]",
            title=f"drone acceleration, {scene}",
        )
    )
    files.append(
        report.plot_series(
            out / f"detectability_{tag}.png",
            {labels[r.lambda_detect]: (r.frame_t_s, r.detectability) for r in runs},
            ylabel="variance ratio",
            title=f"footage detectability, {scene}",
        )
    )
    if video and all(r.frames for r in runs):

        def frames_iter() -> Any:
            for i in range(min(len(r.frames) for r in runs)):
                imgs = []
                for r in runs:
                    f = r.frames[i]
                    boxes = {n: r.trackers[n].boxes[i] for n in names}
                    boxes["truth"] = f.actor_box
                    cap = f"{labels[r.lambda_detect]} t={r.frame_t_s[i]:.1f}s"
                    imgs.append(report.draw_boxes(f.rgb, boxes, caption=cap))
                img = imgs[0]
                for other in imgs[1:]:
                    img = report.side_by_side(img, other)
                yield img

        p = out / f"footage_{tag}.mp4"
        report.write_mp4(p, frames_iter(), fps)
        files.append(p)
    return files


# ----------------------------------------------------------------------------- the whole evaluation


@dataclass(frozen=True, slots=True)
class EvaluationSpec:
    """What ``evaluate`` flies and measures (``darhp evaluate`` builds it from its options).

    Attributes
    ----------
    out : report folder (created).
    planner : the planner config every run flies (``PlannerConfig``), lambda aside.
    mission : the mission of every run (duration, observations, footage rate, camera).
    lambdas : lambda values to fly per scene, in order (the first is the "plain" one).
    scenes : (name, seed) per scene; seed None with ``scene_file``.
    scene_file : a scene file (PLY/NPZ) to fly instead of generated scenes, or None.
    scene_kind : generated scenes: "snow" (the paper's), "mixed" or "camouflage"
        (``sim.world.scene.ALL_SCENE_KINDS``).
    points : background points of generated scenes.
    footage_px : (width_px, height_px, hfov_deg) of the footage camera.
    trackers : tracker names (``sim.eval.trackers.ALL_TRACKER_NAMES``).
    video : write the MP4 footage.
    detector_model : the Detector's model file, or None for the cached model of the paper's
        recipe (trained first, minutes, if missing).
    workers, scheduler : where the runs go (``sim.eval.parallel.TaskRunner``).
    """

    out: Path
    planner: Any
    mission: MissionConfig
    lambdas: tuple[float, ...]
    scenes: tuple[tuple[str, int | None], ...]
    scene_file: Path | None = None
    scene_kind: str = "snow"
    points: int = 200_000
    footage_px: tuple[int, int, float] = (320, 240, 120.0)
    trackers: tuple[str, ...] = ALL_TRACKER_NAMES
    video: bool = True
    detector_model: Path | None = None
    workers: int | None = None
    scheduler: str | None = None


def load_planner_config(path: Path | None) -> Any:
    """The ``[planner]`` table of a TOML file over the defaults (the defaults without one)."""
    from ...planner.config import PlannerConfig
    from ...util.config import from_mapping

    if path is None:
        return PlannerConfig()
    with open(path, "rb") as fh:
        data = tomllib.load(fh)
    return from_mapping(PlannerConfig, data.get("planner", {}), where="planner")


def _detector_model(spec: EvaluationSpec, runner: Any) -> Any:
    """The Detector's model: ``spec.detector_model``, else the cached model of the paper's
    recipe for this footage camera (trained first, with ``runner``'s workers, if missing)."""
    from . import detector as det

    if spec.detector_model is not None:
        return det.ActorDetector.load(spec.detector_model)
    width, height, hfov = spec.footage_px
    tspec = det.TrainingSpec(width_px=int(width), height_px=int(height), hfov_deg=float(hfov))
    path = det.model_path(tspec, det.DetectorParams())
    if not path.exists():
        _note(
            f"no trained detector for this camera yet: training it ({tspec.images} images; "
            f"minutes), cached at {path}"
        )
    model, path, _ = det.load_or_train(
        tspec,
        map_fn=lambda fn, items: list(runner.map(fn, items)),
        progress=lambda m: _note(f"detector: {m}"),
    )
    return model


def evaluate(spec: EvaluationSpec) -> dict[str, Any]:
    """Fly every scene at every lambda, run the trackers on the footage, and write the report
    (``results.json``, ``results.md`` and the per-scene plots and footage) into ``spec.out``.

    Returns
    -------
    ``{"runs": [RunResult.summary()...], "win_rate": win_rates(...) or {}, "setup": {...},
    "not_reproduced": NOT_REPRODUCED}``, as written to ``results.json``.

    Raises
    ------
    sim.eval.parallel.ParallelError, sim.eval.detector.DetectorError
        The workers failed, or the Detector's model could not be loaded or trained.
    """
    from .parallel import TaskRunner

    lambdas = list(spec.lambdas)
    tracker_names = list(spec.trackers)
    width, height, hfov = spec.footage_px
    out = spec.out
    out.mkdir(parents=True, exist_ok=True)
    t_wall = time.perf_counter()
    summaries: list[dict[str, Any]] = []
    with TaskRunner(spec.workers, spec.scheduler) as runner:
        model = _detector_model(spec, runner) if DETECTOR_NAME in tracker_names else None
        serial = runner.kind == "serial"
        tasks = [
            RunTask(
                scene,
                seed,
                None if seed is not None else str(spec.scene_file),
                str(spec.scene_kind),
                int(spec.points),
                float(spec.mission.duration_s),
                spec.planner,
                spec.mission,
                float(lam),
                (int(width), int(height), float(hfov)),
                tuple(tracker_names),
                spec.video,
                model,
                show=serial,
            )
            for scene, seed in spec.scenes
            for lam in lambdas
        ]
        if not serial:
            _note(f"{len(tasks)} runs on {runner.describe()}")
        pending: list[RunResult] = []
        with _progress_bar(len(tasks), "runs", "run", not serial) as bar:
            for task, run in zip(tasks, runner.map(run_task, tasks)):
                bar.update(1)
                _note(f"{task.scene} lambda={task.lambda_detect:g} done", not serial)
                pending.append(run)
                if len(pending) == len(lambdas):  # a scene's runs are all in
                    world = _task_world(
                        task.seed,
                        task.scene_file,
                        task.scene_kind,
                        task.points,
                        task.duration_s,
                    )
                    summaries += [r.summary() for r in pending]
                    write_scene_outputs(
                        out,
                        task.scene,
                        world,
                        pending,
                        lambdas,
                        spec.mission.footage_fps,
                        video=spec.video,
                    )
                    pending = []
        runner_info = runner.describe()
    wins = win_rates(summaries, lambdas) if len(lambdas) > 1 else {}
    setup = {
        "lambdas": lambdas,
        "mission": dataclasses.asdict(spec.mission),
        "planner": dataclasses.asdict(spec.planner),
        "footage": {
            "width_px": width,
            "height_px": height,
            "hfov_deg": hfov,
            "fps": spec.mission.footage_fps,
        },
        "points": spec.points,
        "scene_kind": spec.scene_kind,
        "scenes": [s for s, _ in spec.scenes],
        "runner": runner_info,
        "wall_s": time.perf_counter() - t_wall,
    }
    result = {"runs": summaries, "win_rate": wins, "setup": setup, "not_reproduced": NOT_REPRODUCED}
    report.write_json(out / "results.json", result)
    (out / "results.md").write_text(markdown_report(summaries, lambdas, tracker_names, wins, setup))
    return result
