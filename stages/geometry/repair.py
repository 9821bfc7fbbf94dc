"""Light, exact repairs of triangle meshes, body by body.

Everything here keeps the input surface where it exists: merge coincident
vertices, drop degenerate and duplicate faces, make each body's winding
consistent, orient it, and close holes that are small or planar with a fan
of new triangles (exact for a planar hole). Bodies inside another body
whose source winding points inward are cavities. Overlapping bodies are
united exactly by manifold3d so shared volume counts once.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field, replace

import manifold3d as m3
import numpy as np

from stages.lazy import lazy

trimesh = lazy("trimesh")

#: A hole is "small" when its loop's extent is below this share of the
#: body's bounding-box diagonal; small holes are filled whatever their shape.
SMALL_HOLE_REL = 0.1
#: A hole is "planar" when its loop deviates from its best-fit plane by less
#: than this share of the loop's extent; planar holes are filled at any size.
PLANAR_HOLE_REL = 0.01
#: Hole-filling passes over the whole mesh.
FILL_PASSES = 3
#: A closed body whose mean thickness 2V/A is below this share of its
#: diagonal has no volume: it is treated as open (a sheet or debris).
FLAT_BODY_REL = 1e-4
#: Two volumes agree "to machine precision" within this relative difference.
EXACT_REL_TOL = 1e-9
#: ``cleaned`` keeps this many recent results (the watertight tiers clean the same input up to four times).
CLEANED_CACHE_SIZE = 2
_cleaned_cache: dict = {}
#: ``assemble`` keeps this many recent repaired assemblies (the repair and remesh tiers repeat one).
ASSEMBLE_CACHE_SIZE = 2
_assemble_cache: dict = {}


@dataclass
class Body:
    """One connected body after repair."""

    mesh: trimesh.Trimesh
    closed: bool


@dataclass
class Assembly:
    """Bodies of a mesh, classified."""

    solids: list = field(default_factory=list)
    cavities: list = field(default_factory=list)
    open: list = field(default_factory=list)
    holes_filled: int = 0
    degenerate_removed: int = 0
    duplicate_removed: int = 0
    debris_dropped: int = 0
    winding_consistent: bool = True


def _content_key(vertices: np.ndarray, faces: np.ndarray) -> tuple:
    v = np.ascontiguousarray(vertices, np.float64)
    f = np.ascontiguousarray(faces, np.int64)
    return (
        v.shape,
        f.shape,
        hashlib.blake2b(v.tobytes(), digest_size=16).digest(),
        hashlib.blake2b(f.tobytes(), digest_size=16).digest(),
    )


def _remember(cache: dict, size: int, key, value) -> None:
    while len(cache) >= size:
        cache.pop(next(iter(cache)))
    cache[key] = value


def _copy(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """A copy with trimesh's cached adjacency and normals. A cached property is read
    first: that drops cache entries the mesh's last edit made stale, which a copy
    would otherwise carry over as valid."""
    _ = mesh.face_normals
    return mesh.copy(include_cache=True)


def _row_keys(rows: np.ndarray, n: int) -> np.ndarray:
    """One int64 per row of indices below ``n``, equal exactly where the rows are
    (a 1-D unique is several times faster than ``np.unique(axis=0)``); rows as
    bytes where ``n ** width`` overflows."""
    rows = np.ascontiguousarray(rows, np.int64)
    if float(max(n, 1)) ** rows.shape[1] < 2.0**62:
        key = np.zeros(len(rows), np.int64)
        for k in range(rows.shape[1]):
            key = key * max(n, 1) + rows[:, k]
        return key
    return rows.view(np.dtype((np.void, rows.dtype.itemsize * rows.shape[1]))).ravel()


def cleaned(vertices: np.ndarray, faces: np.ndarray) -> tuple[trimesh.Trimesh, int, int]:
    """Merge coincident vertices; drop degenerate and duplicate faces.

    Returns the mesh and the numbers of degenerate and duplicate faces removed.
    Results are cached by the input's content (the caller gets a copy, with
    trimesh's cached adjacency and normals, free to modify).
    """
    key = _content_key(vertices, faces)
    hit = _cleaned_cache.get(key)
    if hit is None:
        hit = _cleaned(vertices, faces)
        # every tier asks these first: computed once here, every copy carries them
        _ = hit[0].is_watertight, hit[0].is_winding_consistent, hit[0].face_adjacency
        _remember(_cleaned_cache, CLEANED_CACHE_SIZE, key, hit)
    mesh, ndeg, ndup = hit
    return _copy(mesh), ndeg, ndup


def _cleaned(vertices: np.ndarray, faces: np.ndarray) -> tuple[trimesh.Trimesh, int, int]:
    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64), process=False)
    mesh.merge_vertices()
    f = mesh.faces
    degenerate = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    degenerate |= mesh.area_faces <= 0
    keep = ~degenerate
    srt = np.sort(f, axis=1)
    _, first = np.unique(_row_keys(srt, len(mesh.vertices)), return_index=True)
    uniq = np.zeros(len(f), bool)
    uniq[first] = True
    dup = keep & ~uniq
    mesh.update_faces(keep & uniq)
    mesh.remove_unreferenced_vertices()
    return mesh, int(degenerate.sum()), int(dup.sum())


def boundary_loops(mesh: trimesh.Trimesh) -> list[list[tuple[int, int]]]:
    """Boundary edges of a mesh, chained into loops of directed edges.

    Each directed edge (a, b) is as it appears in its only face; a fan
    filling it with face (b, a, c) keeps the winding consistent.
    """
    edges = mesh.edges  # directed, per face
    key = _row_keys(np.sort(edges, axis=1), len(mesh.vertices))
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    bnd = edges[counts[inv.reshape(-1)] == 1]
    nxt: dict[int, list[int]] = {}
    for a, b in bnd:
        nxt.setdefault(int(a), []).append(int(b))
    loops = []
    while nxt:
        a0 = next(iter(nxt))
        loop, a = [], a0
        while a in nxt:
            b = nxt[a].pop()
            if not nxt[a]:
                del nxt[a]
            loop.append((a, b))
            a = b
            if a == a0:
                break
        loops.extend(_simple_cycles(loop))
    return loops


def _simple_cycles(loop: list[tuple[int, int]]) -> list[list[tuple[int, int]]]:
    """Split a closed edge walk that revisits vertices (holes touching at a
    vertex) into simple cycles; a fan over a figure-8 would pinch its centre."""
    out, stack, pos = [], [], {}
    for a, b in loop:
        stack.append((a, b))
        pos.setdefault(a, len(stack) - 1)
        if b in pos:
            k = pos[b]
            cycle = stack[k:]
            del stack[k:]
            for x, _ in cycle:
                pos.pop(x, None)
            out.append(cycle)
    if stack:  # an open walk (a rim that does not close): keep as is
        out.append(stack)
    return out


def _loop_fillable(pts: np.ndarray, diag: float) -> bool:
    ext = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
    if ext <= SMALL_HOLE_REL * diag:
        return True
    c = pts - pts.mean(axis=0)
    sv = np.linalg.svd(c, compute_uv=False)
    return float(sv[-1] / np.sqrt(len(pts))) <= PLANAR_HOLE_REL * ext


def fill_holes(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, int, int]:
    """Fan-fill every small or planar boundary loop.

    Returns the mesh, the number of loops filled, and the number left open.
    """
    loops = boundary_loops(mesh)
    if not loops:
        return mesh, 0, 0
    diag = float(np.linalg.norm(mesh.extents))
    verts = [mesh.vertices]
    faces = [mesh.faces]
    nv = len(mesh.vertices)
    filled = left = 0
    for loop in loops:
        idx = np.array([a for a, _ in loop])
        pts = mesh.vertices[idx]
        if len(loop) < 3 or not _loop_fillable(pts, diag):
            left += 1
            continue
        if len(loop) == 3:
            a, b, c = idx
            faces.append(np.array([[c, b, a]]))
        else:
            verts.append(pts.mean(axis=0, keepdims=True))
            faces.append(np.array([[b, a, nv] for a, b in loop]))
            nv += 1
        filled += 1
    out = trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=False)
    return out, filled, left


#: ``to_manifold`` keeps this many recent results (``combine`` and ``verify`` convert the same mesh).
MANIFOLD_CACHE_SIZE = 2
_manifold_cache: dict = {}


def to_manifold(mesh: trimesh.Trimesh) -> m3.Manifold | None:
    """A manifold3d solid of a closed mesh, or None when it is not valid (cached
    by content; manifold3d solids are immutable)."""
    key = _content_key(mesh.vertices, mesh.faces)
    if key not in _manifold_cache:
        _remember(_manifold_cache, MANIFOLD_CACHE_SIZE, key, _to_manifold(mesh))
    return _manifold_cache[key]


def _to_manifold(mesh: trimesh.Trimesh) -> m3.Manifold | None:
    # copies: nanobind refuses read-only arrays, and trimesh's may be read-only
    m = m3.Manifold(
        m3.Mesh64(
            vert_properties=np.array(mesh.vertices, np.float64, order="C"),
            tri_verts=np.array(mesh.faces, np.uint64, order="C"),
        )
    )
    if m.status() != m3.Error.NoError or m.is_empty():
        return None
    return m


def from_manifold(m: m3.Manifold) -> trimesh.Trimesh:
    out = m.to_mesh64()
    return trimesh.Trimesh(np.asarray(out.vert_properties)[:, :3], np.asarray(out.tri_verts, np.int64), process=False)


def split_bodies(mesh: trimesh.Trimesh) -> list[trimesh.Trimesh]:
    """Connected components over shared edges (no face lost)."""
    if len(mesh.faces) == 0:
        return []
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, len(mesh.faces))
    if not labels.any():
        # one body (the common case for large scans): what trimesh's submesh of all faces gives
        one = _copy(mesh)
        one.remove_unreferenced_vertices()
        return [one]
    # repair=False: trimesh's split would otherwise quietly fill holes
    return list(mesh.split(only_watertight=False, repair=False))


def _inside(point: np.ndarray, others: list[trimesh.Trimesh]) -> bool:
    return any(bool(o.contains(point[None])[0]) for o in others)


def _thin(mesh: trimesh.Trimesh) -> bool:
    """Closed but without volume (a two-sided sheet or a lone triangle pair)."""
    diag = float(np.linalg.norm(mesh.extents))
    return 2.0 * abs(float(mesh.volume)) / max(float(mesh.area), 1e-300) < FLAT_BODY_REL * max(diag, 1e-300)


def _copy_assembly(asm: Assembly) -> Assembly:
    def bodies(xs):
        return [Body(_copy(x.mesh), x.closed) for x in xs]

    return replace(asm, solids=bodies(asm.solids), cavities=bodies(asm.cavities), open=bodies(asm.open))


def assemble(
    vertices: np.ndarray, faces: np.ndarray, repair: bool, debris_area_share: float = 0.01, fill: bool = True
) -> Assembly:
    """``_assemble``, cached for ``repair`` True: a repaired assembly that dropped
    no debris at share ``s`` is the one at any share up to ``s`` (no open body is
    smaller). The caller gets copies of the bodies, free to modify. ``fill``
    False: no hole is fan-filled (open bodies stay open)."""
    if not repair or not fill:
        return _assemble(vertices, faces, repair, debris_area_share, fill)
    key = _content_key(vertices, faces)
    hit = _assemble_cache.get(key)
    share, cached = hit if hit is not None else (None, None)
    if cached is not None and (share == debris_area_share or (not cached.debris_dropped and debris_area_share < share)):
        return _copy_assembly(cached)
    asm = _assemble(vertices, faces, repair, debris_area_share)
    _remember(_assemble_cache, ASSEMBLE_CACHE_SIZE, key, (debris_area_share, _copy_assembly(asm)))
    return asm


def _assemble(
    vertices: np.ndarray, faces: np.ndarray, repair: bool, debris_area_share: float = 0.01, fill: bool = True
) -> Assembly:
    """Split into bodies and classify them as solids, cavities or open.

    Parameters
    ----------
    repair : bool
      False: only check (tier ``closed``): any body that is open, mis-wound
      or inverted outside another body makes it fail (reported as open).
      True: drop open fragments under ``debris_area_share`` of the total
      area, fix winding per body, fill small or planar holes over the whole
      mesh (a hole's rim can pass through several bodies that touch at a
      vertex), fix winding again and flip inverted bodies.
    """
    mesh, ndeg, ndup = cleaned(vertices, faces)
    asm = Assembly(degenerate_removed=ndeg, duplicate_removed=ndup)
    parts = split_bodies(mesh)
    asm.winding_consistent = all(bool(b.is_winding_consistent) for b in parts)
    if repair:
        # open fragments too small to matter (debris, or an island left in a
        # hole, which a fan over the hole would overlap) go before filling
        total = sum(float(b.area) for b in parts)
        debris = [b for b in parts if not b.is_watertight and b.area < debris_area_share * total]
        asm.debris_dropped = len(debris)
        parts = [b for b in parts if not any(b is d for d in debris)]
        for b in parts:
            if not b.is_winding_consistent:
                trimesh.repair.fix_winding(b)
        if fill and parts and not all(b.is_watertight for b in parts):
            joined = trimesh.util.concatenate(parts)
            joined.merge_vertices()
            # a rim through a pinched vertex can chain into an open path, whose
            # fan leaves a smaller gap: a second and third pass close those
            for _ in range(FILL_PASSES):
                joined, filled, _ = fill_holes(joined)
                joined.merge_vertices()
                asm.holes_filled += filled
                if filled == 0 or joined.is_watertight:
                    break
            if asm.holes_filled:  # else the bodies are the parts as they were (no edge joins two of them)
                parts = split_bodies(joined)
                for b in parts:
                    if not b.is_winding_consistent:
                        trimesh.repair.fix_winding(b)
    bodies = []
    for b in parts:
        b.remove_unreferenced_vertices()
        closed = bool(b.is_watertight and b.is_winding_consistent) and not _thin(b)
        bodies.append(Body(b, closed))
    closed = [x for x in bodies if x.closed]
    asm.open = [x for x in bodies if not x.closed]
    positive = [x.mesh for x in closed if x.mesh.volume > 0]
    for x in closed:
        if x.mesh.volume > 0:
            asm.solids.append(x)
            continue
        # inward-facing: a cavity when inside a solid, else an inverted solid
        others = [p for p in positive if p is not x.mesh]
        if others and _inside(x.mesh.vertices[0], others):
            asm.cavities.append(x)
        elif repair:
            x.mesh.invert()
            asm.solids.append(x)
        else:
            asm.open.append(x)
    return asm


def combine(solids: list[trimesh.Trimesh], cavities: list[trimesh.Trimesh]) -> tuple[trimesh.Trimesh | None, bool, str]:
    """Union the solids, subtract the cavities, exactly.

    Returns (mesh, overlapping, error): ``overlapping`` is True when the
    solids share volume (the union differs from their sum); when nothing
    overlaps and there are no cavities the input is returned unchanged.
    """
    if not solids:
        return None, False, "no closed solid"
    ms = []
    for s in solids:
        m = to_manifold(s)
        if m is None:
            return None, False, "a body is not a valid manifold for manifold3d"
        ms.append(m)
    union = m3.Manifold.batch_boolean(ms, m3.OpType.Add) if len(ms) > 1 else ms[0]
    total = sum(float(s.volume) for s in solids)
    overlapping = abs(union.volume() - total) > EXACT_REL_TOL * max(abs(total), 1e-300)
    if not cavities and not overlapping:
        return trimesh.util.concatenate(solids) if len(solids) > 1 else solids[0], False, ""
    result = union
    if cavities:
        holes = []
        for c in cavities:
            inv = c.copy()
            inv.invert()
            m = to_manifold(inv)
            if m is None:
                return None, overlapping, "a cavity is not a valid manifold for manifold3d"
            holes.append(m)
        result = result - (m3.Manifold.batch_boolean(holes, m3.OpType.Add) if len(holes) > 1 else holes[0])
    return from_manifold(result), overlapping, ""
