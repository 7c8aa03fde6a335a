"""Report writing shared by ``darhp evaluate`` and ``darhp demo``: plots (matplotlib, Agg
backend), MP4 footage (``cv2.VideoWriter`` with the ``mp4v`` codec), Markdown and JSON tables.

Images are RGB uint8 (H, W, 3); boxes are ``(x, y, w, h)`` pixels. Positions are ENU metres
(the top-down plots show x east to the right and y north up).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

Box = tuple[float, float, float, float]

# distinct RGB colours for drawn boxes, by tracker name (truth is white)
BOX_COLOURS: dict[str, tuple[int, int, int]] = {
    "truth": (255, 255, 255),
    "KCF": (255, 60, 60),
    "CSRT": (60, 220, 60),
    "MIL": (80, 140, 255),
    "CamShift": (255, 200, 0),
    "ColorDetector": (255, 0, 255),
    "Detector": (0, 230, 230),
}


class ReportError(OSError):
    """A report file could not be written (e.g. no MP4 encoder)."""


# ----------------------------------------------------------------------------- images


def draw_boxes(
    rgb: np.ndarray,
    boxes: Mapping[str, Box | None],
    *,
    caption: str | None = None,
    legend: bool = True,
) -> np.ndarray:
    """A copy of ``rgb`` with each named box drawn in its colour (``BOX_COLOURS``; the key
    ``"truth"`` is white) and an optional caption line at the top."""
    img = np.ascontiguousarray(np.asarray(rgb, dtype=np.uint8).copy())
    h = img.shape[0]
    scale = max(0.3, h / 600.0)
    for i, (name, box) in enumerate(boxes.items()):
        colour = BOX_COLOURS.get(name, (200, 200, 200))
        if box is not None:
            x, y, w, bh = (int(round(float(v))) for v in box)
            cv2.rectangle(img, (x, y), (x + w - 1, y + bh - 1), colour, 1 if name != "truth" else 2)
        if legend:
            cv2.putText(
                img,
                name,
                (4, h - 6 - int(12 * i * scale * 2.2)),
                cv2.FONT_HERSHEY_SIMPLEX,
                scale,
                colour,
                1,
                cv2.LINE_AA,
            )
    if caption:
        caption = caption.replace("λ", "lambda")  # OpenCV's Hershey fonts are ASCII only
        cv2.putText(
            img,
            caption,
            (4, int(14 * scale * 2)),
            cv2.FONT_HERSHEY_SIMPLEX,
            scale,
            (255, 255, 255),
            1,
            cv2.LINE_AA,
        )
    return img


def side_by_side(left: np.ndarray, right: np.ndarray, gap_px: int = 4) -> np.ndarray:
    """Two RGB images next to each other (the shorter padded black at the bottom)."""
    h = max(left.shape[0], right.shape[0])

    def pad(a: np.ndarray) -> np.ndarray:
        if a.shape[0] == h:
            return a
        return np.vstack([a, np.zeros((h - a.shape[0], a.shape[1], 3), np.uint8)])

    return np.hstack([pad(left), np.zeros((h, gap_px, 3), np.uint8), pad(right)])


def write_mp4(path: str | Path, frames: Iterable[np.ndarray], fps: float) -> int:
    """Write RGB frames to an MP4 (``mp4v``); returns the frame count.

    Every frame must have the size of the first (odd sizes are padded to even).
    Raises ``ReportError`` if the encoder cannot be opened or no frame was given.
    """
    path = Path(path)
    writer: cv2.VideoWriter | None = None
    size: tuple[int, int] | None = None
    n = 0
    try:
        for f in frames:
            img = np.asarray(f, dtype=np.uint8)
            if img.shape[0] % 2 or img.shape[1] % 2:
                img = np.pad(img, ((0, img.shape[0] % 2), (0, img.shape[1] % 2), (0, 0)))
            if writer is None:
                size = (img.shape[1], img.shape[0])
                writer = cv2.VideoWriter(
                    str(path), cv2.VideoWriter.fourcc(*"mp4v"), float(fps), size
                )
                if not writer.isOpened():
                    raise ReportError(f"cannot open an mp4v video writer for {path}")
            elif (img.shape[1], img.shape[0]) != size:
                raise ValueError(
                    f"frame {n} has size {img.shape[1]}x{img.shape[0]}; expected {size}"
                )
            writer.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            n += 1
    finally:
        if writer is not None:
            writer.release()
    if n == 0:
        raise ReportError(f"no frames to write to {path}")
    return n


# ----------------------------------------------------------------------------- plots


def _finish(fig: Any, path: str | Path) -> Path:
    path = Path(path)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_topdown(
    path: str | Path,
    paths_enu_m: Mapping[str, np.ndarray],
    *,
    background_xyz: np.ndarray | None = None,
    background_rgb: np.ndarray | None = None,
    actor_enu_m: np.ndarray | None = None,
    max_points: int = 30_000,
    seed: int = 0,
    title: str = "top-down paths",
) -> Path:
    """Top-down (x east, y north) plot of drone paths (each (N, 3)) over the map cloud
    (subsampled to ``max_points``, drawn in its own colours, lowest points first so that
    tall structures stay visible) and the actor's path."""
    fig, ax = plt.subplots(figsize=(7, 7))
    if background_xyz is not None and len(background_xyz):
        xyz = np.asarray(background_xyz)
        idx = np.arange(len(xyz))
        if len(idx) > max_points:
            idx = np.random.default_rng(seed).choice(len(xyz), max_points, replace=False)
        idx = idx[np.argsort(xyz[idx, 2])]
        colours = None if background_rgb is None else np.asarray(background_rgb)[idx] / 255.0
        ax.scatter(
            xyz[idx, 0],
            xyz[idx, 1],
            s=1.0,
            c=colours if colours is not None else "0.7",
            marker="s",
            linewidths=0,
            rasterized=True,
        )
    styles = ["tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange", "tab:cyan"]
    if actor_enu_m is not None and len(actor_enu_m):
        a = np.asarray(actor_enu_m)
        ax.plot(a[:, 0], a[:, 1], color="k", lw=2.0, ls="--", label="actor")
        ax.plot(a[0, 0], a[0, 1], "ko", ms=5)
    for i, (label, p) in enumerate(paths_enu_m.items()):
        p = np.asarray(p)
        if not len(p):
            continue
        c = styles[i % len(styles)]
        ax.plot(p[:, 0], p[:, 1], color=c, lw=1.8, label=label)
        ax.plot(p[0, 0], p[0, 1], "o", color=c, ms=5)
    ax.set_aspect("equal")
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    return _finish(fig, path)


def plot_series(
    path: str | Path,
    series: Mapping[str, tuple[np.ndarray, np.ndarray]],
    *,
    ylabel: str,
    title: str,
    xlabel: str = "time [s]",
    ylim: tuple[float, float] | None = None,
) -> Path:
    """One axis with a line per named series ``(t (N,), y (N,))``."""
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for label, (t, y) in series.items():
        ax.plot(np.asarray(t), np.asarray(y), lw=1.3, label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    if ylim is not None:
        ax.set_ylim(*ylim)
    ax.grid(True, alpha=0.3)
    if series:
        ax.legend(loc="best", fontsize=8)
    return _finish(fig, path)


def plot_panels(
    path: str | Path,
    panels: Mapping[str, Mapping[str, tuple[np.ndarray, np.ndarray]]],
    *,
    ylabel: str,
    title: str,
    xlabel: str = "time [s]",
    ylim: tuple[float, float] | None = None,
    ncols: int = 2,
) -> Path:
    """A grid of axes, one per panel (e.g. per tracker), each with a line per series (e.g.
    per lambda)."""
    n = max(1, len(panels))
    ncols = min(ncols, n)
    nrows = math.ceil(n / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(5 * ncols, 2.8 * nrows), squeeze=False)
    for k, (name, series) in enumerate(panels.items()):
        ax = axes[k // ncols][k % ncols]
        for label, (t, y) in series.items():
            ax.plot(np.asarray(t), np.asarray(y), lw=1.2, label=label)
        ax.set_title(name, fontsize=10)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        if ylim is not None:
            ax.set_ylim(*ylim)
        ax.grid(True, alpha=0.3)
        if series:
            ax.legend(loc="best", fontsize=7)
    for k in range(n, nrows * ncols):
        axes[k // ncols][k % ncols].axis("off")
    fig.suptitle(title)
    return _finish(fig, path)


# ----------------------------------------------------------------------------- tables


def to_jsonable(obj: Any) -> Any:
    """Convert numpy scalars/arrays, tuples and paths into JSON types; NaN/inf -> None."""
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return [to_jsonable(v) for v in obj.tolist()]
    if isinstance(obj, np.generic):
        return to_jsonable(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_json(path: str | Path, obj: Any) -> Path:
    """Write ``obj`` (after ``to_jsonable``) as indented JSON."""
    path = Path(path)
    path.write_text(json.dumps(to_jsonable(obj), indent=2) + "\n")
    return path


def fmt(v: Any, digits: int = 3) -> str:
    """A table cell: floats to ``digits`` decimals, None/NaN as a dash."""
    if v is None:
        return "-"
    if isinstance(v, float | np.floating):
        return "-" if not math.isfinite(float(v)) else f"{float(v):.{digits}f}"
    return str(v)


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[Any]], digits: int = 3) -> str:
    """A GitHub Markdown table."""
    head = "| " + " | ".join(headers) + " |"
    sep = "|" + "|".join("---" for _ in headers) + "|"
    body = ["| " + " | ".join(fmt(c, digits) for c in r) + " |" for r in rows]
    return "\n".join([head, sep, *body])


def text_table(headers: Sequence[str], rows: Sequence[Sequence[Any]], digits: int = 3) -> str:
    """A plain aligned text table for the terminal."""
    cells = [list(headers)] + [[fmt(c, digits) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    lines = [
        "  ".join(c.rjust(w) if j else c.ljust(w) for j, (c, w) in enumerate(zip(r, widths)))
        for r in cells
    ]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)
