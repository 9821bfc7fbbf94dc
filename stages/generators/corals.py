"""Procedural corals: watertight by construction, coloured, deterministic per seed.

A study of Infinigen's coral families, reimplemented with numpy/scipy and
marching cubes (Infinigen needs Blender, which is not installable here):

* ``brain`` / ``honeycomb`` — Gray-Scott reaction-diffusion on an icosphere's
  vertex graph (feed 0.055 / 0.070; kill 0.062 / 0.065, where the pattern
  forms on this graph), the pattern displacing the surface
  along its normals. A displaced closed sphere stays closed.
* ``cauliflower`` — phase-field-style growth on a voxel grid: a smoothed
  occupancy field grows outward where seeded noise favours it, budding into
  lobes; marching cubes.
* ``tube`` — the upward faces of a jittered dual icosphere (here: upward
  directions of a jittered icosphere's faces) extruded into open pipes with
  a wall thickness.
* ``tree`` — recursive random-walk branches with tapering radius (bush and
  twig variants), swept capsules.
* ``elkhorn`` — a shortest-path tree over a noisy disc, its branches lifted
  and tilted, flattened pipes.
* ``fan`` — a rippled vertical fan with a branching vein network, pipe-model
  thickening (radius from the number of tips a vein feeds). Off by default,
  as in Infinigen ("on request").
* ``star`` — a dome carved with polyp cups.
* ``table`` / ``leather`` — plate-like growth forms: a stalked table and a
  wavy cup. A simpler stand-in for Infinigen's differential-growth family.

Every family except brain/honeycomb is a signed field on a grid (union of
swept primitives), closed at the grid border, meshed by marching cubes;
the largest body is kept (marching cubes can leave specks). Then a random
overall scale and per-axis stretch. Ground truth is exact for the mesh
produced: volume and area are measured on it downstream.
"""

from __future__ import annotations

import math

import numpy as np

from stages.generators import coral_colors
from stages.lazy import lazy

trimesh = lazy("trimesh")
ndimage = lazy("scipy.ndimage")
sparse = lazy("scipy.sparse")

#: 2: colours after Infinigen's coral shader (coral_colors); the geometry of every (family, seed) is as in 1.
GENERATOR_VERSION = 2
#: Infinigen's family mixing weights (diff-growth -> table/leather here; fan on request).
DEFAULT_WEIGHTS = {
    "brain": 0.1,
    "honeycomb": 0.1,
    "cauliflower": 0.2,
    "tube": 0.15,
    "tree": 0.2,
    "elkhorn": 0.15,
    "star": 0.2,
    "table": 0.075,
    "leather": 0.075,
    "fan": 0.0,
}
FAMILIES = tuple(DEFAULT_WEIGHTS)
#: The appearance's random stream, apart from the geometry's (``default_rng([seed, this])``).
APPEARANCE_STREAM = 0xC01025
#: Grid cells along the longest side for field families.
GRID = 88


def draw_params(seed: int, index: int, weights: dict | None = None) -> dict:
    """Family, its seed, scale and stretch of coral ``index`` under domain ``seed``."""
    rng = np.random.default_rng([int(seed), int(index), 0xC0A1])
    w = dict(DEFAULT_WEIGHTS if weights is None else weights)
    names = [k for k in FAMILIES if w.get(k, 0) > 0]
    p = np.array([w[k] for k in names], float)
    family = names[int(rng.choice(len(names), p=p / p.sum()))]
    return {
        "family": family,
        "seed": int(rng.integers(1 << 31)),
        "scale": float(rng.uniform(0.5, 2.0)),
        "stretch": [float(x) for x in rng.uniform(0.8, 1.25, size=3)],
    }


def row_columns(mesh: trimesh.Trimesh) -> dict:
    """The ingest row's record of the coral's drawn colours (:func:`coral_colors.columns`)."""
    return coral_colors.columns(mesh.metadata["appearance"])


def analytic(params: dict) -> tuple[float, float]:
    """No closed form: measured on the mesh downstream."""
    return math.nan, math.nan


# ------------------------------------------------------------------ fields
class Field:
    """A union of solids as a field on a grid: positive inside, in world units."""

    def __init__(self, lo, hi, n: int = GRID):
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        self.h = float((hi - lo).max() / n)
        self.lo = lo - 3 * self.h
        self.shape = tuple(int(x) for x in np.ceil((hi + 3 * self.h - self.lo) / self.h).astype(int) + 1)
        self.f = np.full(self.shape, -1.0, np.float32)

    def _box(self, lo, hi):
        a = np.clip(np.floor((np.asarray(lo) - self.lo) / self.h).astype(int), 0, np.array(self.shape) - 1)
        b = np.clip(np.ceil((np.asarray(hi) - self.lo) / self.h).astype(int) + 1, 0, np.array(self.shape))
        sl = tuple(slice(int(x), int(y)) for x, y in zip(a, b, strict=False))
        axes = [self.lo[k] + np.arange(a[k], b[k]) * self.h for k in range(3)]
        return sl, np.meshgrid(*axes, indexing="ij")

    def capsule(self, a, b, ra: float, rb: float | None = None, squash=(1.0, 1.0, 1.0)) -> None:
        """Tapered capsule from a (radius ra) to b (radius rb); ``squash`` scales distances per axis."""
        rb = ra if rb is None else rb
        a, b = np.asarray(a, float), np.asarray(b, float)
        r = max(ra, rb) / min(squash)
        sl, (X, Y, Z) = self._box(np.minimum(a, b) - r - self.h, np.maximum(a, b) + r + self.h)
        if X.size == 0:
            return
        P = np.stack([X, Y, Z], -1)
        ab = b - a
        t = np.clip(((P - a) @ ab) / max(ab @ ab, 1e-12), 0, 1)
        d = (P - (a + t[..., None] * ab)) / np.asarray(squash)
        val = (ra + (rb - ra) * t) - np.linalg.norm(d, axis=-1)
        self.f[sl] = np.maximum(self.f[sl], val)

    def sphere(self, c, r: float, sign: float = 1.0) -> None:
        """Add (sign 1) or carve (sign -1) a sphere."""
        c = np.asarray(c, float)
        sl, (X, Y, Z) = self._box(c - r - self.h, c + r + self.h)
        if X.size == 0:
            return
        val = r - np.sqrt((X - c[0]) ** 2 + (Y - c[1]) ** 2 + (Z - c[2]) ** 2)
        self.f[sl] = np.maximum(self.f[sl], val) if sign > 0 else np.minimum(self.f[sl], -val)

    def points(self):
        return np.meshgrid(*[self.lo[k] + np.arange(self.shape[k]) * self.h for k in range(3)], indexing="ij")

    def mesh(self) -> trimesh.Trimesh:
        from skimage.measure import marching_cubes

        f = self.f.copy()
        f[0], f[-1], f[:, 0], f[:, -1], f[:, :, 0], f[:, :, -1] = -1, -1, -1, -1, -1, -1  # closed at the border
        v, faces, _, _ = marching_cubes(f, level=0.0, spacing=(self.h,) * 3, gradient_direction="descent")
        m = trimesh.Trimesh(v + self.lo, faces, process=True)
        return largest_body(m)


def largest_body(m: trimesh.Trimesh) -> trimesh.Trimesh:
    parts = m.split(only_watertight=False, repair=False)
    if len(parts) > 1:
        m = max(parts, key=lambda p: abs(p.volume))
    faces = np.asarray(m.faces)
    if m.volume < 0:
        faces = faces[:, ::-1]
    # a fresh mesh: trimesh's invert() on a split part can keep stale cached normals
    return trimesh.Trimesh(np.array(m.vertices), np.ascontiguousarray(faces), process=False)


# ------------------------------------------------------------------ families
def _laplacian(mesh: trimesh.Trimesh) -> sparse.csr_matrix:
    e = mesh.edges_unique
    n = len(mesh.vertices)
    A = sparse.coo_matrix(
        (np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n)
    ).tocsr()
    deg = np.asarray(A.sum(axis=1)).ravel()
    return (A - sparse.diags(deg)).tocsr() / deg.mean()


def reaction_diffusion(rng, feed: float, kill: float, steps: int = 2500) -> trimesh.Trimesh:
    """Gray-Scott on an icosphere's vertex graph, displaced along normals."""
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    L = _laplacian(mesh)
    n = len(mesh.vertices)
    u, v = np.ones(n), np.zeros(n)
    seeds = rng.choice(n, size=40, replace=False)
    for s in seeds:
        near = np.linalg.norm(mesh.vertices - mesh.vertices[s], axis=1) < 0.08
        v[near], u[near] = 0.5, 0.25
    du, dv, dt = 0.16 * 6, 0.08 * 6, 1.0
    for _ in range(steps):
        uvv = u * v * v
        u += dt * (du * (L @ u) - uvv + feed * (1 - u))
        v += dt * (dv * (L @ v) + uvv - (feed + kill) * v)
        np.clip(u, 0, 1, out=u)
        np.clip(v, 0, 1, out=v)
    pattern = (v - v.mean()) / (v.std() + 1e-9)
    # a dome: flatten the underside a little, displace along normals
    verts = mesh.vertices * (1.0 + 0.1 * np.tanh(pattern))[:, None]
    verts[:, 2] = np.where(verts[:, 2] < -0.3, -0.3 + (verts[:, 2] + 0.3) * 0.35, verts[:, 2])
    out = trimesh.Trimesh(verts, mesh.faces, process=False)
    out.fix_normals()
    return out


def cauliflower(rng) -> trimesh.Trimesh:
    f = Field((-1.2, -1.2, -0.4), (1.2, 1.2, 1.6))
    X, Y, Z = f.points()
    occ = (X**2 + Y**2 + (Z - 0.1) ** 2) < 0.35**2
    noise = ndimage.gaussian_filter(rng.normal(size=f.shape).astype(np.float32), 3.0)
    ball = ndimage.generate_binary_structure(3, 1)
    for _step in range(14):
        front = ndimage.binary_dilation(occ, ball) & ~occ
        up = np.clip(Z, -0.2, None) + 0.3
        grow = front & (noise + 0.02 * up * rng.uniform(0.5, 1.5) > np.quantile(noise[front], 0.35))
        occ |= grow
        occ = ndimage.binary_closing(occ, ball)
    occ &= Z > -0.3
    f.f = ndimage.gaussian_filter(occ.astype(np.float32), 1.2) - 0.5
    return f.mesh()


def tube(rng) -> trimesh.Trimesh:
    ico = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    ico.vertices += rng.normal(scale=0.05, size=ico.vertices.shape)
    dirs = ico.face_normals[ico.face_normals[:, 2] > 0.25]
    dirs = dirs[rng.uniform(size=len(dirs)) < 0.55]
    f = Field((-2.2, -2.2, -0.5), (2.2, 2.2, 2.6))
    f.sphere((0, 0, 0), 0.45)
    tops = []
    for d in dirs:
        length = rng.uniform(1.0, 2.0)
        r = rng.uniform(0.12, 0.22)
        a, b = d * 0.3, d * (0.3 + length)
        f.capsule(a, b, r)
        tops.append((b, r))
    for b, r in tops:  # open pipes: hollow out the top of each
        f.sphere(b, r * 0.65, sign=-1)
    return f.mesh()


def _branch(f: Field, rng, p, d, r, depth, twig: bool) -> None:
    if depth == 0 or r < 0.03:
        return
    steps = int(rng.integers(3, 6))
    for _ in range(steps):
        d = d + rng.normal(scale=0.25 if twig else 0.35, size=3)
        d[2] = abs(d[2]) + 0.3
        d /= np.linalg.norm(d)
        q = p + d * rng.uniform(0.15, 0.3)
        f.capsule(p, q, r, r * 0.92)
        p, r = q, r * 0.92
    for _ in range(2 if twig else int(rng.integers(2, 4))):
        _branch(f, rng, p, d + rng.normal(scale=0.6, size=3), r * 0.8, depth - 1, twig)


def tree(rng) -> trimesh.Trimesh:
    twig = bool(rng.uniform() < 0.5)
    f = Field((-2.0, -2.0, -0.3), (2.0, 2.0, 3.2), n=96)
    for _ in range(int(rng.integers(2, 4))):
        d = np.array([rng.normal(scale=0.3), rng.normal(scale=0.3), 1.0])
        _branch(f, rng, np.array([rng.normal(scale=0.1), rng.normal(scale=0.1), 0.0]), d, 0.14, 3, twig)
    f.sphere((0, 0, 0), 0.22)
    return f.mesh()


def elkhorn(rng) -> trimesh.Trimesh:
    from scipy.sparse.csgraph import shortest_path
    from scipy.spatial import cKDTree

    n = 160
    ang, rad = rng.uniform(0, 2 * np.pi, n), np.sqrt(rng.uniform(0, 1, n)) * 1.6
    pts = np.c_[rad * np.cos(ang), rad * np.sin(ang)]
    pts[0] = 0
    tree_ = cKDTree(pts)
    dist, nb = tree_.query(pts, k=6)
    rows = np.repeat(np.arange(n), 5)
    w = dist[:, 1:].ravel() * rng.uniform(0.8, 1.3, size=rows.size)
    G = sparse.coo_matrix((w, (rows, nb[:, 1:].ravel())), shape=(n, n)).tocsr()
    G = G.maximum(G.T)
    d0, pred = shortest_path(G, indices=0, return_predecessors=True)
    tilt = rng.normal(scale=0.15, size=2)
    z = 0.15 + 0.35 * np.nan_to_num(d0, posinf=0) + pts @ tilt
    P = np.c_[pts, z]
    f = Field(P.min(0) - 0.3, P.max(0) + 0.3)
    for i in range(1, n):
        j = pred[i]
        if j >= 0:
            f.capsule(P[j], P[i], 0.09, 0.07, squash=(1.0, 1.0, 0.55))
    f.capsule((0, 0, -0.2), P[0], 0.18)
    return f.mesh()


def fan(rng) -> trimesh.Trimesh:
    # veins: a planar tree in x-z from the base, radius by the pipe model (tips fed)
    nodes, parent = [np.array([0.0, 0.0, 0.0])], [-1]
    frontier = [(0, np.pi / 2, 0)]
    while frontier:
        i, a, depth = frontier.pop()
        if depth > 5:
            continue
        for da in (-0.35, 0.35) if rng.uniform() < 0.7 else (0.0,):
            b = a + da + rng.normal(scale=0.1)
            q = nodes[i] + 0.32 * np.array([math.cos(b), 0.0, math.sin(b)])
            nodes.append(q)
            parent.append(i)
            frontier.append((len(nodes) - 1, b, depth + 1))
    nodes = np.array(nodes)
    tips = np.zeros(len(nodes))
    for i in range(len(nodes) - 1, 0, -1):
        tips[i] += 1 if tips[i] == 0 else 0
        tips[parent[i]] += tips[i]
    f = Field(nodes.min(0) - 0.4, nodes.max(0) + 0.4)
    X, Y, Z = f.points()
    # rippled membrane inside the fan's outline
    ripple = 0.08 * np.sin(4 * X + rng.uniform(0, 6)) * np.sin(3 * Z)
    rr = np.sqrt(X**2 + Z**2)
    ang = np.arctan2(Z, X)
    outline = (rr < nodes[:, [0, 2]].__abs__().max() * 0.95) & (ang > 0.35) & (ang < np.pi - 0.35) & (Z > 0.05)
    f.f = np.where(outline, 0.025 - np.abs(Y - ripple), -1.0).astype(np.float32)
    for i in range(1, len(nodes)):
        r = 0.02 + 0.012 * np.sqrt(tips[i])
        a, b = nodes[parent[i]], nodes[i]
        ya, yb = 0.08 * np.sin(4 * a[0]) * np.sin(3 * a[2]), 0.08 * np.sin(4 * b[0]) * np.sin(3 * b[2])
        f.capsule(a + np.array([0.0, ya, 0.0]), b + np.array([0.0, yb, 0.0]), r)
    f.capsule((0, 0, -0.15), (0, 0, 0.1), 0.08)
    return f.mesh()


def star(rng) -> trimesh.Trimesh:
    f = Field((-1.2, -1.2, -0.4), (1.2, 1.2, 1.2))
    X, Y, Z = f.points()
    f.f = (1.0 - np.sqrt(X**2 + Y**2 + (Z * 1.3) ** 2)).astype(np.float32)
    f.f = np.minimum(f.f, Z + 0.2)
    k = int(rng.integers(60, 110))
    i = np.arange(k) + 0.5
    phi = np.arccos(1 - i / k * 0.9)
    th = np.pi * (1 + 5**0.5) * i
    cups = np.c_[np.sin(phi) * np.cos(th), np.sin(phi) * np.sin(th), np.cos(phi) / 1.3]
    r = rng.uniform(0.07, 0.11)
    for c in cups:
        f.sphere(c * 1.02, r * 1.25)  # rim
    for c in cups:
        f.sphere(c * 1.06, r, sign=-1)  # cup
    return f.mesh()


def table(rng) -> trimesh.Trimesh:
    f = Field((-1.6, -1.6, -0.2), (1.6, 1.6, 1.4))
    X, Y, Z = f.points()
    rr = np.sqrt(X**2 + Y**2)
    top = 0.9 + 0.05 * np.sin(5 * np.arctan2(Y, X) + rng.uniform(0, 6)) + 0.08 * rr
    edge = 1.3 + 0.15 * np.sin(7 * np.arctan2(Y, X) + rng.uniform(0, 6))
    f.f = np.minimum(0.07 - np.abs(Z - top), edge - rr).astype(np.float32)
    f.capsule((0, 0, 0.0), (0, 0, 0.95), 0.16, 0.12)
    return f.mesh()


def leather(rng) -> trimesh.Trimesh:
    f = Field((-1.5, -1.5, -0.2), (1.5, 1.5, 1.6))
    X, Y, Z = f.points()
    rr = np.sqrt(X**2 + Y**2)
    th = np.arctan2(Y, X)
    wave = 0.12 * np.sin(6 * th + rng.uniform(0, 6)) * rr
    surf = 0.25 + 0.55 * rr**1.5 + wave
    f.f = np.minimum(0.06 - np.abs(Z - surf), 1.25 - rr).astype(np.float32)
    f.capsule((0, 0, 0.0), (0, 0, 0.3), 0.2)
    return f.mesh()


BUILDERS = {
    "brain": lambda rng: reaction_diffusion(rng, 0.055, 0.062),
    "honeycomb": lambda rng: reaction_diffusion(rng, 0.070, 0.065),
    "cauliflower": cauliflower,
    "tube": tube,
    "tree": tree,
    "elkhorn": elkhorn,
    "fan": fan,
    "star": star,
    "table": table,
    "leather": leather,
}


def build(params: dict) -> trimesh.Trimesh:
    """The coral of ``params``: watertight, outward, vertex-coloured.

    Its appearance (drawn from its own stream of the seed, so the geometry's draws are untouched) is in
    ``mesh.metadata["appearance"]``; see :mod:`stages.generators.coral_colors`.
    """
    rng = np.random.default_rng(params["seed"])
    mesh = BUILDERS[params["family"]](rng)
    mesh.apply_transform(np.diag([*(params["scale"] * np.asarray(params["stretch"])), 1.0]))
    app = coral_colors.draw(np.random.default_rng([int(params["seed"]), APPEARANCE_STREAM]))
    mesh.visual.vertex_colors = coral_colors.vertex_colors(mesh.vertices, app)
    mesh.metadata["appearance"] = app
    return mesh
