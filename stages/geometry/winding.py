"""Solids of open, overlapping, multi-part meshes by the generalized winding number.

The solid of a consistently oriented triangle soup is the region where its
generalized winding number ``w`` (Jacobson et al. 2013) exceeds 1/2: it closes
holes and open bottoms, unions overlapping parts, and gives a single-sided
sheet no volume (``w`` stays below 1/2 on both of its sides). ``w`` itself is
libigl's ``fast_winding_number`` (Barill et al. 2018).

Evaluating ``w`` at every grid point is slow near the surface, so the grid
uses an exact identity instead. Close the soup ``M`` with a *cap* ``C``: one
cone per connected component of its boundary edges, from an apex lifted off
the hole (so no cap face is coplanar with an input face). ``M + C`` is a
closed cycle whose winding number ``W`` is an integer, counted exactly by
signed ray crossings along the grid lines (Embree), and

    w(x) = W(x) - w_C(x).

``w_C`` is evaluated only where it can matter: ``|w_C(x)|`` is at most
``A_k / (4 pi d_k(x)^2)`` summed over the cones (area ``A_k``, distance
``d_k`` to the cone's bounding ball), and where that bound is under 1/2 the
integer ``W`` alone decides ``w > 1/2``. Rays whose crossings do not sum to
zero (an edge hit, coplanar faces) are replaced by another axis's count, and
points with no valid count get ``w`` directly.

The solid is clipped to the input's bounding box: ``w`` can exceed 1/2 past
it (before the mouth of nested open boxes), and the Monte-Carlo references
sample that box.

The surface is marching cubes of a signed field: the sign from ``w``, the
magnitude the exact distance to the faces that bound the solid (so the level
sits on the input faces), or ``(w - 1/2) / |grad w|`` where the boundary is
the level set of ``w`` spanning a hole (a smooth field, so the closing surface
is not a staircase). Thin parts refine the grid: the cell is at most
``1 / min_cells_across`` of the thinnest decile of local thickness, measured
by rays cast inward from the bounding faces, within ``max_resolution`` cells
and ``MAX_GRID_POINTS`` grid points (the bound on the work).
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from stages.geometry.raycast import intersector, sorted_hits

#: A point is inside the solid where its winding number exceeds this.
INSIDE = 0.5
#: Error of libigl's fast winding number against the exact one (its
#: Barnes-Hut far field, beta = 2), measured below 2e-3 on our meshes.
FWN_ERROR = 2e-3
#: Face classes (``classify_faces``).
BOUNDARY, SHEET, INTERNAL = 0, 1, 2
#: A face bounds the solid only where one side's winding number exceeds 1/2 by this.
SHEET_MARGIN = 0.05
#: Sample points per face for classification: barycentric coordinates.
FACE_BARY = np.array([[1 / 3, 1 / 3, 1 / 3], [4 / 6, 1 / 6, 1 / 6], [1 / 6, 4 / 6, 1 / 6], [1 / 6, 1 / 6, 4 / 6]])
#: Meshes with more faces are classified by one sample per face (a fine
#: tessellation has no large face that is partly inside another part).
FOUR_SAMPLE_FACES = 5000
#: Offset of the classification samples off each face, share of the diagonal.
OFFSET_REL = 1e-4
#: An open part is flipped when the mean winding number of the part alone on
#: both sides of its faces is below minus this (it encloses volume on the
#: side its normals point to); sheets (mean near zero) keep the source's side.
ORIENT_MARGIN = 0.1
#: Cone apex lifted off its hole by this share of the hole's size.
APEX_LIFT = 0.25
#: Where the cap's bound reaches 1/2 minus this, ``w_C`` is evaluated.
BOUND_MARGIN = 0.05
#: A cone is evaluated at a point where its bound reaches this (the rest is bounded).
CONE_NEAR = 0.01
#: Coarse lattice stride (grid cells) for the cap's bound and interpolation.
COARSE_STRIDE = 4
#: A coarse cell whose corners are farther than this many coarse cells from
#: the cap takes w_C by trilinear interpolation (w_C is harmonic there) ...
CAP_CLEAR_CELLS = 1.0
#: ... unless the interpolated w is within this of 1/2 (then it is evaluated).
INTERP_MARGIN = 0.05
#: Voxels of padding around the bounding box; lattice offset per axis (voxels).
PAD_VOXELS = 3
LATTICE_JITTER = (0.1234567, 0.2345678, 0.3456789)
#: Most grid points (the bound on a remesh's work; 256^3).
MAX_GRID_POINTS = 256**3
#: Local thickness: samples, log-spaced steps along the inward normal, and the
#: first step (share of the extent).
THICKNESS_SAMPLES = 256
THICKNESS_STEPS = 24
THICKNESS_MIN_REL = 1e-3
#: Local thickness quantile (area-weighted) that sets the cell size.
THIN_QUANTILE = 0.1
#: A crossing point farther than this many cells from every bounding face
#: lies on the level set of ``w`` (a hole's closing surface).
LEVEL_CELLS = 1.0
#: Field magnitude away from the surface, in cells.
CAP_CELLS = 3.0
#: Multiplier of the plane hash in ``coplanar_overlaps`` (an odd 64-bit constant, FNV-1a's prime).
PLANE_HASH = 0x100000001B3


#: Recent libigl fast-winding-number hierarchies kept for reuse (keyed by the mesh's content).
FWN_CACHE_SIZE = 2
_fwn_cache: dict = {}


def gwn(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Generalized winding number of a triangle soup at ``points`` (libigl's
    ``FastWindingNumberBVH``, the same evaluation as ``igl.fast_winding_number``;
    the hierarchy of a recent mesh is reused, not rebuilt)."""
    import hashlib

    import igl

    if len(points) == 0 or len(faces) == 0:
        return np.zeros(len(points))
    v = np.ascontiguousarray(vertices, np.float64)
    f = np.ascontiguousarray(faces, np.int64)
    key = (v.shape, f.shape, hashlib.blake2b(v.tobytes(), digest_size=16).digest(),
           hashlib.blake2b(f.tobytes(), digest_size=16).digest())
    bvh = _fwn_cache.get(key)
    if bvh is None:
        bvh = igl.FastWindingNumberBVH()
        bvh.init(v, f)
        while len(_fwn_cache) >= FWN_CACHE_SIZE:
            _fwn_cache.pop(next(iter(_fwn_cache)))
        _fwn_cache[key] = bvh
    return np.asarray(bvh.winding_number(np.ascontiguousarray(points, np.float64)))


def gwn_exact(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Exact generalized winding number (libigl's ``winding_number``), for the caps:
    their long, thin fan triangles make the fast evaluation slower than the exact one
    (33 vs 13 microseconds per point for a 199-triangle cap, measured)."""
    import igl

    if len(points) == 0 or len(faces) == 0:
        return np.zeros(len(points))
    used = np.unique(faces)
    remap = np.full(len(vertices), -1, np.int64)
    remap[used] = np.arange(len(used))
    return np.asarray(igl.winding_number(np.ascontiguousarray(vertices[used], np.float64),
                                         np.ascontiguousarray(remap[faces], np.int64),
                                         np.ascontiguousarray(points, np.float64)))


def face_samples(mesh: trimesh.Trimesh, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """Points just behind and just in front of each face (F, k, 3) each: k = 4
    on meshes of at most FOUR_SAMPLE_FACES faces, the centroid (k = 1) above."""
    tri = mesh.triangles
    bary = FACE_BARY if len(tri) <= FOUR_SAMPLE_FACES else FACE_BARY[:1]
    p = np.einsum("kj,fjd->fkd", bary, tri)
    n = mesh.face_normals[:, None, :]
    return p - eps * n, p + eps * n


def side_winding(mesh: trimesh.Trimesh, eps: float, others=()) -> tuple[np.ndarray, np.ndarray]:
    """Winding numbers (F, k) behind and in front of each face, of ``mesh`` plus ``others``."""
    back, front = face_samples(mesh, eps)
    q = np.concatenate([back.reshape(-1, 3), front.reshape(-1, 3)])
    w = gwn(mesh.vertices, mesh.faces, q)
    for o in others:
        w = w + gwn(o.vertices, o.faces, q)
    w = w.reshape(2, len(mesh.faces), -1)
    return w[0], w[1]


def classify_faces(wb: np.ndarray, wf: np.ndarray) -> np.ndarray:
    """Per face, from the winding numbers at its samples behind (``wb``) and in front (``wf``).

    BOUNDARY where one side is clearly inside (above 1/2 by SHEET_MARGIN) and
    the other outside at some sample; INTERNAL where both sides are inside
    everywhere; SHEET otherwise (no side clearly inside: it bounds no volume).
    """
    cross = ((wb > INSIDE + SHEET_MARGIN) & (wf <= INSIDE)) | ((wf > INSIDE + SHEET_MARGIN) & (wb <= INSIDE))
    out = np.full(len(wb), SHEET)
    out[((wb > INSIDE) & (wf > INSIDE)).all(axis=1)] = INTERNAL
    out[cross.any(axis=1)] = BOUNDARY
    return out


def without_sheets(mesh: trimesh.Trimesh, eps: float, others=(), sides=None) -> tuple[trimesh.Trimesh, np.ndarray]:
    """``mesh`` less its sheet faces (classified with ``others`` in the field; ``sides``: the
    winding numbers of ``mesh`` + ``others`` at its samples when known); returns (mesh, class per face)."""
    wb, wf = sides if sides is not None else side_winding(mesh, eps, others)
    cls = classify_faces(wb, wf)
    kept = trimesh.Trimesh(mesh.vertices, mesh.faces[cls != SHEET], process=False)
    kept.remove_unreferenced_vertices()
    return kept, cls


def orient_parts(parts: list[trimesh.Trimesh], eps: float, sides: list | None = None) -> int:
    """Flip (in place) open parts that enclose volume on their front side; returns how many.

    ``sides``, when a list, receives per part its own ``side_winding`` (None for a flipped part)."""
    flipped = 0
    for p in parts:
        if len(p.faces) == 0:
            if sides is not None:
                sides.append(None)
            continue
        wb, wf = side_winding(p, eps)
        a = p.area_faces
        m = float(((wb + wf).mean(axis=1) * a).sum() / (2.0 * max(a.sum(), 1e-300)))
        if m < -ORIENT_MARGIN:
            p.invert()
            flipped += 1
        if sides is not None:
            sides.append(None if m < -ORIENT_MARGIN else (wb, wf))
    return flipped


def oriented_source(vertices: np.ndarray, faces: np.ndarray, sheets: bool = True,
                    orient: bool = True) -> tuple[trimesh.Trimesh, int]:
    """The source as the winding number sees it: coincident vertices merged,
    duplicate and degenerate faces dropped, each part consistently wound,
    closed parts outward (an inward part inside another stays: a cavity),
    open parts oriented by ``orient_parts`` and, with ``sheets`` True, sheet
    faces removed (``without_sheets``); ``orient`` False skips the open
    parts' orientation (known to flip none). Returns (mesh, parts flipped)."""
    from stages.geometry import repair

    mesh, _, _ = repair.cleaned(vertices, faces)
    parts = repair.split_bodies(mesh)
    for p in parts:
        if not p.is_winding_consistent:
            trimesh.repair.fix_winding(p)
    closed = [p for p in parts if p.is_watertight and p.is_winding_consistent]
    positive = [p for p in closed if p.volume > 0]
    flipped = 0
    for p in closed:
        if p.volume < 0 and not any(q is not p and bool(q.contains(p.vertices[:1])[0]) for q in positive):
            p.invert()
            flipped += 1
    opened = [p for p in parts if not any(p is c for c in closed)]
    eps = OFFSET_REL * float(np.linalg.norm(mesh.extents))
    if orient:
        flipped += orient_parts(opened, eps)
    out = (parts[0] if len(parts) == 1 else trimesh.util.concatenate(parts)) if parts else mesh
    if opened and sheets:
        out, _ = without_sheets(out, eps)
    return out, flipped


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
    g = coo_matrix((np.ones(len(s)), (s, t)), shape=(nv, nv))
    _, label = connected_components(g, directed=False)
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
                c |= nodes[a:a + c.shape[0], b:b + c.shape[1], d:d + c.shape[2]]
    return c


def coplanar_overlaps(mesh: trimesh.Trimesh, labels: np.ndarray) -> np.ndarray:
    """Faces that may overlap a coplanar face of another part (conservative).

    A ray meets such a pair at one distance and the ray engine reports one
    of them, so a signed count through them can be off by one: rays that hit
    a flagged face do not count. Faces are grouped by their plane; within a
    group, faces of different parts whose bounding boxes overlap are flagged
    (a group too large to pair is flagged whole).
    """
    n = mesh.face_normals
    flip = np.sign(n[np.arange(len(n)), np.argmax(np.abs(n), axis=1)])
    n = n * flip[:, None]
    d = np.einsum("ij,ij->i", n, mesh.triangles[:, 0])
    scale = max(float(mesh.scale), 1e-300)
    key = np.concatenate([np.round(n * 1e6), np.round(d[:, None] / scale * 1e6)], axis=1).astype(np.int64)
    # one 64-bit hash per plane (a collision only puts two planes in one group: more checks, still conservative)
    h = np.zeros(len(key), np.uint64)
    with np.errstate(over="ignore"):
        for k in range(key.shape[1]):
            h = (h ^ key[:, k].astype(np.uint64)) * np.uint64(PLANE_HASH)
    _, grp, cnt = np.unique(h, return_inverse=True, return_counts=True)
    grp = grp.reshape(-1)
    flagged = np.zeros(len(n), bool)
    multi = cnt[grp] > 1
    if not multi.any():
        return flagged
    tol = 1e-9 * scale
    cand = np.flatnonzero(multi)
    cand = cand[np.argsort(grp[cand], kind="stable")]
    starts = np.flatnonzero(np.r_[True, np.diff(grp[cand]) != 0])
    lab = labels[cand]
    mixed = np.minimum.reduceat(lab, starts) != np.maximum.reduceat(lab, starts)  # planes shared by two parts
    ends = np.r_[starts[1:], len(cand)]
    if not mixed.any():
        return flagged
    tb = mesh.triangles
    bmin, bmax = tb.min(axis=1), tb.max(axis=1)
    for a, b in zip(starts[mixed], ends[mixed]):
        fs = cand[a:b]
        if len(fs) > 2000:
            flagged[fs] = True
            continue
        ov = np.all((bmin[fs][:, None] < bmax[fs][None] - tol) & (bmin[fs][None] < bmax[fs][:, None] - tol), axis=2)
        ov &= labels[fs][:, None] != labels[fs][None]
        flagged[fs[ov.any(axis=1)]] = True
    return flagged


def _signed_counts(closed: trimesh.Trimesh, axes: list[np.ndarray], backend: str, unreliable: np.ndarray | None = None):
    """Integer winding number of a closed cycle at every grid point, per axis.

    ``unreliable`` flags faces whose hits make a ray invalid. Returns
    (W (3, *shape) int16, valid (3, *shape) bool).
    """
    ray, _ = intersector(closed, backend)
    shape = tuple(len(a) for a in axes)
    W = np.zeros((3,) + shape, np.int16)
    valid = np.zeros((3,) + shape, bool)
    lo = closed.bounds[0] - 1.0
    for k in range(3):
        i, j = [x for x in range(3) if x != k]
        A, B = np.meshgrid(axes[i], axes[j], indexing="ij")
        origins = np.zeros((A.size, 3))
        origins[:, i], origins[:, j], origins[:, k] = A.ravel(), B.ravel(), lo[k]
        d = np.zeros(3)
        d[k] = 1.0
        span = float(axes[k][-1] - lo[k]) + 2.0
        t, r, s, tri = sorted_hits(closed, ray, origins, d, span, return_faces=True)
        nr = len(origins)
        final = np.bincount(r, weights=s, minlength=nr)
        ok = np.abs(final) < 0.5
        if unreliable is not None and unreliable.any():
            ok[np.unique(r[unreliable[tri]])] = False
        # signed count of crossings before each grid coordinate
        keys = r * span + t
        q = (np.arange(nr)[:, None] * span + (axes[k][None, :] - lo[k])).ravel()
        pos = np.searchsorted(keys, q)
        csum = np.concatenate([[0.0], np.cumsum(s)])
        first = np.concatenate([[0], np.cumsum(np.bincount(r, minlength=nr))[:-1]])
        before = csum[pos] - np.repeat(csum[first], len(axes[k]))
        cnt = before.reshape(len(axes[i]), len(axes[j]), len(axes[k]))
        good = np.repeat(ok, len(axes[k])).reshape(cnt.shape)
        perm = np.argsort([i, j, k])
        W[k] = np.transpose(np.rint(cnt).astype(np.int16), perm)
        valid[k] = np.transpose(good, perm)
    return W, valid


def winding_grid(soup: trimesh.Trimesh, axes: list[np.ndarray], backend: str = "auto"):
    """``w > 1/2`` at every grid point, and ``w`` where it was evaluated (NaN elsewhere).

    Returns (inside bool grid, w float32 grid, stats dict).
    """
    cv, cf, cones = caps(soup.vertices, soup.faces)
    closed = trimesh.Trimesh(cv, np.concatenate([soup.faces, cf]), process=False)
    labels = np.concatenate([trimesh.graph.connected_component_labels(soup.face_adjacency, len(soup.faces)),
                             -1 - np.arange(len(cf))])
    W, valid = _signed_counts(closed, axes, backend, coplanar_overlaps(closed, labels))
    # per point: the count of any valid axis (the median of three when all agree in number)
    nvalid = valid.sum(axis=0)
    Wm = np.where(valid, W, 0).astype(np.int32)
    Wsel = np.where(nvalid > 0, np.rint(Wm.sum(axis=0) / np.maximum(nvalid, 1)), 0).astype(np.int32)
    shape = Wsel.shape
    need = nvalid == 0
    inside = Wsel >= 1
    w = np.full(shape, np.nan, np.float32)
    n_cap = n_interp = 0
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
            clear = np.ones(cells.shape, bool)  # cell far from the cap surface: w_C smooth there
            for a in (0, 1):
                for b in (0, 1):
                    for d in (0, 1):
                        sl = (slice(a, a + cells.shape[0]), slice(b, b + cells.shape[1]), slice(d, d + cells.shape[2]))
                        clear &= nodes[sl] & (dc[sl] > CAP_CLEAR_CELLS * S * h)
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
    stats = {"cones": len(cones), "cap_evaluations": int(n_cap), "cap_interpolated": n_interp,
             "direct_evaluations": int(len(idx)),
             "invalid_ray_share": float(1.0 - valid.mean())}
    return inside, w, stats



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
    d2, _, _ = igl.point_mesh_squared_distance(np.ascontiguousarray(points, np.float64),
                                               np.ascontiguousarray(vertices, np.float64),
                                               np.ascontiguousarray(faces, np.int64))
    return np.sqrt(np.asarray(d2))


def winding_remesh(soup: trimesh.Trimesh, boundary: np.ndarray, resolution: int = 128, max_resolution: int = 256,
                   min_cells_across: float = 4.0, seed: int = 0, backend: str = "auto"):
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
    inside, w, stats = winding_grid(soup, axes, backend)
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
    cross = (ndimage.binary_dilation(inside, st) & ~inside) | \
        (inside & ~ndimage.binary_erosion(inside, st, border_value=0))
    idx = np.argwhere(cross)
    pts = np.stack([axes[k][idx[:, k]] for k in range(3)], axis=1)
    d = point_distance(pts, soup.vertices, soup.faces[boundary])
    cap = CAP_CELLS * h
    mag = np.minimum(d, cap)
    level = d > LEVEL_CELLS * h
    if level.any():
        # (w - 1/2) / |grad w| from central differences where w is known
        li = idx[level]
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
    info["crossing_points"] = int(len(idx))
    info["level_points"] = int(level.sum())
    return out, info


def _touches_border(inside: np.ndarray) -> bool:
    """Any inside grid point on the grid's outer faces."""
    return bool(inside[[0, -1]].any() or inside[:, [0, -1]].any() or inside[:, :, [0, -1]].any())


def monte_carlo_volume(vertices: np.ndarray, faces: np.ndarray, n: int, rng, reference: trimesh.Trimesh | None = None):
    """Volume of ``{w > 1/2}`` by uniform sampling of the bounding box.

    With ``reference`` (a closed mesh meant to be that solid) the estimate is
    its volume plus the sampled difference of the two indicators, which has
    far lower variance. Returns (volume, standard error).
    """
    boxes = ([(vertices.min(axis=0), vertices.max(axis=0))] if len(faces) else []) + \
        ([tuple(reference.bounds)] if reference is not None else [])
    if not boxes:
        return 0.0, 0.0
    lo, hi = np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)
    box = float(np.prod(hi - lo))
    q = rng.uniform(lo, hi, size=(n, 3))
    x = (gwn(vertices, faces, q) > INSIDE).astype(np.float64)
    base = 0.0
    if reference is not None:
        # the reference's inside by its own winding number: trimesh's ray-based
        # contains() misclassifies points near united parts
        inside = gwn(reference.vertices, reference.faces, q) > INSIDE
        x = x - inside.astype(np.float64)
        base = float(reference.volume)
    return base + box * float(x.mean()), box * float(x.std(ddof=1)) / np.sqrt(n)
