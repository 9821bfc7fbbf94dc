"""points_inside: libigl's decision w > 1/2, made by ray counts where the caps allow (the definition check)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

pytest.importorskip("igl", reason="libigl (pip install libigl) computes the generalized winding number")

from stages.geometry import inside, winding
from stages.geometry.raycast import has_embree

pytestmark = pytest.mark.skipif(not has_embree(), reason="the ray route needs Embree (pip install embreex)")


def _touching_boxes_with_cavity() -> trimesh.Trimesh:
    """Two closed boxes sharing a face (coincident, opposite normals), a sphere inside one of them turned
    inward (a cavity), all finely tessellated: past RAY_MIN_FACES."""
    a = trimesh.creation.box([1.0, 1.0, 1.0]).subdivide().subdivide().subdivide()
    b = a.copy()
    b.apply_translation([1.0, 0.0, 0.0])
    cav = trimesh.creation.icosphere(subdivisions=4, radius=0.3)
    cav.invert()
    m = trimesh.util.concatenate([a, b, cav])
    assert len(m.faces) >= inside.RAY_MIN_FACES
    return m


def _open_sphere() -> trimesh.Trimesh:
    """A sphere with a cap cut off and small holes: the caps' route."""
    s = trimesh.creation.icosphere(subdivisions=5)
    c = s.triangles_center
    keep = c[:, 2] < 0.7
    keep &= ~((np.abs(c[:, 0]) < 0.12) & (c[:, 1] > 0.8))
    s.update_faces(keep)
    s.remove_unreferenced_vertices()
    assert len(s.faces) >= inside.RAY_MIN_FACES
    return s


def _points(m: trimesh.Trimesh, n: int, seed: int) -> np.ndarray:
    """Uniform points over the box, and points just off the surface (1e-7 of the scale and 1e-3)."""
    rng = np.random.default_rng(seed)
    lo, hi = m.bounds
    q = rng.uniform(lo - 0.05 * m.scale, hi + 0.05 * m.scale, size=(n, 3))
    p, fid = trimesh.sample.sample_surface(m, n // 4, seed=seed)
    off = m.face_normals[fid] * m.scale
    near = np.concatenate([p + 1e-7 * off, p - 1e-7 * off, p + 1e-3 * off, p - 1e-3 * off])
    return np.concatenate([q, near])


def _libigls_decision(m: trimesh.Trimesh, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(``gwn > 1/2``, where that decision is sound): where the exact winding number falls on the same side
    and clear of 1/2 (libigl's fast hierarchy is single precision: 1e-7 of the scale off a face it can be
    0.5 off; uniform points are all sound in practice)."""
    w = winding.gwn(m.vertices, m.faces, q)
    ex = winding.gwn_exact(m.vertices, m.faces, q)
    sound = ((w > winding.INSIDE) == (ex > winding.INSIDE)) & (np.abs(ex - winding.INSIDE) > winding.FWN_ERROR)
    return w > winding.INSIDE, sound


@pytest.mark.parametrize("make", [_touching_boxes_with_cavity, _open_sphere])
def test_points_inside_is_libigls_decision(make, monkeypatch):
    """The same inside as gwn > 1/2 at every point, with most points decided by the counts."""
    m = make()
    q = _points(m, 4000, 0)
    ref, defined = _libigls_decision(m, q)
    assert defined[:4000].mean() > 0.99
    seen = []

    def counted(v, f, p):
        seen.append(len(p))
        return winding.gwn(v, f, p)

    monkeypatch.setattr(inside, "gwn", counted)
    got = inside.points_inside(m.vertices, m.faces, q)
    assert np.array_equal(got[defined], ref[defined])
    # the fast winding number only where the counts cannot decide: the points 1e-7 of the scale off the
    # surface (a quarter of them, inside the guard) and few others
    assert sum(seen) < 0.25 * len(q) + 0.02 * len(q)


def test_small_meshes_take_gwn(monkeypatch):
    """Under RAY_MIN_FACES faces every point takes libigl's gwn (as fast there)."""
    m = trimesh.creation.box([1.0, 1.0, 1.0])
    q = _points(m, 2000, 1)
    seen = []
    monkeypatch.setattr(inside, "gwn", lambda v, f, p: seen.append(len(p)) or winding.gwn(v, f, p))
    got = inside.points_inside(m.vertices, m.faces, q)
    assert sum(seen) == len(q)
    assert np.array_equal(got, winding.gwn(m.vertices, m.faces, q) > winding.INSIDE)


def test_definition_check_volume_unchanged():
    """monte_carlo_volume with points_inside gives the estimate of the plain gwn decision, to the bit."""
    m = _open_sphere()
    ref = trimesh.creation.icosphere(subdivisions=5)
    a = winding.monte_carlo_volume(m.vertices, m.faces, 30_000, np.random.default_rng(5), reference=ref)
    b = winding.monte_carlo_volume(
        m.vertices, m.faces, 30_000, np.random.default_rng(5), reference=ref, inside=inside.points_inside
    )
    assert a == b


@pytest.mark.parametrize(
    "asset", ["objaverse_like/kenney-furniture/kitchenStove.glb", "objaverse_like/quaternius-medieval/Chest.glb"]
)
def test_points_inside_on_real_layered_assets(asset, shared_meshes, monkeypatch):
    """Real sources with coincident layered faces (a ray meets two faces once: counted from the clean side)
    and points next to their surfaces: the same decision as libigl's at every point (the ray route forced
    on these small sources)."""
    src = trimesh.load(shared_meshes / asset, force="mesh", process=False)
    osrc, _ = winding.oriented_source(src.vertices, src.faces)
    monkeypatch.setattr(inside, "RAY_MIN_FACES", 0)
    q = _points(osrc, 20_000, 2)
    ref, defined = _libigls_decision(osrc, q)
    assert defined[:20_000].mean() > 0.99
    got = inside.points_inside(osrc.vertices, osrc.faces, q)
    assert np.array_equal(got[defined], ref[defined])


@pytest.mark.parametrize(
    "make, bound, value",
    [(_touching_boxes_with_cavity, "RAY_MAX_FACES", 6000), (_open_sphere, "MAX_EXACT_FACES", 10)],
)
def test_work_bounds_send_every_point_to_gwn(make, bound, value, monkeypatch):
    """Past RAY_MAX_FACES faces, or with caps of more than MAX_EXACT_FACES faces, no ray is cast: every
    point takes libigl's gwn (the counts would cost more than they save)."""
    m = make()
    q = _points(m, 1000, 3)
    monkeypatch.setattr(inside, bound, value)
    seen = []
    monkeypatch.setattr(inside, "gwn", lambda v, f, p: seen.append(len(p)) or winding.gwn(v, f, p))
    monkeypatch.setattr(inside, "intersector", lambda *a: pytest.fail("a ray was cast"))
    inside.points_inside(m.vertices, m.faces, q)
    assert seen == [len(q)]


def test_a_points_decision_does_not_depend_on_its_batch():
    """With ``extent`` (the whole sample's box) the count lines are the same whichever batch a point comes
    in, so a sample decided in two batches is decided as in one (the sequential definition check)."""
    m = _open_sphere()
    q = _points(m, 6000, 4)
    extent = (q.min(axis=0), q.max(axis=0))
    whole = inside.points_inside(m.vertices, m.faces, q)
    parts = np.concatenate(
        [
            inside.points_inside(m.vertices, m.faces, q[:1000], extent=extent),
            inside.points_inside(m.vertices, m.faces, q[1000:], extent=extent),
        ]
    )
    assert np.array_equal(whole, parts)


def test_sequential_estimate_uses_the_first_points_or_all_to_the_bit():
    """``monte_carlo_volume`` with ``first`` and ``enough``: the first points alone when ``enough`` accepts
    their estimate (a work count: ``first`` points per mesh, the standard error theirs), else every point and
    the plain call's estimate, to the bit."""
    m = _open_sphere()
    ref = trimesh.creation.icosphere(subdivisions=5)
    seen = []

    def counted(v, f, p, extent=None):
        seen.append(len(p))
        return inside.points_inside(v, f, p, extent=extent)

    plain = winding.monte_carlo_volume(
        m.vertices, m.faces, 30_000, np.random.default_rng(5), reference=ref, inside=inside.points_inside
    )
    used: dict = {}

    def staged(accept: bool):
        seen.clear()
        return winding.monte_carlo_volume(
            m.vertices, m.faces, 30_000, np.random.default_rng(5), ref, counted, 6000, lambda v, se: accept, used
        )

    early = staged(True)
    assert seen == [6000, 6000] and used["points"] == 6000
    assert early != plain and early[1] > plain[1]  # fewer points: a larger standard error, stated as such
    late = staged(False)
    assert seen == [6000, 6000, 24_000, 24_000] and used["points"] == 30_000
    assert late == plain


def test_definition_check_stops_early_only_within_the_error_bar(tmp_path, monkeypatch):
    """The watertight stage's check on a repaired sphere (holes fan-filled): the first
    DEFINITION_FIRST_POINTS points place it within the error bar, so no more are drawn (a work count); an
    output whose difference the first points cannot place within the bar is checked on all the points."""
    from cases import cases
    from geom_helpers import run_chain

    from stages import watertight

    mesh = cases()["sphere_holes_1pct"]["mesh"]
    seen = []
    real = inside.points_inside

    def counted(v, f, p, backend="auto", extent=None):
        seen.append(len(p))
        return real(v, f, p, backend, extent)

    monkeypatch.setattr(inside, "points_inside", counted)
    cols = run_chain(mesh, tmp_path / "a", upto="watertight")["watertight"]
    assert cols["tier"] == "repair"
    assert seen == [watertight.DEFINITION_FIRST_POINTS] * 2
    # an output 1% larger than the source's solid: within a 5% bar on the first points, never within 0.1%
    src = trimesh.creation.icosphere(subdivisions=4)
    out = src.copy()
    out.apply_scale(1.01 ** (1 / 3))
    for bar, points in ((0.05, watertight.DEFINITION_FIRST_POINTS), (0.001, 50_000)):
        used: dict = {}
        watertight.definition_check(src.vertices, src.faces, out, {}, {}, 50_000, bar, used)
        assert used["points"] == points
    # no disagreement at all among the first points (the output is the source's solid): their standard error
    # is 0, which says nothing of a region too small for them to hit; the early stop states one point's share
    # of the box instead (and decides with it)
    used = {}
    _, dse = watertight.definition_check(src.vertices, src.faces, src.copy(), {}, {}, 50_000, 0.05, used)
    box = float(np.prod(src.bounds[1] - src.bounds[0]))
    assert used["points"] == watertight.DEFINITION_FIRST_POINTS
    assert dse == pytest.approx(box / watertight.DEFINITION_FIRST_POINTS, rel=1e-12)
