"""Exact minimum enclosing sphere of a 3D point set.

Welzl's move-to-front algorithm (Gärtner's formulation) on the convex-hull
vertices, with the inner scan vectorized: each pass finds the first point
outside the current ball with numpy instead of a Python loop, so 50,000
points all on the hull (an ellipsoid) take well under a second.
Large sets are solved on a random core grown by the points its ball misses
(exact at the end: the ball encloses every point and no smaller ball
encloses the core). ``trimesh.nsphere.minimum_nsphere`` is not used: it is approximate (up to
~10% too large on thin plates), slow on large hulls and raises on exactly
planar input.

The result is exact up to floating point: every input point lies within
``radius * (1 + SPHERE_REL_TOL)`` of ``center``, and the ball is the
smallest one with its support points (2 to 4) on its boundary.
"""

from __future__ import annotations

import numpy as np

from stages.lazy import lazy

spatial = lazy("scipy.spatial")

#: Relative slack when testing whether a point is inside the ball.
SPHERE_REL_TOL = 1e-12
#: Relative singular value below which a point set is taken as flat.
FLAT_REL_TOL = 1e-12
#: Point sets larger than this are solved on a random core of this many points, grown by
#: the points its ball misses (a dense convex mesh has every vertex on its hull: 163k
#: points took 1.6 s through the hull of all of them).
CORE_POINTS = 4096


def _ball(support: list[np.ndarray]) -> tuple[np.ndarray, float]:
    """Smallest ball with every support point on its boundary.

    Its center lies in the affine hull of the points: solve for the point
    of that hull equidistant to all of them (least squares absorbs
    near-degenerate sets).
    """
    if not support:
        return np.zeros(3), -1.0
    p0 = support[0]
    if len(support) == 1:
        return p0.copy(), 0.0
    A = np.array([p - p0 for p in support[1:]])  # (k-1, 3)
    b = 0.5 * np.einsum("ij,ij->i", A, A)
    lam, *_ = np.linalg.lstsq(A @ A.T, b, rcond=None)
    center = p0 + lam @ A
    radius = max(float(np.linalg.norm(p - center)) for p in support)
    return center, radius


def _mtf(pts: np.ndarray, end: int, support: list[np.ndarray]) -> tuple[np.ndarray, float]:
    center, radius = _ball(support)
    if len(support) == 4:
        return center, radius
    i = 0
    while i < end:
        d2 = np.einsum("ij,ij->i", pts[i:end] - center, pts[i:end] - center)
        limit = (radius * (1.0 + SPHERE_REL_TOL)) ** 2 if radius >= 0 else -1.0
        out = np.flatnonzero(d2 > limit)
        if len(out) == 0:
            break
        j = i + int(out[0])
        p = pts[j].copy()
        center, radius = _mtf(pts, j, [*support, p])
        # move to front: the point that forced the update is tried first later
        pts[1 : j + 1] = pts[0:j].copy()
        pts[0] = p
        i = j + 1
    return center, radius


def hull_points(points: np.ndarray) -> np.ndarray:
    """Vertices of the convex hull (handles flat and collinear sets)."""
    pts = np.unique(np.asarray(points, dtype=np.float64), axis=0)
    if len(pts) <= 4:
        return pts
    centered = pts - pts.mean(axis=0)
    _, sv, vt = np.linalg.svd(centered, full_matrices=False)
    rank = int(np.sum(sv > FLAT_REL_TOL * max(sv[0], 1e-300)))
    try:
        if rank == 3:
            return pts[spatial.ConvexHull(pts).vertices]
        if rank == 2:
            return pts[spatial.ConvexHull(centered @ vt[:2].T).vertices]
    except spatial.QhullError:
        return pts
    t = centered @ vt[0]
    return pts[[int(np.argmin(t)), int(np.argmax(t))]]


def minimum_sphere(points: np.ndarray, seed: int = 0) -> tuple[np.ndarray, float, np.ndarray]:
    """Exact minimum enclosing sphere.

    Parameters
    ----------
    points : (n, 3) float
    seed : int
      Order of the randomized scan (the result does not depend on it beyond
      floating point).

    Returns
    -------
    center : (3,) float64
    radius : float
    support : (k, 3) float64
      Points on the boundary that define the sphere (2 <= k <= 4).
    """
    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        raise ValueError("minimum_sphere of no points")
    rng = np.random.default_rng(seed)
    if len(points) <= CORE_POINTS:
        center, radius = _exact(points, rng)
    else:
        # the ball of a random core, grown by the points it misses until it misses none: then it
        # is the ball of all points (it encloses them, and no smaller ball encloses the core)
        core = points[rng.choice(len(points), CORE_POINTS, replace=False)]
        while True:
            center, radius = _exact(core, rng)
            d2 = np.einsum("ij,ij->i", points - center, points - center)
            out = np.flatnonzero(d2 > (radius * (1.0 + SPHERE_REL_TOL)) ** 2)
            if len(out) == 0:
                break
            far = out[np.argsort(-d2[out])[:CORE_POINTS]]
            core = np.concatenate([hull_points(core), points[far]])
    d = np.linalg.norm(points - center, axis=1)
    support = np.unique(points[np.abs(d - radius) <= 1e-9 * max(radius, 1e-300)], axis=0)
    return center, float(radius), support


def _exact(points: np.ndarray, rng) -> tuple[np.ndarray, float]:
    """Welzl's move-to-front on the hull vertices of ``points``."""
    pts = hull_points(points)
    pts = pts[rng.permutation(len(pts))]
    return _mtf(pts, len(pts), [])
