"""Inside the winding-number solid at scattered points, by ray counts where the caps allow.

``points_inside(v, f, q)`` is the decision ``gwn(v, f, q) > 1/2`` of
:func:`stages.geometry.winding.gwn`, made with the identity the grid uses
(:mod:`stages.geometry.winding_grid`): close the soup with its cap cones
``C``; the closed cycle's winding number ``W`` is an integer, counted by
signed ray crossings (Embree), and ``w = W - w_C``. Where the caps' bound
``sum A_k / (4 pi d_k^2)`` is under ``1/2 - BOUND_MARGIN``, ``w > 1/2``
exactly when ``W >= 1`` (and libigl's fast winding number, within
``FWN_ERROR`` of the exact one, decides the same). A closed mesh has no
cap: every point is decided by its count.

A count is the grid's (``grid_counts.line_counts``: from the side of the
point whose crossings pass no face overlapping a coplanar one, on a line
whose crossings sum to zero or whose imbalance such a face explains), kept
only with no crossing within ``POINT_GUARD_REL`` of the mesh's scale of
the point (the ray engine steps past a hit by 1e-6 of the scale, so two
crossings closer than that can be lost). A point is counted along all
three axes and decided by the counts where at least ``MIN_AXES`` are valid
and agree (a single valid count was wrong by one at a point 4e-6 of the
scale from a kitchen stove's surface); the rest take libigl's ``gwn``. Without Embree every point takes ``gwn``.

Meshes under ``RAY_MIN_FACES`` or over ``RAY_MAX_FACES`` faces take ``gwn``
directly (it is as fast there); on the remesh tier's marching-cubes outputs the fast winding number
costs 30 to 60 us a point, the counts about 8: that output's inside is
what the definition check spent most of its time on.
"""

from __future__ import annotations

import numpy as np

from stages.geometry.grid_counts import coplanar_overlaps, line_counts
from stages.geometry.raycast import has_embree, intersector
from stages.geometry.winding import BOUND_MARGIN, CONE_NEAR, INSIDE, gwn, gwn_exact
from stages.geometry.winding_grid import caps
from stages.lazy import lazy

trimesh = lazy("trimesh")

#: A point within this share of the mesh's scale of a crossing on its line is not decided by the count.
POINT_GUARD_REL = 1e-5
#: Near a cap, the exact winding number decides where it is clear of 1/2 by more than this (ten times
#: ``winding.FWN_ERROR``, the fast winding number's error: both then fall on the same side).
EXACT_MARGIN = 0.02
#: Work bounds of the exact route near the caps: cap faces per point, cones per mesh (past them, ``gwn``).
MAX_EXACT_FACES = 512
MAX_CONES = 256
#: Meshes with fewer faces take ``gwn`` directly: its cost grows with the faces (11 us a point at 800 faces,
#: 30 to 60 at 18k to 56k on the kits' remesh outputs), the counts' does not (about 8 us a point through
#: trimesh's Embree loop, two or three axes). Either way the decision is the same.
RAY_MIN_FACES = 5000
#: ... and meshes with more: the flagging of coplanar overlaps and Embree's scene grow with the faces, while
#: libigl's hierarchy is cheap on large smooth outputs (a 313k-face ellipsoid cut open: its definition check
#: took 0.48 s by gwn, 2.47 s by the counts).
RAY_MAX_FACES = 100_000
#: Valid ray counts (of the three axes) a point needs, all equal, to be decided by them.
MIN_AXES = 2


def points_inside(
    vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, backend: str = "auto", extent=None
) -> np.ndarray:
    """``gwn(vertices, faces, points) > INSIDE`` as a bool (n,) array (see the module).

    ``extent`` ((3,) lo, (3,) hi), when given, is a box holding ``points`` (and any other batch of the same
    sample): the count lines start and end by it, not by these points, so a point's decision does not depend
    on the batch it comes in."""
    points = np.asarray(points, np.float64)
    out = np.zeros(len(points), bool)
    if len(points) == 0 or len(faces) == 0:
        return out
    if not RAY_MIN_FACES <= len(faces) <= RAY_MAX_FACES or backend == "triangle" or not has_embree():
        return gwn(vertices, faces, points) > INSIDE
    prep = _prepared(vertices, faces, backend)
    if prep is None:
        # no point next to a cap this large could take the exact route (MAX_EXACT_FACES), and its bound
        # reaches 1/2 over most of the box: the counts would decide few points (a 313k-face ellipsoid cut
        # open: 9.7 s with them, 7.5 s without)
        return gwn(vertices, faces, points) > INSIDE
    cv, cf, cones, closed, ray, unreliable = prep
    lo, hi = closed.bounds
    guard = POINT_GUARD_REL * max(float(closed.scale), 1e-300)
    # a count along each axis; decided where two or three are valid and the valid ones agree (one valid axis
    # alone can be wrong next to the surface: a grazing ray, an edge the float32 engine slips through)
    n = len(points)
    if extent is None:  # one box for the three axes' lines (the third axis's points are a subset)
        extent = (points.min(axis=0), points.max(axis=0))
    Ws, oks = np.zeros((3, n), np.int64), np.zeros((3, n), bool)
    for k in range(2):
        Ws[k], oks[k] = _point_counts(closed, ray, points, k, lo, hi, guard, unreliable, extent)
    third = np.flatnonzero(~(oks[0] & oks[1] & (Ws[0] == Ws[1])))
    if len(third):
        Ws[2, third], oks[2, third] = _point_counts(closed, ray, points[third], 2, lo, hi, guard, unreliable, extent)
    nok = oks.sum(axis=0)
    W = np.where(oks, Ws, 0).sum(axis=0) // np.maximum(nok, 1)
    counted = (nok >= MIN_AXES) & np.all(~oks | (Ws == W), axis=0)
    left = ~counted
    if cones:
        wc, far = _cap_winding(cv, cf, cones, points, counted)
        # w = W - w_C within far of W - wc: decided where clear of 1/2 by more than far and the fast winding
        # number's error (far from the caps, wc = 0 and far < 1/2 - BOUND_MARGIN: the count alone decides)
        wv = W - wc
        sure = counted & (np.abs(wv - INSIDE) > far + EXACT_MARGIN)
        out[sure] = wv[sure] > INSIDE
        left = ~sure
    else:
        out[counted] = W[counted] >= 1
    rest = np.flatnonzero(left)
    if len(rest):
        out[rest] = gwn(vertices, faces, points[rest]) > INSIDE
    return out


#: Meshes whose caps, closed cycle, ray scene and coplanar flags are kept for the next call (a sequential
#: definition check asks twice of each mesh).
PREPARED_CACHE_SIZE = 2
_prepared_cache: dict = {}


def _prepared(vertices, faces, backend: str):
    """(cap vertices, cap faces, cones, closed cycle, ray engine, coplanar flags) of a mesh, kept for the
    last PREPARED_CACHE_SIZE meshes (keyed by their content); None when the caps exceed MAX_EXACT_FACES."""
    import hashlib

    v = np.ascontiguousarray(vertices, np.float64)
    f = np.ascontiguousarray(faces, np.int64)
    key = (
        backend,
        MAX_EXACT_FACES,  # what decides whether the caps are kept at all
        v.shape,
        f.shape,
        hashlib.blake2b(v.tobytes(), digest_size=16).digest(),
        hashlib.blake2b(f.tobytes(), digest_size=16).digest(),
    )
    if key in _prepared_cache:
        return _prepared_cache[key]
    cv, cf, cones = caps(v, f)
    if len(cf) > MAX_EXACT_FACES:
        prep = None
    else:
        closed = trimesh.Trimesh(cv, np.concatenate([f, cf]), process=False)
        ray, _ = intersector(closed, backend)
        prep = (cv, cf, cones, closed, ray, coplanar_overlaps(closed))  # a ray meets two coincident faces once
    while len(_prepared_cache) >= PREPARED_CACHE_SIZE:
        _prepared_cache.pop(next(iter(_prepared_cache)))
    _prepared_cache[key] = prep
    return prep


def _cone_bound(cone, points: np.ndarray) -> np.ndarray:
    """``|w_Ck|`` at most: ``A / (4 pi d^2)``, ``d`` the distance to the cone's bounding ball (inf inside)."""
    apex, radius, area = cone[:3]
    d = np.linalg.norm(points - apex, axis=1) - radius
    with np.errstate(divide="ignore"):
        return np.where(d > 0, area / (4 * np.pi * np.maximum(d, 1e-300) ** 2), np.inf)


def _cap_winding(cv, cf, cones: list, points: np.ndarray, use: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(wc, far) at ``points``: ``|w_C - wc| <= far``.

    Where the caps' total bound is under 1/2 - BOUND_MARGIN, wc = 0 and far is that bound. Elsewhere,
    at the points flagged ``use``, wc is the exact winding number of the cones whose own bound reaches
    CONE_NEAR and far the others' bound, unless that would cost more than MAX_EXACT_FACES cap faces
    for the point or the caps have more than MAX_CONES cones: then far is infinite (``gwn`` decides).
    """
    n = len(points)
    total = np.zeros(n)
    for c in cones:
        total += _cone_bound(c, points)
    hot = total >= INSIDE - BOUND_MARGIN
    exact = use & hot
    if len(cones) > MAX_CONES:
        exact[:] = False
    cost = np.zeros(n)
    if exact.any():
        for c in cones:
            cost += np.where(exact & (_cone_bound(c, points) >= CONE_NEAR), c[4] - c[3], 0)
        exact &= cost <= MAX_EXACT_FACES
    wc = np.zeros(n)
    far = np.where(hot, np.inf, total)
    far[exact] = 0.0
    if exact.any():
        for c in cones:
            b = _cone_bound(c, points)
            near = exact & (b >= CONE_NEAR)
            if near.any():
                wc[near] += gwn_exact(cv, cf[c[3] : c[4]], points[near])
            far += np.where(exact & ~near, b, 0.0)
    return wc, far


def _point_counts(closed: trimesh.Trimesh, ray, q: np.ndarray, k: int, lo, hi, guard: float, unreliable, extent):
    """Signed crossings of the closed cycle before each point, on its own line along axis ``k``
    (``grid_counts.line_counts``). Returns (W int (n,), ok bool (n,))."""
    d = np.zeros(3)
    d[k] = 1.0
    # the lines start before the mesh and every point and are longer than both reach (a position past
    # ``span`` would be read on the next line); by the sample's box ``extent``, not this batch's
    start = min(float(lo[k]), float(extent[0][k])) - 1.0
    origins = q.copy()
    origins[:, k] = start
    span = max(float(hi[k]), float(extent[1][k])) - start + 1.0
    n = len(q)
    return line_counts(closed, ray, origins, d, span, np.arange(n), q[:, k] - origins[:, k], unreliable, guard)
