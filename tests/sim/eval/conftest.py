"""Shared fixtures of the evaluation tests."""

from __future__ import annotations

import pytest

from darhp.sim.eval import detector as D

# few windows and a coarse pyramid: the smoke tests check the pipeline, not the accuracy
TINY_PARAMS = D.DetectorParams(
    jitter_copies=1, random_negatives=8, hard_negative_rounds=1, hard_negatives_per_image=4,
    min_actor_px=16.0, max_actor_px=70.0, scale_step=1.3,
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
