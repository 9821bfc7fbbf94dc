"""``render.exposure``: the paper's light numbers as drawn (``paper``), or scaled per asset (``auto``).

VTK's Phong sum is linear in the lights: a pixel is ``ambient * c + sum_k I_k (diffuse * c * max(0, n.l_k)
+ specular * s_k)`` before it is clipped to [0, 1], so scaling the ambient coefficient and every light
intensity by one factor scales every unclipped pixel by it. ``auto`` renders a probe of the asset
(every view's camera at a quarter of the image size, lights at ``PROBE_SCALE``), estimates the 99th
percentile of object luminance under the paper's lights from it (divided by the probe's scale; the
probe is re-rendered darker while it still clips), and scales the lights by
``min(1, AUTO_P99_TARGET / p99)``: one factor per asset (a reconstructor matches views of one
exposure), recorded in the ``render`` row and in every view's row. Assets the paper's lights do not
clip keep them exactly (factor 1).
"""

from __future__ import annotations

import numpy as np

#: What ``render.exposure`` can be.
EXPOSURES = ("paper", "auto")
#: ``auto``: the 99th percentile of object luminance (0-1, Rec. 709 weights on the written values) aimed at.
AUTO_P99_TARGET = 0.95
#: The probe's light scale, and the factor it is divided by while its 99th percentile still clips.
PROBE_SCALE, PROBE_STEP, PROBE_TRIES = 0.25, 0.25, 3
#: The probe's image size, a share of the view's (at least ``PROBE_MIN_PX`` wide).
PROBE_SHARE, PROBE_MIN_PX = 0.25, 64
#: A probe luminance at or above this is taken as clipped.
PROBE_CLIP = 254.0 / 255.0
#: Rec. 709 luma weights.
LUMA = np.array([0.2126, 0.7152, 0.0722])


def scaled(light: dict, factor: float) -> dict:
    """The lighting dict with the ambient coefficient and every light intensity times ``factor``."""
    return {
        **light,
        "ambient": light["ambient"] * factor,
        "intensity": [float(i) * factor for i in light["intensity"]],
    }


def p99_luminance(renderer_cls, pieces, light: dict, cams: list[dict], cfg) -> float:
    """Estimated 99th percentile of object luminance of the asset's views under ``light`` (may exceed 1)."""
    w = max(PROBE_MIN_PX, int(round(cfg.width * PROBE_SHARE)))
    h = max(1, int(round(w * cfg.height / cfg.width)))
    scale = PROBE_SCALE
    for _ in range(PROBE_TRIES):
        r = renderer_cls(pieces, scaled(light, scale), w, h, cfg.opacity)
        try:
            lum = []
            for cam in cams:
                rgb, mask, _ = r.render({**cam, "shift": (0, 0)})
                lum.append(rgb[mask].astype(np.float64) @ LUMA / 255.0)
        finally:
            r.close()
        lum = np.concatenate(lum) if lum else np.zeros(0)
        if lum.size == 0:
            return 0.0
        p99 = float(np.percentile(lum, 99))
        if p99 < PROBE_CLIP:
            return p99 / scale
        scale *= PROBE_STEP
    return p99 / scale  # still clipped at the darkest probe: a lower bound


def choose(mode: str, renderer_cls, pieces, light: dict, cams: list[dict], cfg) -> tuple[float, float | None]:
    """(light factor, estimated p99 luminance under the paper's lights; None for ``paper``)."""
    if mode == "paper":
        return 1.0, None
    p99 = p99_luminance(renderer_cls, pieces, light, cams, cfg)
    return (min(1.0, AUTO_P99_TARGET / p99) if p99 > 0 else 1.0), p99
