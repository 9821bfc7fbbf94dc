"""Backend ``hull``: a weight-free visual hull carved from the masks and cameras, coarse to fine.

Voxels inside every view's mask are kept, the observed surface layer (see
below) is split into 8 and tested again, until the surface points that pass
the confidence filter number ``n_min`` (or ``hull_max_level``); surface no
view observes is left coarse (it would be filtered out). Points are surface voxel centers.

Confidence: the share of the sample's views that **observe** the point —
it projects inside the view's silhouette and is not hidden behind other hull
points (a point z-buffer per view, bins as wide as a voxel's footprint,
depth tolerance ``HULL_VIS_TOL_CELLS`` cells). Surface seen by many views is
well constrained; the far side of a one-view hull, the floor of a
concavity, the inside of a torus's hole are seen by few or none. Default
filter: points observed by no view are dropped (``HULL_CONF_MIN``).
"""

from __future__ import annotations

import numpy as np

from stages.geometry import cameras
from stages.reconstruct.aggregate import conf_rule
from stages.reconstruct.backend import Backend, Prediction, View, register_backend

#: Half-width of the hull's root box, normalized units (the object lies in
#: the unit-diameter sphere; a little slack for outlier-dropped vertices).
HULL_HALF_WIDTH = 0.55
#: A hull point is visible in a view when it lies within this many cell
#: sizes behind the nearest hull point in its z-buffer bin.
HULL_VIS_TOL_CELLS = 2.0
#: Default low-confidence filter: points no view observes are dropped.
HULL_CONF_MIN = 1e-6


def observed_share(points: np.ndarray, views: list[View], cell: float) -> np.ndarray:
    """Share of ``views`` in which each point is inside the silhouette and front-most
    (within ``HULL_VIS_TOL_CELLS`` cells) among ``points`` in its z-buffer bin."""
    if len(points) == 0 or not views:
        return np.zeros(len(points))
    count = np.zeros(len(points), np.int32)
    for v in views:
        uv, z = cameras.project(points, v.K, v.c2w)
        h, wd = v.mask.shape
        u, w = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
        ok = (z > 0) & (u >= 0) & (u < wd) & (w >= 0) & (w < h)
        inside = np.zeros(len(points), bool)
        inside[ok] = v.mask[w[ok], u[ok]]
        if not ok.any():
            continue
        # bins about one voxel footprint wide, so the surface has no holes to see through
        foot = cell * float(v.K[0, 0]) / float(np.median(z[ok]))
        b = max(1.0, 1.5 * foot)
        bu, bw = np.floor(uv[ok, 0] / b).astype(np.int64), np.floor(uv[ok, 1] / b).astype(np.int64)
        nbu = int(wd / b) + 2
        key = (bw + 1) * nbu + (bu + 1)
        zbuf = np.full(int(key.max()) + 1, np.inf)
        np.minimum.at(zbuf, key, z[ok])
        front = np.zeros(len(points), bool)
        front[ok] = z[ok] <= zbuf[key] + HULL_VIS_TOL_CELLS * cell
        count += inside & front
    return count / len(views)


def _votes(points: np.ndarray, views: list[View]) -> tuple[np.ndarray, np.ndarray]:
    """Per point: views whose image it falls in, and of those, whose mask holds it."""
    seen = np.zeros(len(points), np.int32)
    inside = np.zeros(len(points), np.int32)
    for v in views:
        uv, z = cameras.project(points, v.K, v.c2w)
        u, w = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
        h, wd = v.mask.shape
        ok = (z > 0) & (u >= 0) & (u < wd) & (w >= 0) & (w < h)
        seen += ok
        hit = np.zeros(len(points), bool)
        hit[ok] = v.mask[w[ok], u[ok]]
        inside += hit
    return seen, inside


def _member(keys_sorted: np.ndarray, q: np.ndarray) -> np.ndarray:
    if len(keys_sorted) == 0:
        return np.zeros(len(q), bool)
    pos = np.clip(np.searchsorted(keys_sorted, q), 0, len(keys_sorted) - 1)
    return keys_sorted[pos] == q


def predict_hull(views: list[View], cfg) -> Prediction:
    level = cfg.hull_start_level
    n = 2**level
    h = 2 * HULL_HALF_WIDTH / n
    idx = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3)
    interior: list[tuple[int, np.ndarray]] = []  # (level, sorted keys of inside cells not refined)

    def lin(a, size):
        return (a[:, 0].astype(np.int64) * size + a[:, 1]) * size + a[:, 2]

    while True:
        centers = -HULL_HALF_WIDTH + (idx + 0.5) * h
        seen, inside = _votes(centers, views)
        agree = np.where(seen > 0, inside / np.maximum(seen, 1), 0.0)
        occ_idx = idx[(seen > 0) & (agree >= cfg.hull_min_agreement - 1e-12)]
        keys = np.sort(lin(occ_idx, n))
        # surface: an occupied cell with a face neighbour that is neither
        # occupied at this level nor inside a coarser cell left unrefined
        surf = np.zeros(len(occ_idx), bool)
        for dx in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)):
            nb = occ_idx + np.array(dx)
            inb = ((nb >= 0) & (nb < n)).all(axis=1)
            filled = np.zeros(len(nb), bool)
            filled[inb] = _member(keys, lin(nb[inb], n))
            for lev, ikeys in interior:
                shift = level - lev
                anc = nb[inb] >> shift
                filled[inb] |= _member(ikeys, lin(anc, 2**lev))
            surf |= ~filled
        surf_idx = occ_idx[surf]
        pts = -HULL_HALF_WIDTH + (surf_idx + 0.5) * h
        conf = observed_share(pts, views, h)
        # refine until the surface that survives the confidence filter holds n_min points
        cmin = conf_rule(cfg)[0]
        observed = conf >= cmin if cmin > 0 else np.ones(len(conf), bool)
        if int(observed.sum()) >= cfg.n_min or level >= cfg.hull_max_level or len(surf_idx) == 0:
            m = len(pts)
            return Prediction(pts, conf, np.ones(m, bool), np.zeros(m, bool), np.full(m, -1), level=level)
        # refine the observed surface layer only: the hull's inside needs no points, and
        # surface no view observes would be filtered out; both stay as filled coarse cells
        rest = np.concatenate([occ_idx[~surf], surf_idx[~observed]])
        interior.append((level, np.sort(lin(rest, n))))
        child = np.array([(a, b, c) for a in (0, 1) for b in (0, 1) for c in (0, 1)])
        idx = (surf_idx[observed][:, None, :] * 2 + child[None]).reshape(-1, 3)
        level += 1
        n *= 2
        h /= 2


BACKEND = register_backend(
    Backend(
        name="hull",
        predict=lambda views, cfg, rng: predict_hull(views, cfg),
        needs_cameras=True,
        conf_min=HULL_CONF_MIN,
    )
)
