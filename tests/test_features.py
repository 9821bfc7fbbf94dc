"""The DINO input keeps the view's aspect ratio: a disc stays a disc."""

from __future__ import annotations

import numpy as np
import pytest

from stages import features

#: Allowed difference, in model-input pixels, between a disc's width and height.
DISC_ROUND_TOL_PX = 1.5


def disc_view(w=682, h=512, r=150):
    yy, xx = np.mgrid[0:h, 0:w]
    mask = (xx - w * 0.6) ** 2 + (yy - h * 0.45) ** 2 <= r**2
    img = np.zeros((h, w, 3), np.uint8)
    img[mask] = (200, 180, 90)
    return img, mask


def extent(x: np.ndarray) -> tuple[float, float]:
    """(width, height) of the object in a preprocessed (3, S, S) input, sub-pixel by coverage."""
    black = ((0 - np.array(features.IMAGENET_MEAN)) / np.array(features.IMAGENET_STD)).astype(np.float32)
    red = (200 / 255 - features.IMAGENET_MEAN[0]) / features.IMAGENET_STD[0]
    cover = np.clip(np.abs(x[0] - black[0]) / np.abs(red - black[0]), 0, 1)
    return float(cover.sum(axis=1).max()), float(cover.sum(axis=0).max())


@pytest.mark.parametrize("size", [224, 64])
def test_a_disc_stays_a_disc(size):
    img, mask = disc_view()
    x = features.preprocess([img], [mask], size, "pad")[0]
    assert x.shape == (3, size, size)
    w, h = extent(x)
    assert abs(w - h) <= DISC_ROUND_TOL_PX, (w, h)
    assert w == pytest.approx(2 * 150 * size / 682, abs=DISC_ROUND_TOL_PX)
    # the old squash distorts it by the image's aspect ratio: the test can fail
    ws, hs = extent(features.preprocess([img], [mask], size, "squash")[0])
    assert hs / ws == pytest.approx(682 / 512, rel=0.05)


def test_patch_mask_follows_the_padded_geometry():
    _img, mask = disc_view()
    pm = features.patch_masks([mask], 224, 16, "pad").reshape(14, 14)
    rows, cols = np.nonzero(pm)
    assert abs((rows.max() - rows.min()) - (cols.max() - cols.min())) <= 1
    # the top and bottom padding rows hold no object
    pad_rows = int((224 - round(512 * 224 / 682)) / 2) // 16
    assert not pm[:pad_rows].any() and not pm[14 - pad_rows :].any()
