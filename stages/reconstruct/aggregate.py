"""Aggregation (the paper): from a backend's prediction to a sample's point cloud.

Background and invalid points dropped; the low-confidence filter (points
below ``conf_min`` and below the ``conf_percentile`` of the sample's
confidences; each -1 means the backend's default); recentred at the
centroid; at most ``n_max`` kept (seeded subsample without replacement);
then the **cloud frame**: ``cloud_scale = "own_sphere"`` multiplies the
coordinates by ``1 / (2 r)``, r the radius of the cloud's own exact minimum
enclosing sphere, so every backend's cloud has diameter 1 whatever the frame
it came in (a model's arbitrary scale, the renderer's normalized frame);
``"none"`` keeps the backend's units. The factor is recorded
(``cloud_scale_factor``): ``x_backend = x / factor + centroid``.
"""

from __future__ import annotations

import numpy as np

from stages.geometry.sphere import minimum_sphere
from stages.reconstruct.backend import BACKENDS, Prediction

CLOUD_SCALES = ("own_sphere", "none")


def conf_rule(cfg) -> tuple[float, float]:
    """(conf_min, conf_percentile) in force: the config's, or the backend's default where -1."""
    b = BACKENDS.get(cfg.backend)
    cmin = cfg.conf_min if cfg.conf_min >= 0 else (b.conf_min if b else 0.0)
    pct = cfg.conf_percentile if cfg.conf_percentile >= 0 else (b.conf_percentile if b else 0.0)
    return float(cmin), float(pct)


def cloud_factor(points: np.ndarray, rule: str) -> float:
    """The cloud frame's scale factor for recentred points (n, 3)."""
    if rule == "none" or len(points) < 2:
        return 1.0
    if rule != "own_sphere":
        raise ValueError(f"reconstruct.cloud_scale must be one of {CLOUD_SCALES}, got {rule!r}")
    _, r, _ = minimum_sphere(points, seed=0)
    return 1.0 / (2.0 * r) if r > 0 else 1.0


def aggregate(pred: Prediction, cfg, rng) -> tuple[np.ndarray, dict]:
    """Filter, recentre, subsample and scale; returns (n, 4) float32 and the counts."""
    counts = {"points_raw": len(pred.points)}
    keep = ~pred.background
    counts["dropped_background"] = int((~keep).sum())
    ok = keep & pred.valid & np.isfinite(pred.points).all(axis=1)
    counts["dropped_invalid"] = int((keep & ~ok).sum())
    cmin, pct = conf_rule(cfg)
    thr = None
    if ok.any() and (cmin > 0 or pct > 0):
        thr = cmin
        if pct > 0:
            thr = max(thr, float(np.percentile(pred.conf[ok], pct)))
        low = ok & (pred.conf < thr)
    else:
        low = np.zeros(len(ok), bool)
    counts["dropped_low_conf"] = int(low.sum())
    counts["conf_threshold"] = thr
    sel = ok & ~low
    pts, conf = pred.points[sel], pred.conf[sel]
    centroid = pts.mean(axis=0) if len(pts) else np.zeros(3)
    counts["centroid"] = centroid.tolist()
    if len(pts) > cfg.n_max:
        pick = np.sort(rng.choice(len(pts), size=cfg.n_max, replace=False))
        counts["dropped_subsample"] = len(pts) - cfg.n_max
        pts, conf = pts[pick], conf[pick]
    else:
        counts["dropped_subsample"] = 0
    local = pts - centroid
    factor = cloud_factor(local, getattr(cfg, "cloud_scale", "none"))
    counts["cloud_scale_factor"] = factor
    counts["conf_mean"] = float(conf.mean()) if len(conf) else None
    out = np.concatenate([local * factor, conf[:, None]], axis=1).astype(np.float32)
    return out, counts
