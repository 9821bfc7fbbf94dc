"""The definition check's Monte-Carlo volume, its control variate's inside counted by rays.

``monte_carlo_volume`` estimates the volume of ``{w > 1/2}`` of the oriented source with the
tier's output as control variate: the output's volume plus the sampled difference of the two
indicators. The source's indicator is libigl's winding number (``winding.gwn``). The output is a
closed, consistently wound mesh (marching cubes at up to 384 cells: hundreds of thousands of
faces, where libigl's evaluation cost most of a remesh's definition check), so its winding number
is an integer, the signed count of the crossings of one axis-parallel ray per point (Embree):
exact where no crossing is lost. A line whose crossings do not sum to zero (an edge hit) is not
used; the point takes the next axis, and a point with no usable count on any axis gets libigl's
winding number.
"""

from __future__ import annotations

import numpy as np
import trimesh

from stages.geometry.raycast import intersector
from stages.geometry.winding import INSIDE, gwn
from stages.geometry.winding_grid import line_counts

#: Rays start this many extents before the mesh's box.
RAY_MARGIN = 1.0


def point_counts(mesh: trimesh.Trimesh, points: np.ndarray, backend: str = "auto"):
    """Integer winding number of a closed mesh at ``points``: one ray per point along x, then y, then
    z for the points still without a usable count. Returns (W, valid)."""
    n = len(points)
    W = np.zeros(n, np.int64)
    valid = np.zeros(n, bool)
    if n == 0 or len(mesh.faces) == 0:
        return W, np.ones(n, bool)
    ray, _ = intersector(mesh, backend)
    ext = float(mesh.extents.max()) or 1.0
    lo = mesh.bounds[0] - RAY_MARGIN * ext
    span = float(np.max(np.maximum(points.max(axis=0), mesh.bounds[1]) - lo)) + ext
    todo = np.arange(n)
    for k in range(3):
        if not len(todo):
            break
        p = points[todo]
        origins = p.copy()
        origins[:, k] = lo[k]
        d = np.zeros(3)
        d[k] = 1.0
        w, ok = line_counts(mesh, ray, origins, d, span, np.arange(len(todo)), p[:, k] - lo[k])
        W[todo[ok]] = w[ok]
        valid[todo[ok]] = True
        todo = todo[~ok]
    return W, valid


def closed_inside(mesh: trimesh.Trimesh, points: np.ndarray, backend: str = "auto") -> np.ndarray:
    """``w > 1/2`` of a closed, consistently wound mesh at ``points`` (``W >= 1``; libigl where no ray
    gives a count)."""
    points = np.asarray(points, np.float64)
    W, valid = point_counts(mesh, points, backend)
    inside = W >= 1
    if not valid.all():
        inside[~valid] = gwn(mesh.vertices, mesh.faces, points[~valid]) > INSIDE
    return inside


def monte_carlo_volume(vertices: np.ndarray, faces: np.ndarray, n: int, rng, reference: trimesh.Trimesh | None = None):
    """Volume of ``{w > 1/2}`` by uniform sampling of the bounding box (of the soup and ``reference``).

    :func:`stages.geometry.winding.monte_carlo_volume` with the same points for the same generator;
    the closed ``reference``'s inside by ray counts (``closed_inside``). Returns (volume, standard error).
    """
    boxes = ([(vertices.min(axis=0), vertices.max(axis=0))] if len(faces) else []) + (
        [tuple(reference.bounds)] if reference is not None else []
    )
    if not boxes:
        return 0.0, 0.0
    lo, hi = np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)
    box = float(np.prod(hi - lo))
    q = rng.uniform(lo, hi, size=(n, 3))
    x = (gwn(vertices, faces, q) > INSIDE).astype(np.float64)
    base = 0.0
    if reference is not None:
        x = x - closed_inside(reference, q).astype(np.float64)
        base = float(reference.volume)
    return base + box * float(x.mean()), box * float(x.std(ddof=1)) / np.sqrt(n)
