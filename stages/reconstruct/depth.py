"""Backend ``depth``: back-projection of the renderer's depth maps with the recorded cameras.

The geometric upper bound, for ablations and fast fixtures. Optional Gaussian
noise along the viewing ray (``depth_noise``, normalized units).

Confidence: cross-view agreement. Each point, back-projected from view i, is
projected into the other views of the sample (the ``DEPTH_AGREE_VIEWS``
nearest camera centres): it **agrees** with view j when j's depth there is
within ``DEPTH_AGREE_TOL`` of the point's depth in j, **disagrees** when j
sees background there or a surface behind the point (free space violated),
and is not counted when j's surface is in front (occluded). conf =
(1 + agree) / (1 + agree + disagree): the source view is one agreeing vote,
so a one-view sample has confidence 1. Default filter: points that most
views checking them contradict are dropped (``DEPTH_CONF_MIN``).
"""

from __future__ import annotations

import numpy as np

from stages.geometry import cameras
from stages.reconstruct.backend import Backend, Prediction, View, register_backend

#: Depth agreement tolerance, normalized units (the object has diameter 1).
DEPTH_AGREE_TOL = 0.01
#: Other views each view's points are checked against (nearest camera centres).
DEPTH_AGREE_VIEWS = 8
#: Default low-confidence filter of the depth backend.
DEPTH_CONF_MIN = 0.5


def agreement(points: np.ndarray, source: np.ndarray, views: list[View]) -> np.ndarray:
    """Cross-view agreement confidence of back-projected points (see the module doc)."""
    agree = np.zeros(len(points), np.int32)
    disagree = np.zeros(len(points), np.int32)
    centres = np.array([v.c2w[:3, 3] for v in views]) if views else np.zeros((0, 3))
    for i in range(len(views)):
        sel = np.nonzero(source == i)[0]
        if len(sel) == 0 or len(views) < 2:
            continue
        dist = np.linalg.norm(centres - centres[i], axis=1)
        dist[i] = np.inf
        for j in np.argsort(dist)[: min(DEPTH_AGREE_VIEWS, len(views) - 1)]:
            v = views[j]
            uv, z = cameras.project(points[sel], v.K, v.c2w)
            h, wd = v.mask.shape
            u, w = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
            ok = (z > 0) & (u >= 0) & (u < wd) & (w >= 0) & (w < h)
            d = np.zeros(len(sel))
            d[ok] = np.where(v.mask[w[ok], u[ok]], v.depth[w[ok], u[ok]], 0.0)
            hit = ok & (d > 0)
            agree[sel] += hit & (np.abs(d - z) <= DEPTH_AGREE_TOL)
            disagree[sel] += ok & ((d <= 0) | (d > z + DEPTH_AGREE_TOL))
    return (1.0 + agree) / (1.0 + agree + disagree)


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
    return Prediction(p, agreement(p, vid, views), np.ones(n, bool), np.zeros(n, bool), vid)


BACKEND = register_backend(
    Backend(
        name="depth",
        predict=lambda views, cfg, rng: predict_depth(views, cfg.depth_noise, rng),
        needs_cameras=True,
        needs_depth=True,
        conf_min=DEPTH_CONF_MIN,
    )
)
