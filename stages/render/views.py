"""Per-view quality flags (coverage, clipping, black, saturated) and the mask QA of adopted photos."""

from __future__ import annotations

import numpy as np

DEFAULT_MIN_COVERAGE = 0.002
#: A view is "saturated" when more than this share of its mask's pixels is
#: white (255 in all channels): flagged and counted, never fixed or rejected.
SATURATED_VIEW_SHARE = 0.05


def view_flags(
    rgb: np.ndarray, mask: np.ndarray, min_coverage: float, saturated_flag_share: float = SATURATED_VIEW_SHARE
) -> dict:
    """Quality flags of one view: rgb (H, W, 3) uint8, mask (H, W) bool.

    ``saturated_share`` / ``black_share``: share of the mask's pixels at 255
    (resp. 0) in all channels (0 for an empty mask); ``saturated`` when the
    first is above ``saturated_flag_share``.
    """
    n = int(np.count_nonzero(mask))
    cov = n / mask.size
    border = bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    every, some = r & g & b, r | g | b  # 255 in every channel / above 0 in some (20x faster than rgb[mask])
    sat = float(np.count_nonzero(mask & (every == 255)) / n) if n else 0.0
    blk = float(np.count_nonzero(mask & (some == 0)) / n) if n else 0.0
    return {
        "coverage": cov,
        "empty": cov < min_coverage,
        "clipped": border,
        "black": not some.any(),
        "saturated_share": sat,
        "black_share": blk,
        "saturated": sat > saturated_flag_share,
    }


def mask_qa(mask: np.ndarray, min_coverage: float, max_border_share: float) -> tuple[float, str | None]:
    """(share of the image border inside the mask, QA flag): ``empty`` below
    ``min_coverage``, ``border`` when the mask holds most of the border (a
    segmenter that took the background), else None."""
    border = np.concatenate([mask[0], mask[-1], mask[1:-1, 0], mask[1:-1, -1]])
    share = float(border.mean()) if border.size else 0.0
    if mask.mean() < min_coverage:
        return share, "empty"
    return share, "border" if share > max_border_share else None
