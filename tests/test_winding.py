"""Winding-number solids: caps, grid sign, analytic areas, sheets, orientation,
area guard, and the game-asset acceptance check (issue 11)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

pytest.importorskip("igl", reason="libigl (pip install libigl) computes the generalized winding number")

from cases import cases
from geom_helpers import run_chain

from stages import metrics, watertight
from stages.base import AssetInput, Rejected
from stages.geometry import winding, winding_grid
from stages.ingest import MESH_ARTIFACT, npz_writer

#: Stated accuracies (issue 11).
AREA_REL_TOL = 0.01  # winding remesh area vs analytic, synthetic cases
VOLUME_REL_TOL = 0.005  # the existing case tolerance
GAME_OK_SHARE = 0.9  # game assets that reach metrics ok
GAME_VOLUME_REL_TOL = 0.01  # ok volume vs an independent Monte-Carlo winding-number estimate
#: Monte-Carlo points per game asset, and the most the estimate's standard
#: error may be (share of the volume) for the 1% comparison to mean something:
#: with the watertight mesh as control variate the error is that of the
#: (small) disagreement region, far below plain sampling's.
GAME_MC_POINTS = 200_000
GAME_MC_MAX_POINTS = 3_200_000
GAME_MC_MAX_STDERR = 0.0033  # 1% is then three standard errors
#: The game assets still rejected, with the reason we defend (issue 11 note).
GAME_REJECTED = {
    "3d-platformer-coin.glb": "watertight_failed",
    # sheets carry 22.8% of its area (> watertight.max_sheet_share) and keeping them in the field moves
    # the label 8.6%: it rests on how they are set aside (issue 20)
    "3d-platformer-flag.glb": "sheets",
}

CASES = cases()


def _open_box():
    b = trimesh.creation.box([1.0, 1.0, 1.0])
    b.update_faces(b.face_normals[:, 2] < 0.5)
    b.remove_unreferenced_vertices()
    return b


def independent_source(vertices: np.ndarray, faces: np.ndarray) -> trimesh.Trimesh:
    """The ingest mesh oriented without our code: trimesh merges coincident
    vertices, drops duplicate faces and orients each body (``fix_normals``)."""
    t = trimesh.Trimesh(vertices, faces, process=False)
    t.merge_vertices()
    t.update_faces(t.unique_faces())
    t.remove_unreferenced_vertices()
    bodies = list(t.split(only_watertight=False, repair=False))
    for b in bodies:
        trimesh.repair.fix_normals(b, multibody=False)
    return trimesh.util.concatenate(bodies)


def _analytic():
    s = CASES["sphere"]["mesh"]
    cyl = trimesh.creation.cylinder(radius=0.5, height=1.0, sections=128)
    tor = CASES["torus"]["mesh"]
    return {  # name: (mesh, volume, area of the closed solid)
        "box_open_top": (CASES["box_open_top"]["mesh"], 1.0, 6.0),
        "cup_open_top": (CASES["cup_open_top"]["mesh"], cyl.volume, cyl.area),
        "sphere_holes_1pct": (CASES["sphere_holes_1pct"]["mesh"], s.volume, s.area),
        "sphere_cap_removed": (CASES["sphere_cap_removed"]["mesh"], None, None),
        "torus": (tor, tor.volume, tor.area),
    }


def _remesh(mesh, **kw):
    m = mesh.copy()
    m.merge_vertices()
    eps = winding.OFFSET_REL * float(np.linalg.norm(m.extents))
    wb, wf = winding.side_winding(m, eps)
    return winding_grid.winding_remesh(m, winding.classify_faces(wb, wf) == winding.BOUNDARY, **kw)


# ------------------------------------------------------------------ building blocks
@pytest.mark.parametrize("name", ["box_open_top", "sphere_holes_1pct", "open_sheet"])
def test_caps_close_the_soup(name):
    """Soup plus cap is a closed cycle: its winding number is an integer everywhere."""
    m = CASES[name]["mesh"].copy()
    m.merge_vertices()
    cv, cf, cones = winding_grid.caps(m.vertices, m.faces)
    assert cones
    allf = np.concatenate([m.faces, cf])
    e = np.concatenate([allf[:, [0, 1]], allf[:, [1, 2]], allf[:, [2, 0]]])
    key = np.sort(e, axis=1)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    net = np.bincount(inv.reshape(-1), weights=np.where(e[:, 0] < e[:, 1], 1.0, -1.0))
    assert np.all(net == 0)
    q = np.random.default_rng(0).uniform(m.bounds[0] - 0.2, m.bounds[1] + 0.2, size=(2000, 3))
    w = winding.gwn(cv, allf, q)
    assert np.abs(w - np.rint(w)).max() < 0.01


def test_winding_grid_matches_direct_evaluation():
    """Signed ray counts minus the caps' winding number give the same inside as libigl
    at every grid point, on open, overlapping and coplanar parts and a sheet."""
    soup = _coplanar_soup()
    h = 0.05
    lo = soup.bounds[0] - (3 + np.array(winding.LATTICE_JITTER)) * h
    n = np.ceil((soup.bounds[1] + 3 * h - lo) / h).astype(int) + 1
    axes = [lo[k] + np.arange(n[k]) * h for k in range(3)]
    inside, _, stats = winding_grid.winding_grid(soup, axes)
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    wd = winding.gwn(soup.vertices, soup.faces, grid).reshape(inside.shape)
    clear = np.abs(wd - winding.INSIDE) > winding.FWN_ERROR  # fast winding numbers are approximate
    assert stats["cones"] >= 2
    assert (inside != (wd > winding.INSIDE))[clear].sum() == 0


def test_winding_grid_interpolates_w_clear_of_the_soup():
    """Next to the cap but clear of the soup, ``w`` itself is interpolated (the cap is no singularity
    of ``w``): those points are decided as libigl decides them, their ``w`` is within INTERP_MARGIN of
    libigl's, and ``exact`` gives them the value the cap's points get."""
    soup = CASES["box_open_top"]["mesh"].copy()
    soup.merge_vertices()
    h = 0.02
    lo = soup.bounds[0] - (3 + np.array(winding.LATTICE_JITTER)) * h
    n = np.ceil((soup.bounds[1] + 3 * h - lo) / h).astype(int) + 1
    axes = [lo[k] + np.arange(n[k]) * h for k in range(3)]
    inside, w, stats, approx, exact = winding_grid.winding_field(soup, axes)
    assert stats["soup_clear_interpolated"] > 1000 and approx.sum() == stats["soup_clear_interpolated"]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    wd = winding.gwn(soup.vertices, soup.faces, grid).reshape(inside.shape)
    assert (inside != (wd > winding.INSIDE))[np.abs(wd - winding.INSIDE) > winding.FWN_ERROR].sum() == 0
    ix = np.argwhere(approx)
    assert np.abs(w[approx] - wd[approx]).max() < winding.INTERP_MARGIN
    assert np.abs(exact(ix) - wd[approx]).max() < winding.FWN_ERROR


def _coplanar_soup():
    box = _open_box()
    other = trimesh.creation.box([1.0, 1.0, 1.0])
    other.apply_translation([0.5, 0.0, 0.0])  # overlaps, shares coplanar faces
    other.update_faces(other.face_normals[:, 1] > -0.5)  # open toward -y
    other.remove_unreferenced_vertices()
    sheet = trimesh.Trimesh([[-1, -1, 0.8], [1.5, -1, 0.8], [1.5, 1, 0.9]], [[0, 1, 2]])
    return trimesh.util.concatenate([box, other, sheet])


def test_line_counts_use_the_clean_side():
    """Two closed boxes sharing a face (coplanar, opposite normals): a ray along x through both
    passes the flagged shared faces; the points before them count from the start, the points after
    from the end, and none is left without a count."""
    a = trimesh.creation.box([1.0, 1.0, 1.0])
    b = a.copy()
    b.apply_translation([1.0, 0.0, 0.0])
    m = trimesh.util.concatenate([a, b])
    flagged = winding_grid.coplanar_overlaps(m)
    assert flagged.any()
    from stages.geometry.raycast import intersector

    ray, _ = intersector(m)
    xs = np.array([-1.0, -0.2, 0.3, 0.7, 1.2, 2.0])
    origins = np.array([[-3.0, 0.1234, 0.2345]])
    w, ok = winding_grid.line_counts(m, ray, origins, np.array([1.0, 0, 0]), 10.0, np.zeros(6, int), xs + 3.0, flagged)
    assert ok.all()
    assert w.tolist() == [0, 1, 1, 1, 1, 0]


@pytest.mark.parametrize("name", ["box_open_top", "cup_open_top", "sphere_holes_1pct", "sphere_cap_removed", "torus"])
def test_winding_remesh_area_within_1pct_of_analytic(name):
    mesh, vol, area = _analytic()[name]
    out, _info = _remesh(mesh, resolution=watertight.WatertightConfig().remesh_resolution)
    assert watertight.verify(out) == ""
    if vol is None:  # a cap of 3% of the area cut by a plane: the solid is the sphere less the cap
        hcap = 0.06
        ideal = 4 / 3 * math.pi
        vol = CASES["sphere"]["volume"] * (1 - math.pi * hcap**2 * (3 - hcap) / 3 / ideal)
        s = CASES["sphere"]["mesh"]
        area = s.area * (1 - hcap / 2) + math.pi * (1 - (1 - hcap) ** 2)  # sphere less the cap's area, plus the disc
    assert out.volume == pytest.approx(vol, rel=VOLUME_REL_TOL)
    assert out.area == pytest.approx(area, rel=AREA_REL_TOL)


def test_thin_plate_refines_the_grid():
    """A plate 2% of its width thick: cells shrink until 4 span it, within the bound."""
    plate = CASES["thin_plate"]["mesh"]
    out, info = _remesh(plate, resolution=32, max_resolution=400, min_cells_across=4.0)
    assert info["thickness"] == pytest.approx(0.02, rel=0.15)  # log-spaced steps along the normal
    assert info["resolution"] >= 4 / 0.02 * 0.85
    assert out.volume == pytest.approx(0.02, rel=0.01)
    _, capped = _remesh(plate, resolution=32, max_resolution=64, min_cells_across=4.0)
    assert capped["resolution"] == 64  # remesh_max_resolution bounds the work


# ------------------------------------------------------------------ the stage
def test_flag_on_a_pole_keeps_the_pole_and_records_the_sheet(tmp_path):
    pole = trimesh.creation.cylinder(radius=0.03, height=1.2, sections=64)
    flag = trimesh.Trimesh([[0.03, 0, 0.6], [0.5, 0.0, 0.6], [0.5, 0.05, 0.3], [0.03, 0, 0.3]], [[0, 1, 2], [0, 2, 3]])
    flag.vertices[2, 1] = 0.08  # not planar: no fan fill makes it a solid
    mesh = trimesh.util.concatenate([pole, flag])
    cols = run_chain(mesh, tmp_path, upto="watertight", watertight=watertight.WatertightConfig(max_sheet_share=1.0))[
        "watertight"
    ]
    assert cols["tier"] == "remesh" and cols["solid_method"] == "winding"
    assert cols["volume_out"] == pytest.approx(pole.volume, rel=1e-6)  # no grid needed: the pole is exact
    assert cols["sheet_area"] == pytest.approx(flag.area, rel=1e-9)
    assert cols["sheet_area_share"] == pytest.approx(flag.area / mesh.area, rel=1e-9)
    with pytest.raises(Rejected) as exc:
        run_chain(mesh, tmp_path / "r", upto="watertight", watertight=watertight.WatertightConfig(sheets="reject"))
    assert exc.value.reason == "sheets"


def test_inverted_open_part_is_oriented(tmp_path):
    """A sphere with a large non-planar cut (repair cannot close it), faces reversed."""
    s = CASES["sphere"]["mesh"]
    c = s.triangles_center
    cut = s.copy()
    cut.update_faces(~((c[:, 0] > 0.55) & (c[:, 2] > 0.55)))
    cut.remove_unreferenced_vertices()
    cut.faces = cut.faces[:, ::-1]
    cols = run_chain(cut, tmp_path, upto="watertight")["watertight"]
    assert cols["tier"] == "remesh" and cols["parts_flipped"] == 1
    assert cols["volume_out"] == pytest.approx(s.volume, rel=0.01)


def test_no_inside_at_all(tmp_path):
    """A single sheet is flat; a soup of sheets bounds nothing: no_solid."""
    one = CASES["open_sheet"]["mesh"]
    tris = np.random.default_rng(0).uniform(size=(60, 3, 3))
    soup = trimesh.Trimesh(tris.reshape(-1, 3), np.arange(180).reshape(-1, 3), process=False)
    for i, (mesh, reason) in enumerate(((one, "flat"), (soup, "no_solid"))):
        with pytest.raises(Rejected) as exc:
            run_chain(mesh, tmp_path / str(i), upto="watertight")
        assert exc.value.reason == reason


def _metrics_on(src: trimesh.Trimesh, wt_mesh: trimesh.Trimesh, tmp_path, wt_row: dict):
    """metrics.run on a given source and watertight mesh (normalize: identity)."""
    d = {"ingest": tmp_path / "ingest", "watertight": tmp_path / "watertight"}
    for p in d.values():
        p.mkdir(parents=True)
    npz_writer(np.asarray(src.vertices, float), np.asarray(src.faces, np.int64))(d["ingest"] / MESH_ARTIFACT)
    wt_write = npz_writer(np.asarray(wt_mesh.vertices, float), np.asarray(wt_mesh.faces, np.int64))
    wt_write(d["watertight"] / watertight.ARTIFACT)
    rows = {"ingest": {}, "watertight": wt_row, "normalize": {"center": [0.0, 0.0, 0.0], "scale": 1.0}}
    return metrics.run(AssetInput("t", rows, d), metrics.MetricsConfig(), np.random.default_rng(0))


def test_area_guard_keeps_closed_floors_and_catches_a_doubled_sheet(tmp_path):
    # an open box closed by its top: 1.2x the source's area, all of it closing
    out = run_chain(CASES["box_open_top"]["mesh"], tmp_path / "box")
    m = out["metrics"]
    assert m["area_ratio"] == pytest.approx(1.2)
    assert m["area_closing_share"] == pytest.approx(1 / 6, abs=0.02)
    assert m["area_on_source_ratio"] == pytest.approx(1.0, abs=0.03)
    # a one-sided square "watertighted" into a slab: twice its area on the source
    sheet = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]])
    slab = trimesh.creation.box([1.0, 1.0, 0.004])
    slab.apply_translation([0.5, 0.5, 0.0])
    with pytest.raises(Rejected) as exc:
        _metrics_on(sheet, slab, tmp_path / "slab", {"tier": "remesh", "solid_method": "parity"})
    assert exc.value.reason in ("area_mismatch", "crosscheck_mismatch")
    if exc.value.reason == "area_mismatch":
        assert exc.value.columns["area_on_source_ratio"] > 1.9


def test_open_quarter_shell_gets_its_winding_solid(tmp_path):
    """Formerly crosscheck_undefined: the quarter shell bounds the region where w > 1/2."""
    s = trimesh.creation.icosphere(4)
    c = s.triangles_center
    quarter = s.copy()
    quarter.update_faces((c[:, 0] > 0) & (c[:, 1] > 0))
    quarter.remove_unreferenced_vertices()
    out = run_chain(quarter, tmp_path, watertight=watertight.WatertightConfig(tiers=("remesh",)))
    m = out["metrics"]
    assert m["ray_method"] == "gwn" and m["solid_method"] == "winding"
    assert m["volume_rel_diff"] < 0.01
    rng = np.random.default_rng(5)
    v, se = winding.monte_carlo_volume(quarter.vertices, quarter.faces, 400_000, rng)
    assert out["watertight"]["volume_out"] == pytest.approx(v, rel=0.02, abs=4 * se)


def _open_top_box(ext) -> trimesh.Trimesh:
    b = trimesh.creation.box(ext)
    b.apply_translation([0.0, 0.0, ext[2] / 2])
    b.update_faces(b.triangles_center[:, 2] < b.bounds[1, 2] - 1e-9)  # no top
    b.remove_unreferenced_vertices()
    return b


def test_control_variate_estimate_ends_at_the_definitions_box():
    """Two nested open boxes: w > 1/2 reaches past their mouth (0.9 at 0.05 above it). A reference that
    reaches past the box too (a remesh a third of a cell beyond it) must not bring that region into the
    definition's volume: the control-variate estimate is the plain one's, which samples the box."""
    nest = trimesh.util.concatenate([_open_top_box([1.0, 1.0, 1.0]), _open_top_box([0.8, 0.8, 1.0])])
    assert winding.gwn(nest.vertices, nest.faces, np.array([[0.0, 0.0, 1.05]]))[0] > 0.8
    ref = trimesh.creation.box([1.0, 1.0, 1.1])
    ref.apply_translation([0.0, 0.0, 0.55])
    plain, se_p = winding.monte_carlo_volume(nest.vertices, nest.faces, 30_000, np.random.default_rng(1))
    cv, se_c = winding.monte_carlo_volume(nest.vertices, nest.faces, 30_000, np.random.default_rng(2), reference=ref)
    assert abs(cv - plain) < 4 * math.hypot(se_p, se_c)  # was 7% above it: 1.063 vs 0.990


# ------------------------------------------------------------------ acceptance: game assets
@pytest.mark.long
def test_game_assets_yield_and_independent_volumes(shared_meshes, tmp_path):
    """>= 90% metrics ok; each ok raw volume within 1% of a Monte-Carlo
    estimate of {w > 1/2} of the ingest mesh (libigl directly, no grid; the
    mesh de-duplicated and oriented per body by trimesh, not by our code);
    the rejected ones are the known ones. Where the stage found sheets, they
    are left out of the estimate too: the definition gives them no volume.

    Bounded: 200k points per asset with the watertight mesh as control
    variate, four times more until its standard error is below
    GAME_MC_MAX_STDERR (1% is then three standard errors); the plain
    2M-point estimate of the issue runs in ``bench/geometry.py``.
    """
    from helpers import glob_rows

    from pipeline.config import load_domain
    from pipeline.registry import STAGES
    from pipeline.runner import Runner, RunOptions
    from stages.ingest import load_mesh_npz

    src = shared_meshes / "gameassets"
    if not src.is_dir():
        pytest.skip("../shared/meshes/gameassets not present")
    cfg = load_domain("generic", STAGES, source=str(src))
    r = Runner(cfg, tmp_path, options=RunOptions(workers=2, quiet=True))
    r.run(["ingest", "watertight", "normalize", "metrics"])
    ing = {x["asset_id"]: x for x in glob_rows(r.manifest_dir("ingest"))}
    rows = {x["asset_id"]: x for x in glob_rows(r.manifest_dir("metrics"))}
    wt = {x["asset_id"]: x for x in glob_rows(r.manifest_dir("watertight"))}
    assert len(ing) + sum(len(x["duplicate_paths"] or []) for x in ing.values()) == 25
    names = {a: x["source_path"].split("/")[-1] for a, x in ing.items()}
    ok = [a for a, x in rows.items() if x["status"] == "ok"]
    rejected = {names[a]: (rows.get(a) or wt.get(a))["reason"] for a in ing if a not in ok}
    assert rejected == GAME_REJECTED
    assert len(ok) / len(ing) >= GAME_OK_SHARE
    rng = np.random.default_rng(11)
    for a in ok:
        o = independent_source(*load_mesh_npz(r.root / f"artifacts/ingest/{a}/mesh.npz"))
        if wt[a]["sheet_area"]:  # sheets bound no volume by definition (the flag): leave them out here too
            o, _ = winding.without_sheets(o, winding.OFFSET_REL * float(np.linalg.norm(o.extents)))
        v, f = o.vertices, o.faces
        wv, wf = load_mesh_npz(r.root / f"artifacts/watertight/{a}/watertight.npz")
        ref = trimesh.Trimesh(wv, wf, process=False)
        vol = rows[a]["volume_raw"]
        n = GAME_MC_POINTS
        est, se = winding.monte_carlo_volume(v, f, n, rng, reference=ref)
        while se >= GAME_MC_MAX_STDERR * vol and n < GAME_MC_MAX_POINTS:  # more points where the error is large
            n *= 4
            est, se = winding.monte_carlo_volume(v, f, n, rng, reference=ref)
        assert se < GAME_MC_MAX_STDERR * vol, names[a]
        assert vol == pytest.approx(est, rel=GAME_VOLUME_REL_TOL), names[a]
