"""Inside the winding-number solid at arbitrary points, by signed ray counts; the Monte-Carlo volume.

The definition check samples tens of thousands of points in the input's box. libigl's fast winding
number does not prune on the small, many-part meshes of game kits (every point in the box is near
some face), so it cost about as much as the exact sum: 0.1 ms a point on an 800-face mesh. This
module decides ``w > 1/2`` with the grid's exact identity instead (``stages.geometry.winding_grid``):
close the soup ``M`` with its cap cones ``C``; ``W`` of the closed cycle ``M + C`` is an integer,
counted by the signed crossings of one axis-parallel ray per point (Embree), and
``w = W - w_C``, with ``w_C`` evaluated only where its bound can change the decision. A closed
mesh has no cap: ``W`` alone is its winding number.

A ray's count is exact when no crossing is lost. A crossing can be lost where two parts have
coplanar overlapping faces (the engine reports one of them; ``coplanar_overlaps`` flags them) and
where a ray meets an edge. A count is used only from the side of the point whose crossings include
no flagged face, and only when the line's crossings sum to zero (every entry has its exit) or its
imbalance is explained by flagged faces; otherwise the next axis is tried, and a point with no
usable count on any axis gets ``w`` from libigl directly.
"""

from __future__ import annotations

import numpy as np
import trimesh

from stages.geometry.raycast import intersector
from stages.geometry.winding import INSIDE, gwn
from stages.geometry.winding_grid import _cap_winding, caps, coplanar_overlaps, line_counts

#: Rays start this far (share of the extent, plus one unit of the extent) before the box.
RAY_MARGIN = 1.0


def point_counts(mesh: trimesh.Trimesh, points: np.ndarray, backend: str = "auto", unreliable=None):
    """Integer winding number of a closed cycle at ``points``: one ray per point along x, then y, then
    z for the points still without a usable count. Returns (W, valid)."""
    n = len(points)
    W = np.zeros(n, np.int64)
    valid = np.zeros(n, bool)
    if n == 0 or len(mesh.faces) == 0:
        return W, np.ones(n, bool)
    ray, _ = intersector(mesh, backend)
    ext = float(mesh.extents.max()) or 1.0
    lo = mesh.bounds[0] - RAY_MARGIN * ext
    span = float(mesh.extents.max()) + 2 * RAY_MARGIN * ext + float(np.abs(points - mesh.bounds[0]).max())
    todo = np.arange(n)
    for k in range(3):
        if not len(todo):
            break
        p = points[todo]
        origins = p.copy()
        origins[:, k] = lo[k]
        d = np.zeros(3)
        d[k] = 1.0
        w, ok = line_counts(mesh, ray, origins, d, span, np.arange(len(todo)), p[:, k] - lo[k], unreliable)
        W[todo[ok]] = w[ok]
        valid[todo[ok]] = True
        todo = todo[~ok]
    return W, valid


def closed_inside(mesh: trimesh.Trimesh, points: np.ndarray, backend: str = "auto") -> np.ndarray:
    """``w > 1/2`` of a closed, consistently wound mesh at ``points`` (``W >= 1``; libigl where no ray
    gives a count)."""
    W, valid = point_counts(mesh, points, backend)
    inside = W >= 1
    if not valid.all():
        inside[~valid] = gwn(mesh.vertices, mesh.faces, points[~valid]) > INSIDE
    return inside


def solid_inside(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, backend: str = "auto") -> np.ndarray:
    """``w > 1/2`` of an oriented soup at ``points``, by ``W - w_C`` (module docstring)."""
    points = np.asarray(points, np.float64)
    if len(points) == 0 or len(faces) == 0:
        return np.zeros(len(points), bool)
    soup = trimesh.Trimesh(vertices, faces, process=False)
    cv, cf, cones = caps(soup.vertices, soup.faces)
    closed = trimesh.Trimesh(cv, np.concatenate([soup.faces, cf]), process=False)
    labels = np.concatenate(
        [trimesh.graph.connected_component_labels(soup.face_adjacency, len(soup.faces)), -1 - np.arange(len(cf))]
    )
    W, valid = point_counts(closed, points, backend, coplanar_overlaps(closed, labels))
    inside = np.zeros(len(points), bool)
    if cones:
        vi = np.flatnonzero(valid)
        wv = W[vi] - _cap_winding(cv, cf, cones, points[vi], W[vi].astype(np.float64))
        inside[vi] = wv > INSIDE
    else:
        inside[valid] = W[valid] >= 1
    if not valid.all():
        inside[~valid] = gwn(soup.vertices, soup.faces, points[~valid]) > INSIDE
    return inside


def monte_carlo_volume(vertices: np.ndarray, faces: np.ndarray, n: int, rng, reference: trimesh.Trimesh | None = None):
    """Volume of ``{w > 1/2}`` by uniform sampling of the bounding box (of the soup and ``reference``).

    The same estimator as :func:`stages.geometry.winding.monte_carlo_volume` (the same points for
    the same generator), with the indicators from ray counts: ``reference`` (a closed mesh meant to
    be that solid) is the control variate, its volume plus the sampled difference of the two
    indicators. Returns (volume, standard error).
    """
    boxes = ([(vertices.min(axis=0), vertices.max(axis=0))] if len(faces) else []) + (
        [tuple(reference.bounds)] if reference is not None else []
    )
    if not boxes:
        return 0.0, 0.0
    lo, hi = np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)
    box = float(np.prod(hi - lo))
    q = rng.uniform(lo, hi, size=(n, 3))
    x = solid_inside(vertices, faces, q).astype(np.float64)
    base = 0.0
    if reference is not None:
        x = x - closed_inside(reference, q).astype(np.float64)
        base = float(reference.volume)
    return base + box * float(x.mean()), box * float(x.std(ddof=1)) / np.sqrt(n)
