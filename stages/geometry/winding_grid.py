"""The winding field on a grid: cap cones closing a soup's holes, the winding numbers at the lattice nodes
from the signed ray counts (:mod:`stages.geometry.grid_counts`) less the caps' (coarse-to-fine), the remesh
of the solid by marching cubes, local thickness. The definition and the per-point queries are
:mod:`stages.geometry.winding`."""

from __future__ import annotations

import numpy as np

from stages.geometry.grid_counts import COUNT_CHUNK, coplanar_overlaps, line_counts  # noqa: F401 (re-exported)
from stages.geometry.grid_counts import signed_counts as _signed_counts
from stages.geometry.winding import (
    APEX_LIFT,
    BOUND_MARGIN,
    CAP_CELLS,
    CAP_CLEAR_CELLS,
    COARSE_STRIDE,
    CONE_NEAR,
    INSIDE,
    INTERP_MARGIN,
    LATTICE_JITTER,
    LEVEL_CELLS,
    MAX_GRID_POINTS,
    PAD_VOXELS,
    THICKNESS_MIN_REL,
    THICKNESS_SAMPLES,
    THICKNESS_STEPS,
    THIN_QUANTILE,
    gwn,
    gwn_exact,
)
from stages.lazy import lazy

trimesh = lazy("trimesh")
ndimage = lazy("scipy.ndimage")
sparse = lazy("scipy.sparse")
csgraph = lazy("scipy.sparse.csgraph")


def caps(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, list]:
    """Cones closing the boundary of an oriented soup.

    Returns (vertices, faces, cones): cap faces index into ``vertices``
    (the input's followed by one apex per cone); ``cones`` holds per cone
    (apex, bounding radius, area) for the bound on ``w_C``.
    """
    nv = len(vertices)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    lo, hi = np.minimum(e[:, 0], e[:, 1]), np.maximum(e[:, 0], e[:, 1])
    sign = np.where(e[:, 0] < e[:, 1], 1, -1)
    key = lo * nv + hi
    uk, inv = np.unique(key, return_inverse=True)
    net = np.bincount(inv.reshape(-1), weights=sign, minlength=len(uk)).astype(np.int64)
    bad = net != 0
    if not bad.any():
        return vertices, np.zeros((0, 3), np.int64), []
    a, b = uk[bad] // nv, uk[bad] % nv
    n = net[bad]
    # a directed boundary edge s->t, |n| times (n > 0: lo->hi)
    s = np.where(n > 0, a, b)
    t = np.where(n > 0, b, a)
    reps = np.abs(n)
    s, t = np.repeat(s, reps), np.repeat(t, reps)
    g = sparse.coo_matrix((np.ones(len(s)), (s, t)), shape=(nv, nv))
    _, label = csgraph.connected_components(g, directed=False)
    comp = label[s]
    verts = [np.asarray(vertices, np.float64)]
    cap_faces, cones = [], []
    for k, c in enumerate(np.unique(comp)):
        sel = comp == c
        es, et = s[sel], t[sel]
        pts = vertices[np.unique(np.concatenate([es, et]))]
        center = pts.mean(axis=0)
        # vector area of the loop: the cap's normal must close the part, so
        # the cap (t, s, apex) has vector area minus the loop's
        va = 0.5 * np.cross(vertices[es] - center, vertices[et] - center).sum(axis=0)
        size = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
        nrm = np.linalg.norm(va)
        apex = center - (va / nrm if nrm > 1e-12 * max(size, 1e-300) ** 2 else 0.0) * APEX_LIFT * size
        idx = nv + k
        verts.append(apex[None])
        cap_faces.append(np.stack([et, es, np.full(len(es), idx)], axis=1))
        tri = np.stack([vertices[et], vertices[es], np.broadcast_to(apex, (len(es), 3))], axis=1)
        area = float(np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum() / 2)
        radius = float(np.linalg.norm(np.concatenate([pts, apex[None]]) - apex, axis=1).max())
        start = sum(len(x) for x in cap_faces) - len(es)
        cones.append((apex, radius, area, start, start + len(es)))
    return np.concatenate(verts), np.concatenate(cap_faces).astype(np.int64), cones


def _coarse_bound(axes: list[np.ndarray], cones: list, stride: int) -> tuple[np.ndarray, list]:
    """Bound of ``|w_C|`` on the coarse lattice (every ``stride``-th grid point).

    ``|w_C(x)|`` is at most the sum over cones of ``A / (4 pi d^2)``, ``d``
    the distance from x to the cone's bounding ball; the balls are grown by
    a coarse cell's diagonal so the bound at a coarse node holds for every
    fine point of the cells around it. Returns (bound, coarse axes).
    """
    h = float(axes[0][1] - axes[0][0])
    ca = [a[0] + np.arange(int(np.ceil((len(a) - 1) / stride)) + 1) * stride * h for a in axes]
    grow = stride * h * np.sqrt(3.0)
    C = np.stack(np.meshgrid(*ca, indexing="ij"), axis=-1).reshape(-1, 3)
    bound = np.zeros(len(C))
    for apex, radius, area, _, _ in cones:
        d = np.linalg.norm(C - apex, axis=1) - radius - grow
        with np.errstate(divide="ignore"):
            bound += np.where(d > 0, area / (4 * np.pi * np.maximum(d, 1e-300) ** 2), np.inf)
    return bound.reshape(tuple(len(a) for a in ca)), ca


def _cap_winding(cv: np.ndarray, cf: np.ndarray, cones: list, pts: np.ndarray, W: np.ndarray) -> np.ndarray:
    """``w_C`` at points, good enough to decide ``W - w_C > 1/2``: each cone is
    evaluated exactly where its bound reaches CONE_NEAR; where the bound of
    the others could still flip the decision, all of the cap is."""
    wc = np.zeros(len(pts))
    far = np.zeros(len(pts))
    for apex, radius, area, a, b in cones:
        d = np.linalg.norm(pts - apex, axis=1) - radius
        with np.errstate(divide="ignore"):
            bound = np.where(d > 0, area / (4 * np.pi * np.maximum(d, 1e-300) ** 2), np.inf)
        near = bound >= CONE_NEAR
        if near.any():
            wc[near] += gwn_exact(cv, cf[a:b], pts[near])
        far += np.where(near, 0.0, bound)
    unsure = np.abs(W - wc - INSIDE) <= far
    if unsure.any():
        wc[unsure] = gwn_exact(cv, cf, pts[unsure])
    return wc


def _upsample(cells: np.ndarray, stride: int, shape: tuple) -> np.ndarray:
    """Coarse cell flags (cell j spans fine indices j*stride .. (j+1)*stride) to fine points."""
    out = cells
    for k in range(3):
        out = np.repeat(out, stride, axis=k)
    pad = [(0, max(0, shape[k] - out.shape[k])) for k in range(3)]
    return np.pad(out, pad, mode="edge")[tuple(slice(0, n) for n in shape)]


def _cells_any(nodes: np.ndarray) -> np.ndarray:
    """Per coarse cell: any of its 8 corner nodes set."""
    c = np.zeros(tuple(max(1, n - 1) for n in nodes.shape), bool)
    for a in (0, 1):
        for b in (0, 1):
            for d in (0, 1):
                c |= nodes[a : a + c.shape[0], b : b + c.shape[1], d : d + c.shape[2]]
    return c


def _cells_all(nodes: np.ndarray) -> np.ndarray:
    """Per coarse cell: all of its 8 corner nodes set."""
    c = np.ones(tuple(max(1, n - 1) for n in nodes.shape), bool)
    for a in (0, 1):
        for b in (0, 1):
            for d in (0, 1):
                c &= nodes[a : a + c.shape[0], b : b + c.shape[1], d : d + c.shape[2]]
    return c


def _corners_any(cells: np.ndarray, shape: tuple) -> np.ndarray:
    """Per coarse node (grid ``shape``): a corner of any set cell."""
    out = np.zeros(shape, bool)
    for a in (0, 1):
        for b in (0, 1):
            for d in (0, 1):
                out[a : a + cells.shape[0], b : b + cells.shape[1], d : d + cells.shape[2]] |= cells
    return out


def winding_grid(soup: trimesh.Trimesh, axes: list[np.ndarray], backend: str = "auto"):
    """``w > 1/2`` at every grid point, and ``w`` where it was evaluated (NaN elsewhere).

    Returns (inside bool grid, w float32 grid, stats dict).
    """
    inside, w, stats, _, _ = winding_field(soup, axes, backend)
    return inside, w, stats


def winding_field(soup: trimesh.Trimesh, axes: list[np.ndarray], backend: str = "auto"):
    """``winding_grid`` and what the remesh needs to make ``w`` exact where it was interpolated.

    Returns (inside, w, stats, approx, exact): ``approx`` flags the points whose ``w`` was so
    interpolated (None when none was, ``stats["soup_clear_interpolated"]``), and ``exact(idx)``
    gives ``w`` at grid indices ``idx`` (n, 3) as the points next to the cap get it
    (``_cap_winding``), the same value per point.

    Cells near the cap take ``w_C`` exactly, except where they are clear of the soup: there
    ``w = W - w_C`` itself is harmonic (the cap is no singularity of ``w``: ``W`` and ``w_C`` jump
    by one across it together), so ``w`` is interpolated trilinearly from the coarse nodes and
    decided unless within INTERP_MARGIN of 1/2, as in the cells clear of the cap.
    """
    cv, cf, cones = caps(soup.vertices, soup.faces)
    closed = trimesh.Trimesh(cv, np.concatenate([soup.faces, cf]), process=False)
    W, valid = _signed_counts(closed, axes, backend, coplanar_overlaps(closed))
    # per point: the count of any valid axis (the median of three when all agree in number)
    nvalid = valid.sum(axis=0)
    Wm = np.where(valid, W, 0).astype(np.int32)
    Wsel = np.where(nvalid > 0, np.rint(Wm.sum(axis=0) / np.maximum(nvalid, 1)), 0).astype(np.int32)
    shape = Wsel.shape
    need = nvalid == 0
    inside = Wsel >= 1
    w = np.full(shape, np.nan, np.float32)
    n_cap = n_interp = n_soup = 0
    approx = None
    if cones:
        S = COARSE_STRIDE
        bound, ca = _coarse_bound(axes, cones, S)
        hot = bound >= INSIDE - BOUND_MARGIN  # coarse nodes where w_C may matter
        if hot.any():
            # w_C and the distance to the cap at the corners of every cell touching a hot node
            cells = _cells_any(hot)
            nodes = ndimage.binary_dilation(hot, np.ones((3, 3, 3), bool)) | hot
            ni = np.argwhere(nodes)
            npts = np.stack([ca[k][ni[:, k]] for k in range(3)], axis=1)
            wc = np.zeros(hot.shape)
            wc[nodes] = gwn_exact(cv, cf, npts)
            dc = np.zeros(hot.shape)
            dc[nodes] = point_distance(npts, cv, cf)
            h = float(axes[0][1] - axes[0][0])
            clear = _cells_all(nodes & (dc > CAP_CLEAR_CELLS * S * h))  # far from the cap: w_C smooth there
            near = _upsample(cells, S, shape) & ~need
            smooth = _upsample(cells & clear, S, shape) & near
            # smooth cells: trilinear w_C; decided unless within INTERP_MARGIN of 1/2
            si = np.argwhere(smooth)
            wi = ndimage.map_coordinates(wc, (si / S).T, order=1, mode="nearest")
            wv = Wsel[smooth] - wi
            sure = np.abs(wv - INSIDE) > INTERP_MARGIN
            inside[smooth] = np.where(sure, wv > INSIDE, inside[smooth])
            wflat = np.where(sure, wv, np.nan).astype(np.float32)
            w[smooth] = wflat
            n_interp = int(sure.sum())
            exact = near & ~smooth
            exact[tuple(si[~sure].T)] = True
            approx = _soup_clear(soup, Wsel, need, cells & ~clear, nodes, wc, ca, S, h, exact, inside, w)
            n_soup = 0 if approx is None else int(approx.sum())
            idx = np.argwhere(exact)
            n_cap = len(idx)
            if n_cap:
                pts = np.stack([axes[k][idx[:, k]] for k in range(3)], axis=1)
                wv = Wsel[exact] - _cap_winding(cv, cf, cones, pts, Wsel[exact])
                w[exact] = wv
                inside[exact] = wv > INSIDE
    idx = np.argwhere(need)
    if len(idx):
        pts = np.stack([axes[k][idx[:, k]] for k in range(3)], axis=1)
        wv = gwn(soup.vertices, soup.faces, pts)
        w[need] = wv
        inside[need] = wv > INSIDE
    stats = {
        "cones": len(cones),
        "cap_evaluations": int(n_cap),
        "cap_interpolated": n_interp,
        "soup_clear_interpolated": n_soup,
        "direct_evaluations": len(idx),
        "invalid_ray_share": float(1.0 - valid.mean()),
    }

    def exact_at(ix: np.ndarray) -> np.ndarray:
        pts = np.stack([axes[k][ix[:, k]] for k in range(3)], axis=1)
        wi = Wsel[tuple(ix.T)]
        return (wi - _cap_winding(cv, cf, cones, pts, wi)).astype(np.float32)

    return inside, w, stats, (approx if n_soup else None), exact_at


def _soup_clear(soup, Wsel, need, cand, nodes, wc, ca, S, h, exact, inside, w) -> np.ndarray | None:
    """Decide the points of ``exact`` in candidate coarse cells ``cand`` that are clear of the soup by the
    trilinear ``w`` of their corners (see ``winding_field``); they leave ``exact``, and ``w`` there holds the
    interpolated value, to be made exact where the remesh reads it. Returns the mask of the points so
    decided (None when none was)."""
    shape = Wsel.shape
    # nodes on the fine grid (the last coarse node can lie past it: no ray count there)
    inb = [np.arange(len(c)) * S <= n - 1 for c, n in zip(ca, shape, strict=True)]
    ok = nodes & inb[0][:, None, None] & inb[1][None, :, None] & inb[2][None, None, :]
    cc = _cells_all(ok) & cand
    if not cc.any():
        return None
    # distance to the soup at the corners of the candidate cells only (libigl's AABB tree)
    corner = _corners_any(cc, nodes.shape)
    ni = np.argwhere(corner)
    fi = ni * S
    corner[tuple(ni[need[tuple(fi.T)]].T)] = False  # a node without a ray count has no exact W
    ni = np.argwhere(corner)
    fi = ni * S
    dm = np.zeros(nodes.shape)
    dm[corner] = point_distance(np.stack([ca[k][ni[:, k]] for k in range(3)], axis=1), soup.vertices, soup.faces)
    # a corner farther than a coarse cell from the soup: no face reaches into the cell (its points lie
    # within half a diagonal, 0.87 of a cell, of a corner), so w is harmonic across it
    wclear = cc & _cells_all(corner & (dm > CAP_CLEAR_CELLS * S * h))
    sel = _upsample(wclear, S, shape) & exact
    if not sel.any():
        return None
    wn = np.zeros(nodes.shape)
    wn[corner] = Wsel[tuple(fi.T)] - wc[corner]
    si = np.argwhere(sel)
    wv = ndimage.map_coordinates(wn, (si / S).T, order=1, mode="nearest")
    sure = np.abs(wv - INSIDE) > INTERP_MARGIN
    done = si[sure]
    inside[tuple(done.T)] = wv[sure] > INSIDE
    w[tuple(done.T)] = wv[sure]
    exact[tuple(done.T)] = False
    approx = np.zeros(shape, bool)
    approx[tuple(done.T)] = True
    return approx


def local_thickness(soup: trimesh.Trimesh, faces_mask: np.ndarray, n: int, seed: int) -> np.ndarray:
    """Local thickness of the solid behind the masked faces: along the inward
    normal from area-weighted samples, the distance where ``w`` drops back to
    1/2 (log-spaced steps; NaN where the solid does not end within the extent
    or the back of the face is not inside)."""
    if not faces_mask.any():
        return np.zeros(0)
    sub = trimesh.Trimesh(soup.vertices, soup.faces[faces_mask], process=False)
    pts, fid = trimesh.sample.sample_surface(sub, n, seed=seed)
    nrm = sub.face_normals[fid]
    ext = float(soup.extents.max())
    t = np.geomspace(ext * THICKNESS_MIN_REL, ext, THICKNESS_STEPS)
    q = pts[:, None, :] - t[None, :, None] * nrm[:, None, :]
    inside = (gwn(soup.vertices, soup.faces, q.reshape(-1, 3)) > INSIDE).reshape(len(pts), len(t))
    out = np.full(len(pts), np.nan)
    ends = ~inside
    first = np.argmax(ends, axis=1)
    ok = inside[:, 0] & ends.any(axis=1)
    out[ok] = np.sqrt(t[first[ok] - 1] * t[first[ok]])
    return out


def point_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    import igl

    if len(faces) == 0:
        return np.full(len(points), np.inf)
    d2, _, _ = igl.point_mesh_squared_distance(
        np.ascontiguousarray(points, np.float64),
        np.ascontiguousarray(vertices, np.float64),
        np.ascontiguousarray(faces, np.int64),
    )
    return np.sqrt(np.asarray(d2))


def winding_remesh(
    soup: trimesh.Trimesh,
    boundary: np.ndarray,
    resolution: int = 128,
    max_resolution: int = 256,
    min_cells_across: float = 4.0,
    seed: int = 0,
    backend: str = "auto",
):
    """Marching cubes of the winding-number solid of an oriented soup.

    ``boundary`` marks the faces that bound the solid (``classify_faces``);
    the level sits on them. Returns (mesh or None when no grid point is
    inside, info dict: ``resolution``, ``voxel``, ``thickness``, work counts).
    """
    from skimage.measure import marching_cubes

    ext = float(soup.extents.max())
    h = ext / resolution
    h_min = ext / max_resolution
    thickness = None
    if boundary.any():
        t = local_thickness(soup, boundary, THICKNESS_SAMPLES, seed)
        t = t[np.isfinite(t) & (t > 0)]
        if len(t):
            thickness = float(np.quantile(t, THIN_QUANTILE))
            h = min(h, max(thickness / min_cells_across, h_min))
    # the bound on the work: never more than MAX_GRID_POINTS grid points
    span = soup.extents + 2 * (PAD_VOXELS + 1) * h
    while np.prod(np.ceil(span / h) + 1) > MAX_GRID_POINTS:
        h *= 1.1
        span = soup.extents + 2 * (PAD_VOXELS + 1) * h
    lo = soup.bounds[0] - (PAD_VOXELS + np.array(LATTICE_JITTER)) * h
    n = np.ceil((soup.bounds[1] + PAD_VOXELS * h - lo) / h).astype(int) + 1
    axes = [lo[k] + np.arange(n[k]) * h for k in range(3)]
    inside, w, stats, approx, exact_at = winding_field(soup, axes, backend)
    # the solid ends at the input's bounding box (w can exceed 1/2 past it, before the mouth of
    # nested open boxes; the Monte-Carlo references sample that box)
    blo, bhi = soup.bounds
    for k in range(3):
        out_k = (axes[k] < blo[k]) | (axes[k] > bhi[k])
        sl = [slice(None)] * 3
        sl[k] = out_k
        inside[tuple(sl)] = False
    info = {"resolution": int(round(ext / h)), "voxel": float(h), "thickness": thickness, **stats}
    if not inside.any():
        return None, info
    # crossing points: a 6-neighbour on the other side
    st = ndimage.generate_binary_structure(3, 1)
    cross = (ndimage.binary_dilation(inside, st) & ~inside) | (
        inside & ~ndimage.binary_erosion(inside, st, border_value=0)
    )
    idx = np.argwhere(cross)
    pts = np.stack([axes[k][idx[:, k]] for k in range(3)], axis=1)
    d = point_distance(pts, soup.vertices, soup.faces[boundary])
    cap = CAP_CELLS * h
    mag = np.minimum(d, cap)
    level = d > LEVEL_CELLS * h
    if level.any():
        # (w - 1/2) / |grad w| from central differences where w is known
        li = idx[level]
        if approx is not None:
            # the level's w and its neighbours' as the cap's points get them, not interpolated
            nb = [li]
            for k in range(3):
                for step in (1, -1):
                    x = li.copy()
                    x[:, k] = np.clip(x[:, k] + step, 0, n[k] - 1)
                    nb.append(x)
            nb = np.unique(np.concatenate(nb), axis=0)
            nb = nb[approx[tuple(nb.T)]]
            if len(nb):
                w[tuple(nb.T)] = exact_at(nb)
        wv = w[tuple(li.T)].astype(np.float64)
        g2 = np.zeros(len(li))
        for k in range(3):
            up, dn = li.copy(), li.copy()
            up[:, k] = np.minimum(up[:, k] + 1, n[k] - 1)
            dn[:, k] = np.maximum(dn[:, k] - 1, 0)
            g = (w[tuple(up.T)].astype(np.float64) - w[tuple(dn.T)].astype(np.float64)) / (2 * h)
            g2 += np.where(np.isfinite(g), g, 0.0) ** 2
        ok = np.isfinite(wv) & (g2 > 0)
        est = np.abs(wv - INSIDE) / np.sqrt(np.where(ok, g2, 1.0))
        sel = np.flatnonzero(level)[ok]
        mag[sel] = np.minimum(est[ok], cap)
    mag = np.maximum(mag, 1e-6 * h)  # no exact zeros: marching cubes needs a strict sign
    sdf = np.where(inside, cap, -cap).astype(np.float32)
    sdf[tuple(idx.T)] = np.where(inside[tuple(idx.T)], mag, -mag)
    border = _touches_border(inside)
    if border:
        # the solid reaches the grid's edge (w > 1/2 beyond the padding, e.g. before the mouth of
        # nested open boxes): an outside layer closes it there; the definition check measures the cut
        sdf = np.pad(sdf, 1, constant_values=-cap)
    verts, faces, _, _ = marching_cubes(sdf, level=0.0, spacing=(h, h, h), gradient_direction="descent")
    out = trimesh.Trimesh(verts + lo - (h if border else 0.0), faces, process=True)
    info["border_closed"] = border
    if out.volume < 0:
        out.invert()
    info["crossing_points"] = len(idx)
    info["level_points"] = int(level.sum())
    return out, info


def _touches_border(inside: np.ndarray) -> bool:
    """Any inside grid point on the grid's outer faces."""
    return bool(inside[[0, -1]].any() or inside[:, [0, -1]].any() or inside[:, :, [0, -1]].any())
