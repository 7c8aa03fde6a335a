"""Fixtures of the evaluation tests: ``moving_rectangle`` (synthetic footage for tracker
tests, a coloured rectangle moving over a textured, differently coloured background, with
its exact box) and ``tiny_detector`` (a detector trained on a handful of footage images)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from darhp.sim.eval import detector as D

# few windows and a coarse pyramid: the smoke tests check the pipeline, not the accuracy
TINY_PARAMS = D.DetectorParams(
    jitter_copies=1,
    random_negatives=8,
    hard_negative_rounds=1,
    hard_negatives_per_image=4,
    min_actor_px=16.0,
    max_actor_px=70.0,
    scale_step=1.3,
)


@pytest.fixture(scope="session")
def tiny_detector(tmp_path_factory):
    """(model, its file, training images, calibration images): a detector trained on 6
    footage images of 2 training scenes and calibrated on 4 of 2 others (~10 s)."""
    imgs = D.footage_images(6, D.TRAIN_SEEDS[:2])
    cal = D.footage_images(4, D.CALIBRATION_SEEDS[:2])
    model = D.train(imgs, cal, TINY_PARAMS)
    path = model.save(tmp_path_factory.mktemp("detector") / "tiny.npz")
    return model, path, imgs, cal


@dataclass(frozen=True)
class SynthFrame:
    rgb: np.ndarray
    actor_mask: np.ndarray
    actor_box: tuple[int, int, int, int] | None


def _moving_rectangle(
    n_frames: int = 40,
    size: tuple[int, int] = (240, 320),
    box_wh: tuple[int, int] = (24, 36),
    step_px: tuple[int, int] = (2, 1),
    colour: tuple[int, int, int] = (220, 40, 40),
    seed: int = 0,
) -> list[SynthFrame]:
    """Frames (H, W) of a solid ``colour`` rectangle moving ``step_px`` (dx, dy) per frame
    from (40, 60) over a blue/green noise texture."""
    rng = np.random.default_rng(seed)
    h, w = size
    base = np.zeros((h, w, 3), np.uint8)
    noise = rng.integers(0, 80, size=(h // 8 + 1, w // 8 + 1, 3))
    tex = np.kron(noise, np.ones((8, 8, 1)))[:h, :w]
    base[..., 0] = 20 + tex[..., 0] // 4
    base[..., 1] = 90 + tex[..., 1]
    base[..., 2] = 110 + tex[..., 2]
    frames = []
    bw, bh = box_wh
    for i in range(n_frames):
        x = 40 + step_px[0] * i
        y = 60 + step_px[1] * i
        img = base.copy()
        img[y : y + bh, x : x + bw] = colour
        # a darker stripe gives the correlation trackers some structure
        img[y + bh // 3 : y + bh // 3 + 4, x : x + bw] = (120, 20, 20)
        mask = np.zeros((h, w), bool)
        mask[y : y + bh, x : x + bw] = True
        frames.append(SynthFrame(img, mask, (x, y, bw, bh)))
    return frames


@pytest.fixture(scope="session")
def moving_rectangle():
    """``moving_rectangle(n_frames, ...) -> list[SynthFrame]`` (see ``_moving_rectangle``)."""
    return _moving_rectangle
