"""Ray-cast volume of a possibly open, overlapping or mis-wound mesh.

For each of three directions a grid of parallel rays crosses the mesh; the
inside length of each ray times its cell area sums to a volume. Two ways to
turn a ray's sorted hits into inside length, both computed:

* ``parity`` — pair hits in order (entry, exit, entry, …). Ignores winding,
  so flipped faces do no harm, but overlapping closed parts count as their
  XOR (shared volume is outside).
* ``winding`` — a counter goes up where the ray enters (face normal against
  the ray) and down where it leaves; inside where the counter is positive.
  Overlapping parts count as their union, but flipped faces break it.

A ray with an odd hit count (parity) or a counter that does not come back
to zero or goes negative (winding) passes through a hole or a flip and is
*invalid*: its length is taken from the nearest valid rays of the same grid,
never zero-filled (zero-filling a sphere with 5% of faces removed lost
9.6%).

Backends: Embree through ``embreex`` when installed (fast), trimesh's pure
numpy ray-triangle code otherwise. Both run the same grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.lazy import lazy

trimesh = lazy("trimesh")
ndimage = lazy("scipy.ndimage")

BACKENDS = ("auto", "embree", "triangle")
#: Offset of the ray grid inside its cells, in cells: keeps rays off the
#: edges and vertices of axis-aligned meshes (a ray through an edge would be
#: reported by both triangles).
GRID_JITTER = (0.2718281828, 0.3141592653)
#: Hits closer than this (relative to the extent) on the same ray with the
#: same facing are one surface crossing reported twice (an edge hit).
DUP_HIT_REL_TOL = 1e-7


def has_embree() -> bool:
    try:
        import embreex  # noqa: F401
        from trimesh.ray import ray_pyembree  # noqa: F401
    except ImportError:
        return False
    return True


def intersector(mesh: trimesh.Trimesh, backend: str = "auto"):
    """A trimesh RayMeshIntersector of the chosen backend, and its name."""
    if backend not in BACKENDS:
        raise ValueError(f"ray backend must be one of {BACKENDS}, got {backend!r}")
    if backend in ("auto", "embree") and has_embree():
        from trimesh.ray.ray_pyembree import RayMeshIntersector

        return RayMeshIntersector(mesh), "embree"
    if backend == "embree":
        raise ImportError("metrics.ray_backend='embree' needs embreex: pip install embreex")
    from trimesh.ray.ray_triangle import RayMeshIntersector

    return RayMeshIntersector(mesh), "triangle"


@dataclass
class AxisResult:
    """One direction's estimates."""

    parity: float
    winding: float
    invalid_parity: float  # share of hit rays that were invalid
    invalid_winding: float
    hit_rays: int


def _fill_invalid(length: np.ndarray, invalid: np.ndarray) -> np.ndarray:
    """Replace invalid entries of a 2D grid by their nearest valid value."""
    if not invalid.any():
        return length
    if invalid.all():
        return np.zeros_like(length)
    _, idx = ndimage.distance_transform_edt(invalid, return_indices=True)
    return length[idx[0], idx[1]]


def sorted_hits(
    mesh: trimesh.Trimesh, ray, origins: np.ndarray, d: np.ndarray, span: float, return_faces: bool = False
):
    """All crossings of parallel rays ``origins + t d`` with the mesh.

    Returns
    -------
    t : (h,) float
      Distance along the ray, sorted within each ray.
    r : (h,) int
      Ray index, ascending.
    s : (h,) float
      +1 where the ray enters (face normal against ``d``), -1 where it leaves.

    tri : (h,) int, only with ``return_faces``
      The face hit.

    A crossing reported twice (the ray meets an edge, and both faces report
    it with the same facing) is kept once.
    """
    dirs = np.broadcast_to(d, origins.shape)
    tri, ray_idx, loc = ray.intersects_id(
        origins, np.ascontiguousarray(dirs), multiple_hits=True, return_locations=True
    )
    if len(tri) == 0:
        empty = (np.zeros(0), np.zeros(0, np.int64), np.zeros(0))
        return (*empty, np.zeros(0, np.int64)) if return_faces else empty
    t = np.einsum("ij,j->i", loc - origins[ray_idx], d)
    facing = np.sign(mesh.face_normals[tri] @ d)  # +1 leaving, -1 entering
    order = np.lexsort((t, ray_idx))
    t, r, s, tri = t[order], ray_idx[order], -facing[order], np.asarray(tri)[order]
    tol = DUP_HIT_REL_TOL * max(span, 1e-300)
    dup = np.zeros(len(t), bool)
    dup[1:] = (r[1:] == r[:-1]) & (np.abs(t[1:] - t[:-1]) < tol) & (s[1:] == s[:-1])
    if return_faces:
        return t[~dup], r[~dup], s[~dup], tri[~dup]
    return t[~dup], r[~dup], s[~dup]


def grid_rays(axes, lo, k: int):
    """The rays of axis family ``k`` through a grid: one per grid point of the other two axes, from
    ``lo[k]`` along +k, in (axes[i], axes[j]) row-major order. Returns (i, j, origins (N, 3), direction)."""
    i, j = [a for a in range(3) if a != k]
    A, B = np.meshgrid(axes[i], axes[j], indexing="ij")
    origins = np.zeros((A.size, 3))
    origins[:, i], origins[:, j], origins[:, k] = A.ravel(), B.ravel(), lo[k]
    d = np.zeros(3)
    d[k] = 1.0
    return i, j, origins, d


def axis_volume(mesh: trimesh.Trimesh, ray, direction: np.ndarray, n: int) -> AxisResult:
    """Ray-cast volume of ``mesh`` along ``direction`` with an n x n grid."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    u = np.cross(d, [1.0, 0, 0] if abs(d[0]) < 0.9 else [0, 1.0, 0])
    u /= np.linalg.norm(u)
    w = np.cross(d, u)
    v = mesh.vertices
    pu, pw, pd = v @ u, v @ w, v @ d
    lo_u, hi_u, lo_w, hi_w = pu.min(), pu.max(), pw.min(), pw.max()
    du, dw = (hi_u - lo_u) / n, (hi_w - lo_w) / n
    if du <= 0 or dw <= 0:
        return AxisResult(0.0, 0.0, 1.0, 1.0, 0)
    gu = lo_u + (np.arange(n) + GRID_JITTER[0]) * du
    gw = lo_w + (np.arange(n) + GRID_JITTER[1]) * dw
    GU, GW = np.meshgrid(gu, gw, indexing="ij")
    span = pd.max() - pd.min()
    start = pd.min() - 0.01 * span - 1e-9
    origins = GU.reshape(-1, 1) * u + GW.reshape(-1, 1) * w + start * d
    nrays = n * n
    length_p = np.zeros(nrays)
    length_w = np.zeros(nrays)
    bad_p = np.zeros(nrays, bool)
    bad_w = np.zeros(nrays, bool)
    t, r, s = sorted_hits(mesh, ray, origins, d, span)
    if len(t):
        counts = np.bincount(r, minlength=nrays)
        first = np.concatenate([[0], np.cumsum(counts)[:-1]])
        rank = np.arange(len(t)) - first[r]
        # parity: alternate signs within each ray
        length_p = np.bincount(r, weights=np.where(rank % 2 == 1, t, -t), minlength=nrays)
        bad_p = counts % 2 == 1
        # winding: counter after each hit; segment to the next hit is inside if > 0
        csum = np.cumsum(s)
        base = np.concatenate([[0.0], csum])[first[r]]
        counter = csum - base
        same = np.zeros(len(t), bool)
        same[:-1] = r[:-1] == r[1:]
        seg = np.zeros(len(t))
        seg[:-1] = t[1:] - t[:-1]
        inside = same & (counter > 0)
        length_w = np.bincount(r, weights=np.where(inside, seg, 0.0), minlength=nrays)
        final = np.bincount(r, weights=s, minlength=nrays)
        neg = np.zeros(nrays, bool)
        np.logical_or.at(neg, r, counter < 0)
        bad_w = (np.abs(final) > 0.5) | neg
        hit = counts > 0
    else:
        hit = np.zeros(nrays, bool)
    cell = du * dw
    shape = (n, n)
    lp = _fill_invalid(length_p.reshape(shape), bad_p.reshape(shape))
    lw = _fill_invalid(length_w.reshape(shape), bad_w.reshape(shape))
    nhit = int(hit.sum())
    return AxisResult(
        parity=float(lp.sum() * cell),
        winding=float(lw.sum() * cell),
        invalid_parity=float(bad_p.sum() / nhit) if nhit else 1.0,
        invalid_winding=float(bad_w.sum() / nhit) if nhit else 1.0,
        hit_rays=nhit,
    )


def principal_axes(vertices: np.ndarray) -> np.ndarray:
    """Rows: the three principal directions of a vertex cloud (PCA)."""
    c = vertices - vertices.mean(axis=0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    if vt.shape[0] < 3:
        return np.eye(3)
    return vt


def ray_volume(mesh: trimesh.Trimesh, n: int = 150, backend: str = "auto", axes: np.ndarray | None = None):
    """Ray-cast volume along three axes (default: the principal axes).

    Returns
    -------
    results : list of AxisResult
      One per axis.
    backend : str
      The backend that ran (``embree`` or ``triangle``).
    """
    ray, name = intersector(mesh, backend)
    axes = principal_axes(mesh.vertices) if axes is None else np.asarray(axes, float)
    return [axis_volume(mesh, ray, a, n) for a in axes], name
