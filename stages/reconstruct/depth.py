"""Backend ``depth``: back-projection of the renderer's depth maps with the recorded cameras.

The geometric upper bound, for ablations and fast fixtures. Optional Gaussian
noise along the viewing ray (``depth_noise``, normalized units). Confidence 1.
"""

from __future__ import annotations

import numpy as np

from stages.geometry import cameras
from stages.reconstruct.backend import Backend, Prediction, View, register_backend


def predict_depth(views: list[View], noise: float, rng) -> Prediction:
    pts, view = [], []
    for i, v in enumerate(views):
        d = v.depth.astype(np.float64).copy()
        if noise > 0:
            d[d > 0] += rng.normal(scale=noise, size=int((d > 0).sum()))
            d[d <= 0] = 0.0
        p = cameras.backproject(np.where(v.mask, d, 0.0), v.K, v.c2w)
        pts.append(p)
        view.append(np.full(len(p), i))
    p = np.concatenate(pts) if pts else np.zeros((0, 3))
    n = len(p)
    vid = np.concatenate(view) if view else np.zeros(0, int)
    return Prediction(p, np.ones(n), np.ones(n, bool), np.zeros(n, bool), vid)


BACKEND = register_backend(Backend(
    name="depth",
    predict=lambda views, cfg, rng: predict_depth(views, cfg.depth_noise, rng),
    needs_cameras=True,
    needs_depth=True,
))
