"""Where each input image lands in a model's grid: the resize / crop / pad of the
upstream image loaders, as plain geometry, so our masks go through exactly what
the images went through.

The model backends hand our masked images to the package's own loader
(``mapanything.utils.image.load_images``,
``vggt.utils.load_fn.load_and_preprocess_images``) and read the model's output
on the loader's grid. A mask stretched to that grid is wrong wherever the
loader cropped or padded: portraits (cropped to 518 rows by VGGT), and sets
whose aspect differs from the one MapAnything picks from the *average* aspect
of all views (a phone set mixing orientations). Here the same geometry is
computed from the image sizes and applied to the masks; the adapters check the
loader's output shape against it, so an upstream change fails loudly instead of
shifting the masks.

The contract tests (``tests/test_model_contracts.py``) compare these placements
with the real loaders when the upstream source is importable.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: VGGT's loader: the width (crop mode) or the longest side (pad mode), in pixels.
VGGT_TARGET = 518
#: VGGT's and MapAnything's DINOv2 patch: output sides are multiples of it.
PATCH = 14
#: VGGT's loader modes.
VGGT_MODES = ("crop", "pad")

#: MapAnything's ``load_images(resize_mode="fixed_mapping", resolution_set=518)`` table:
#: aspect ratio (W / H) -> target (W, H); the closest key to the views' *average*
#: aspect picks one size for all views. (Data from ``mapanything.utils.image.RESOLUTION_MAPPINGS``;
#: the contract test checks it against upstream.)
MAPANYTHING_SIZES_518 = {
    1.000: (518, 518),
    1.321: (518, 392),
    1.542: (518, 336),
    1.762: (518, 294),
    2.056: (518, 252),
    3.083: (518, 168),
    0.757: (392, 518),
    0.649: (336, 518),
    0.567: (294, 518),
    0.486: (252, 518),
}
#: MapAnything's rescale factor is ``max(target / size) + 1e-8`` (so the floor never falls short).
MAPANYTHING_SCALE_EPS = 1e-8


@dataclass(frozen=True)
class Placement:
    """One image's path into the model grid: resize to ``resized``, cut the window
    at ``crop`` (its top-left corner in the resized image; negative: padding),
    giving ``out``.

    Attributes
    ----------
    size : (w, h) int
      The input image.
    resized : (w, h) int
      After the loader's resize.
    crop : (x, y) int
      Top-left of the output window in resized pixels; a negative offset pads.
    out : (w, h) int
      The model grid.
    """

    size: tuple[int, int]
    resized: tuple[int, int]
    crop: tuple[int, int]
    out: tuple[int, int]


def vggt_placements(sizes: list[tuple[int, int]], mode: str = "crop") -> list[Placement]:
    """VGGT's ``load_and_preprocess_images(paths, mode)`` geometry for images of ``sizes`` (w, h).

    crop: width to 518, height to the nearest multiple of 14, centre-cropped to 518
    rows when taller. pad: the longest side to 518, padded (white) to 518 x 518.
    Images of different shapes are then padded (white) to the largest height and
    width, centred."""
    if mode not in VGGT_MODES:
        raise ValueError(f"VGGT loader mode {mode!r}: one of {VGGT_MODES}")
    first = []
    for w, h in sizes:
        if mode == "pad" and h > w:
            nh, nw = VGGT_TARGET, round(w * (VGGT_TARGET / h) / PATCH) * PATCH
        else:
            nw, nh = VGGT_TARGET, round(h * (VGGT_TARGET / w) / PATCH) * PATCH
        x0, y0, ow, oh = 0, 0, nw, nh
        if mode == "crop" and nh > VGGT_TARGET:
            y0, oh = (nh - VGGT_TARGET) // 2, VGGT_TARGET
        if mode == "pad":
            x0, y0 = -((VGGT_TARGET - nw) // 2), -((VGGT_TARGET - nh) // 2)
            ow = oh = VGGT_TARGET
        first.append(((w, h), (nw, nh), (x0, y0), (ow, oh)))
    mw, mh = max(p[3][0] for p in first), max(p[3][1] for p in first)
    # the shared pad to the largest shape: centred (the left/top share is the floor half)
    return [Placement(s, r, (x0 - (mw - ow) // 2, y0 - (mh - oh) // 2), (mw, mh)) for s, r, (x0, y0), (ow, oh) in first]


def mapanything_target(sizes: list[tuple[int, int]]) -> tuple[int, int]:
    """MapAnything's one target (w, h) for all views: the table entry closest to
    the *average* aspect ratio of the views."""
    avg = sum(w / h for w, h in sizes) / len(sizes)
    return MAPANYTHING_SIZES_518[min(sorted(MAPANYTHING_SIZES_518), key=lambda k: abs(k - avg))]


def mapanything_placements(sizes: list[tuple[int, int]]) -> list[Placement]:
    """MapAnything's ``load_images`` geometry (``crop_resize_if_necessary`` without
    intrinsics): scale so the image covers the target, floor the size, centre-crop."""
    tw, th = mapanything_target(sizes)
    out = []
    for w, h in sizes:
        s = max(tw / w, th / h) + MAPANYTHING_SCALE_EPS
        rw, rh = int(np.floor(w * s)), int(np.floor(h * s))
        out.append(Placement((w, h), (rw, rh), ((rw - tw) // 2, (rh - th) // 2), (tw, th)))
    return out


def place_mask(mask: np.ndarray, p: Placement) -> np.ndarray:
    """``mask`` (h, w) bool through placement ``p``: (out_h, out_w) bool, False where padded.

    Nearest sampling at pixel centres, the geometry the image's own resampling
    follows (its filters differ only in how edges blur)."""
    h, w = mask.shape
    if (w, h) != p.size:
        raise ValueError(f"mask of {w}x{h} for an image of {p.size[0]}x{p.size[1]}")
    ow, oh = p.out
    # output pixel -> resized pixel -> source pixel (centre sampling)
    ry = np.arange(oh) + p.crop[1]
    rx = np.arange(ow) + p.crop[0]
    sy = np.floor((ry + 0.5) * h / p.resized[1]).astype(int)
    sx = np.floor((rx + 0.5) * w / p.resized[0]).astype(int)
    iny = (ry >= 0) & (ry < p.resized[1])
    inx = (rx >= 0) & (rx < p.resized[0])
    out = mask[np.clip(sy, 0, h - 1)][:, np.clip(sx, 0, w - 1)]
    return out & iny[:, None] & inx[None, :]


def resample_mask(mask: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """``mask`` on the model grid, to an output grid of another ``shape`` (h, w) (a
    head that predicts at a lower resolution): nearest at pixel centres."""
    if mask.shape == shape:
        return mask
    h, w = mask.shape
    sy = np.floor((np.arange(shape[0]) + 0.5) * h / shape[0]).astype(int)
    sx = np.floor((np.arange(shape[1]) + 0.5) * w / shape[1]).astype(int)
    return mask[sy][:, sx]


def check_grid(backend: str, got: tuple[int, int], placements: list[Placement]) -> None:
    """Fail when the loader's output grid (h, w) is not the one computed here: the
    upstream geometry changed and the masks would not line up."""
    want = (placements[0].out[1], placements[0].out[0])
    if tuple(got) != want:
        raise RuntimeError(
            f"{backend}: the image loader gave a {got[1]}x{got[0]} grid where volsurf's copy of "
            f"its geometry gives {want[1]}x{want[0]}: the upstream loader changed; update "
            "stages/reconstruct/loaders.py (tests/test_model_contracts.py checks it)"
        )
