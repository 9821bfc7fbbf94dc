"""Aggregation (the paper): from a backend's prediction to the asset's point cloud.

Background points dropped, points below the ``conf_percentile`` of the
asset's confidences dropped, recentered at the centroid, at most ``n_max``
kept (seeded subsample without replacement).
"""

from __future__ import annotations

import numpy as np

from stages.reconstruct.backend import Prediction


def aggregate(pred: Prediction, cfg, rng) -> tuple[np.ndarray, dict]:
    """Filter, recenter and subsample; returns (n, 4) float32 and the counts."""
    counts = {"points_raw": len(pred.points)}
    keep = ~pred.background
    counts["dropped_background"] = int((~keep).sum())
    ok = keep & pred.valid & np.isfinite(pred.points).all(axis=1)
    counts["dropped_invalid"] = int((keep & ~ok).sum())
    thr = None
    if cfg.conf_percentile > 0 and ok.any():
        thr = float(np.percentile(pred.conf[ok], cfg.conf_percentile))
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
    out = np.concatenate([pts - centroid, conf[:, None]], axis=1).astype(np.float32)
    return out, counts
