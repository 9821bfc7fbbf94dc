"""Robust remesh of what light repair cannot close: a signed distance field
on a grid, then marching cubes.

* **Sign** (inside/outside) comes from parallel rays along the three grid
  axes, one ray per grid column: a grid point is inside a ray's hits by
  parity. A ray with an odd hit count passed through a hole and does not
  vote; a point's sign is the majority of the valid votes, and points with
  no valid vote take their nearest voted neighbour's. Parity ignores
  winding, so flipped or inconsistent faces do no harm.
* **Magnitude** is the distance to the input surface, from a k-d tree of
  dense surface samples, computed in a narrow band around the sign change
  (elsewhere a constant), so the zero level sits on the input surface to a
  fraction of a voxel and spans holes where the votes flip.
* **Resolution** adapts: ``resolution`` cells along the longest side, made
  finer (up to ``max_resolution``) when the mean thickness of the shape,
  estimated as 2 V / A from the votes, is under ``min_cells_across`` voxels.

Marching cubes is scikit-image's; the result is verified by the caller.
"""

from __future__ import annotations

import numpy as np

from stages.geometry.raycast import grid_rays, intersector, sorted_hits
from stages.lazy import lazy

trimesh = lazy("trimesh")
ndimage = lazy("scipy.ndimage")
spatial = lazy("scipy.spatial")

#: Grid points per voxel edge of surface samples (sample spacing = h / this).
SAMPLES_PER_VOXEL = 3
#: Most surface samples drawn, whatever the resolution.
MAX_SAMPLES = 1_000_000
#: Voxels of padding around the bounding box.
PAD_VOXELS = 3
#: Offset of the grid lattice, in voxels, per axis.
LATTICE_JITTER = (0.1234567, 0.2345678, 0.3456789)
#: An axis whose hit rays are mostly odd (through holes) does not define an
#: inside; with fewer than two such axes defined the remesh gives up.
MAX_INVALID_SHARE = 0.5
#: Half-width of the band where distances are computed exactly, in voxels.
BAND_VOXELS = 2


def _occupancy(mesh: trimesh.Trimesh, axes: list[np.ndarray], ray) -> np.ndarray:
    """Majority parity vote of the three axis ray families at every grid point."""
    shape = tuple(len(a) for a in axes)
    votes = np.zeros(shape, np.int16)
    valid = np.zeros(shape, np.int16)
    invalid_share = []
    lo = mesh.bounds[0] - 1.0
    for k in range(3):
        i, j, origins, d = grid_rays(axes, lo, k)
        span = float(axes[k][-1] - lo[k])
        t, r, _ = sorted_hits(mesh, ray, origins, d, span)
        t = t + lo[k]  # coordinate along axis k
        nr = len(origins)
        counts = np.bincount(r, minlength=nr)
        ok = counts % 2 == 0
        hit = counts > 0
        invalid_share.append(float((~ok & hit).sum() / max(hit.sum(), 1)))
        # number of hits before each grid coordinate along its ray, by a
        # search in one sorted array of (ray, t) keys
        span = float(axes[k][-1] - lo[k]) + 2.0
        keys = r * span + (t - lo[k])
        q = (np.arange(nr)[:, None] * span + (axes[k][None, :] - lo[k])).ravel()
        before = np.searchsorted(keys, q) - np.repeat(np.concatenate([[0], np.cumsum(counts)[:-1]]), len(axes[k]))
        inside = (before % 2 == 1).reshape(len(axes[i]), len(axes[j]), len(axes[k]))
        good = np.repeat(ok, len(axes[k])).reshape(inside.shape)
        perm = np.argsort([i, j, k])
        votes += np.transpose(inside & good, perm).astype(np.int16)
        valid += np.transpose(good, perm).astype(np.int16)
    if sum(x <= MAX_INVALID_SHARE for x in invalid_share) < 2:
        raise ValueError(
            "no well-defined inside: most rays cross an odd number of surfaces on "
            f"{sum(x > MAX_INVALID_SHARE for x in invalid_share)} of 3 axes (an open sheet or a soup)"
        )
    occ = 2 * votes > valid
    unknown = valid == 0
    if unknown.any() and not unknown.all():
        _, idx = ndimage.distance_transform_edt(unknown, return_indices=True)
        occ = occ[tuple(idx)]
    return occ


def remesh(
    mesh: trimesh.Trimesh,
    resolution: int = 128,
    max_resolution: int = 256,
    min_cells_across: float = 4.0,
    seed: int = 0,
    backend: str = "auto",
) -> tuple[trimesh.Trimesh, dict]:
    """Watertight remesh of ``mesh`` (any soup) by signed distance + marching cubes.

    Returns
    -------
    mesh : trimesh.Trimesh
      Outward-oriented marching-cubes surface (may still need verification).
    info : dict
      ``resolution`` (cells along the longest side), ``voxel`` (edge length,
      input units).
    """
    from skimage.measure import marching_cubes

    ray, _ = intersector(mesh, backend)
    ext = float(mesh.extents.max())
    h = ext / resolution
    for attempt in range(2):
        # lattice origin off the mesh's symmetry, so rays rarely meet edges
        lo = mesh.bounds[0] - (PAD_VOXELS + np.array(LATTICE_JITTER)) * h
        n = np.ceil((mesh.bounds[1] + PAD_VOXELS * h - lo) / h).astype(int) + 1
        axes = [lo[k] + np.arange(n[k]) * h for k in range(3)]
        occ = _occupancy(mesh, axes, ray)
        vol = occ.sum() * h**3
        thickness = 2.0 * vol / max(mesh.area, 1e-300)
        finer = max(thickness / min_cells_across, ext / max_resolution)
        if attempt == 0 and finer < h * 0.99:
            h = finer
            continue
        break
    # distances in a band around the sign change
    band = ndimage.binary_dilation(occ, iterations=BAND_VOXELS) & ~ndimage.binary_erosion(occ, iterations=BAND_VOXELS)
    spacing = h / SAMPLES_PER_VOXEL
    count = int(min(MAX_SAMPLES, max(10_000, mesh.area / spacing**2)))
    samples, _ = trimesh.sample.sample_surface(mesh, count, seed=seed)
    samples = np.concatenate([samples, mesh.vertices])
    tree = spatial.cKDTree(samples)
    cap = (BAND_VOXELS + 1) * h
    dist = np.full(occ.shape, cap)
    idx = np.argwhere(band)
    pts = np.stack([axes[k][idx[:, k]] for k in range(3)], axis=1)
    # the bound keeps queries across a hole (far from any sample) cheap;
    # capped values on both sides still put the zero level between them
    d, _ = tree.query(pts, distance_upper_bound=cap, workers=-1)
    dist[tuple(idx.T)] = np.minimum(d, cap)
    sdf = np.where(occ, dist, -dist)
    if not (sdf > 0).any():
        raise ValueError("remesh: no grid point is inside the mesh")
    verts, faces, _, _ = marching_cubes(sdf, level=0.0, spacing=(h, h, h), gradient_direction="descent")
    out = trimesh.Trimesh(verts + lo, faces, process=True)
    if out.volume < 0:
        out.invert()
    return out, {"resolution": int(round(ext / h)), "voxel": float(h)}
