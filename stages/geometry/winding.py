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
integer ``W`` alone decides ``w > 1/2``. A grid point's count is taken from
the side of it whose crossings pass no face that overlaps a coplanar face
(the ray engine reports one of the two: ``winding_grid.coplanar_overlaps``),
on lines whose crossings sum to zero or whose imbalance such a face explains;
other points take another axis's count, and points with no valid count get
``w`` directly.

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

from stages.lazy import lazy

trimesh = lazy("trimesh")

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
#: Face normals are one plane's when they agree to 1 / this (coarse: the in-plane test then decides).
PLANE_NORMAL_QUANT = 1e4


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
    key = (
        v.shape,
        f.shape,
        hashlib.blake2b(v.tobytes(), digest_size=16).digest(),
        hashlib.blake2b(f.tobytes(), digest_size=16).digest(),
    )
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
    return np.asarray(
        igl.winding_number(
            np.ascontiguousarray(vertices[used], np.float64),
            np.ascontiguousarray(remap[faces], np.int64),
            np.ascontiguousarray(points, np.float64),
        )
    )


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


def oriented_source(
    vertices: np.ndarray, faces: np.ndarray, sheets: bool = True, orient: bool = True
) -> tuple[trimesh.Trimesh, int]:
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


def monte_carlo_volume(
    vertices: np.ndarray,
    faces: np.ndarray,
    n: int,
    rng,
    reference: trimesh.Trimesh | None = None,
    inside=None,
    first: int | None = None,
    enough=None,
    used: dict | None = None,
):
    """Volume of ``{w > 1/2}`` by uniform sampling of the bounding box.

    With ``reference`` (a closed mesh meant to be that solid) the estimate is
    its volume plus the sampled difference of the two indicators, which has
    far lower variance. The points cover the union of the two boxes, and the
    solid ends at its own bounding box (``w`` can exceed 1/2 past it, before
    the mouth of open parts; the remesh grid clips at its box too): a point past
    it is outside, so the estimate is the same volume the plain estimate
    samples, wherever the reference reaches. ``inside(vertices, faces, points)`` makes the
    decision ``w > 1/2`` (default ``gwn(...) > INSIDE``; the stages pass
    ``stages.geometry.inside.points_inside``, the same decision by ray
    counts). Returns (volume, standard error).

    Sequential: with ``first`` and ``enough(volume, stderr) -> bool``, the
    estimate of the first ``first`` of the ``n`` points (drawn all at once, so
    the stream is the one a plain call draws) is returned when ``enough``
    accepts it; otherwise the other points are evaluated too and the result
    is the plain call's, to the bit (the decisions are made per point;
    ``inside`` gets ``extent``, the box of all ``n`` points, so its lines do
    not depend on the batch). The standard error is always that of the
    points used (after an early stop, at least one point's share of the box,
    ``box / first``); ``used["points"]`` receives their number.
    """
    if inside is None:

        def inside(v, f, p, extent=None):
            return gwn(v, f, p) > INSIDE

    own = (vertices.min(axis=0), vertices.max(axis=0)) if len(faces) else None
    boxes = ([own] if own is not None else []) + ([tuple(reference.bounds)] if reference is not None else [])
    if not boxes:
        if used is not None:
            used["points"] = 0
        return 0.0, 0.0
    lo, hi = np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)
    box = float(np.prod(hi - lo))
    q = rng.uniform(lo, hi, size=(n, 3))
    base = float(reference.volume) if reference is not None else 0.0
    staged = first is not None and enough is not None and 0 < first < n
    if not staged:
        x = _indicator_difference(vertices, faces, q, own, reference, inside, None)
    else:
        extent = (q.min(axis=0), q.max(axis=0))
        x1 = _indicator_difference(vertices, faces, q[:first], own, reference, inside, extent)
        # at least one point's share of the box: no disagreement among the first points (a standard error
        # of 0) says nothing of a region too small for them to hit
        est = base + box * float(x1.mean()), max(box * float(x1.std(ddof=1)) / np.sqrt(first), box / first)
        if enough(*est):
            if used is not None:
                used["points"] = first
            return est
        x = np.concatenate([x1, _indicator_difference(vertices, faces, q[first:], own, reference, inside, extent)])
    if used is not None:
        used["points"] = n
    return base + box * float(x.mean()), box * float(x.std(ddof=1)) / np.sqrt(n)


def _indicator_difference(vertices, faces, q, own, reference, inside, extent) -> np.ndarray:
    """Per point of ``q``: the definition's indicator (``w > 1/2`` within its own box ``own``), less the
    reference's when given (``monte_carlo_volume``)."""
    kw = {} if extent is None else {"extent": extent}
    x = inside(vertices, faces, q, **kw)
    if own is not None:
        # kitchenStoveElectric: 0.16% of the union box had w > 1/2 beneath the source's box, where its
        # remesh reached a third of a cell; counted, the check's volume was 0.2% above the plain one's
        x = x & ((q >= own[0]) & (q <= own[1])).all(axis=1)
    x = x.astype(np.float64)
    if reference is not None:
        # the reference's inside by its own winding number: trimesh's ray-based
        # contains() misclassifies points near united parts
        x = x - inside(reference.vertices, reference.faces, q, **kw).astype(np.float64)
    return x
