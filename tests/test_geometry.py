"""Ground-truth geometry: min sphere, watertighting tiers, metrics, cross-check."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import trimesh
from cases import cases
from geom_helpers import run_chain

from stages import metrics, normalize, watertight
from stages.base import Rejected
from stages.geometry import raycast
from stages.geometry.sphere import SPHERE_REL_TOL, _ball, minimum_sphere

#: Stated accuracies (the issue's acceptance numbers).
CASE_REL_TOL = 0.005  # repaired test cases: right answer within 0.5%
RAY_REL_TOL = 0.005  # ray-cast vs signed volume on watertight inputs
PRIMITIVE_REL_TOL = 1e-3  # normalized measures vs analytic
DIAMETER_TOL = 1e-9
BACKENDS = ["triangle"] + (["embree"] if raycast.has_embree() else [])

CASES = cases()


# ------------------------------------------------------------------ min sphere
def brute_force_sphere(pts: np.ndarray) -> float:
    """Independent exact method: the smallest ball through 2-4 points that holds all."""
    best = math.inf
    for k in (2, 3, 4):
        for sub in itertools.combinations(range(len(pts)), k):
            c, r = _ball([pts[i] for i in sub])
            if r < best and np.all(np.linalg.norm(pts - c, axis=1) <= r * (1 + 1e-9)):
                best = r
    return best


def test_min_sphere_matches_brute_force():
    rng = np.random.default_rng(1)
    for t in range(60):
        pts = rng.normal(size=(int(rng.integers(5, 11)), 3)) * rng.uniform(0.05, 3, size=3)
        _, r, _ = minimum_sphere(pts, seed=t)
        assert r == pytest.approx(brute_force_sphere(pts), rel=1e-12)


def test_min_sphere_core_matches_the_whole_set():
    # above CORE_POINTS the ball is solved on a random core grown by what it misses: a few far
    # outliers (which a random core of 4096 rarely holds) must still end up on the sphere
    from stages.geometry.sphere import CORE_POINTS, _exact

    rng = np.random.default_rng(3)
    for t in range(4):
        pts = rng.normal(size=(8 * CORE_POINTS, 3)) * rng.uniform(0.2, 2.0, size=3)
        pts = np.vstack([pts, rng.normal(size=(3, 3)) * 10.0])
        c, r, _support = minimum_sphere(pts, seed=t)
        c0, r0 = _exact(pts, np.random.default_rng(t))
        assert r == pytest.approx(r0, rel=1e-12) and np.allclose(c, c0, atol=1e-9 * r0)
        assert np.linalg.norm(pts - c, axis=1).max() <= r * (1 + SPHERE_REL_TOL)


@pytest.mark.parametrize("shape", ["ellipsoid", "plate", "planar", "line", "cow"])
def test_min_sphere_hard_inputs(shape):
    rng = np.random.default_rng(2)
    if shape == "ellipsoid":  # 50k points, all on the hull
        p = rng.normal(size=(50_000, 3))
        pts = np.vstack([p / np.linalg.norm(p, axis=1)[:, None] * [3.0, 2.0, 1.0], [[3, 0, 0], [-3, 0, 0]]])
        expect = 3.0
    elif shape == "plate":  # a thin box: the sphere through its corners
        pts = trimesh.creation.box([1.0, 1.0, 0.02]).vertices
        expect = math.sqrt(1 + 1 + 0.02**2) / 2
    elif shape == "planar":  # exactly planar points (qhull raises on these)
        pts = np.c_[rng.uniform(size=(5000, 2)), np.zeros(5000)]
        pts = np.vstack([pts, [[0, 0, 0], [1, 1, 0]]])
        expect = None
    elif shape == "line":
        pts = np.c_[np.linspace(0, 2, 50), np.zeros(50), np.zeros(50)]
        expect = 1.0
    else:
        pts = trimesh.creation.icosphere(3).vertices * [1.0, 0.6, 0.4] + rng.normal(scale=0.01, size=(642, 3))
        expect = None
    c, r, support = minimum_sphere(pts)
    assert np.linalg.norm(pts - c, axis=1).max() <= r * (1 + SPHERE_REL_TOL) + 1e-15
    assert len(support) >= 2
    if expect is not None:
        assert r == pytest.approx(expect, rel=1e-9)
    # optimality certificate: the center lies in the convex hull of the support
    # points (else the ball could shrink toward them)
    from scipy.optimize import nnls

    A = np.vstack([support.T, np.ones(len(support))])
    _w, resid = nnls(A, np.r_[c, 1.0])
    assert resid < 1e-6 * max(1.0, r)


# ------------------------------------------------------------------ normalize
def test_normalization_invariant_under_rigid_motion_and_scale():
    mesh = trimesh.creation.icosphere(4)
    mesh.apply_transform(np.diag([1.5, 0.8, 0.5, 1.0]))
    cfg = normalize.NormalizeConfig()
    rng = np.random.default_rng(3)

    def normalized(v):
        keep, _ = normalize.outlier_mask(
            v, cfg.outlier_method, cfg.outlier_sigma, cfg.outlier_subset, np.random.default_rng(0)
        )
        c, r, _ = normalize.reference(v[keep], "sphere", 0)
        return (v - c) / (2 * r)

    base = normalized(mesh.vertices)
    vol0 = metrics.signed_volume(base, mesh.faces)
    for _ in range(5):
        T = trimesh.transformations.random_rotation_matrix(rng.uniform(size=3))
        T[:3, :3] *= rng.uniform(0.01, 100)
        T[:3, 3] = rng.uniform(-50, 50, size=3)
        moved = trimesh.transform_points(mesh.vertices, T)
        out = normalized(moved)
        assert metrics.signed_volume(out, mesh.faces) == pytest.approx(vol0, rel=1e-9)
        # same points up to the rotation
        R = T[:3, :3] / np.cbrt(np.linalg.det(T[:3, :3]))
        assert np.abs(out - base @ R.T).max() < 1e-9


def test_outliers_are_dropped_and_counted():
    mesh = trimesh.creation.icosphere(4)
    v = np.vstack([mesh.vertices, [[50.0, 0, 0]]])
    keep, n = normalize.outlier_mask(v, "axis", 3.0, 50_000, np.random.default_rng(0))
    assert n == len(v) and not keep[-1] and keep[:-1].all()
    keep, _ = normalize.outlier_mask(v, "radial", 3.0, 50_000, np.random.default_rng(0))
    assert not keep[-1]
    assert normalize.outlier_mask(v, "none", 3.0, 10, np.random.default_rng(0))[0].all()


@pytest.mark.parametrize("method", normalize.METHODS)
def test_other_normalizations(method):
    box = trimesh.creation.box([2.0, 1.0, 0.5])
    c, r, _ = normalize.reference(box.vertices, method, 0)
    assert np.allclose(c, 0, atol=1e-9)
    expect = {"sphere": math.sqrt(4 + 1 + 0.25) / 2, "aabb": 1.0, "pca_obb": 1.0, "min_obb": 1.0}[method]
    assert r == pytest.approx(expect, rel=1e-6)


# ------------------------------------------------------------------ metrics
def test_reversed_faces_negate_signed_volume():
    m = trimesh.creation.torus(1.0, 0.3)
    v = metrics.signed_volume(m.vertices, m.faces)
    assert v > 0 and v == pytest.approx(m.volume, rel=1e-12)
    assert metrics.signed_volume(m.vertices, m.faces[:, ::-1]) == pytest.approx(-v, rel=1e-12)
    assert metrics.surface_area(m.vertices, m.faces) == pytest.approx(m.area, rel=1e-12)


#: Closed cases whose numpy ``triangle`` backend run takes 5-25 s here (embree: under 1 s): long runs when
#: embree is there to run them in the default suite; the box and the thin plate check ``triangle`` always.
SLOW_ON_TRIANGLE = ("sphere", "torus", "two_bodies")


@pytest.mark.parametrize(
    "backend,name",
    [
        pytest.param(
            b,
            n,
            marks=[pytest.mark.long] if b == "triangle" and n in SLOW_ON_TRIANGLE and len(BACKENDS) > 1 else [],
        )
        for b in BACKENDS
        for n in ("box", "thin_plate", *SLOW_ON_TRIANGLE)
    ],
)
def test_raycast_matches_signed_volume_on_closed_inputs(backend, name):
    m = CASES[name]["mesh"]
    axes, used = raycast.ray_volume(m, n=metrics.MetricsConfig().ray_grid, backend=backend)
    assert used == backend
    for est in ("parity", "winding"):
        assert np.median([getattr(a, est) for a in axes]) == pytest.approx(m.volume, rel=RAY_REL_TOL)


@pytest.mark.parametrize(
    "backend", [pytest.param(b, marks=pytest.mark.long) if b == "triangle" else b for b in BACKENDS]
)
def test_raycast_pitfalls(backend):  # the numpy triangle backend takes 17 s here: a long run
    holed = CASES["sphere_holes_5pct"]["mesh"]
    axes, _ = raycast.ray_volume(holed, backend=backend)
    assert all(a.invalid_parity > 0.05 for a in axes)  # odd rays are seen...
    assert np.median([a.parity for a in axes]) == pytest.approx(
        CASES["sphere"]["volume"], rel=RAY_REL_TOL
    )  # ...and filled
    over = CASES["overlapping"]
    axes, _ = raycast.ray_volume(over["mesh"], backend=backend)
    parity, winding = np.median([a.parity for a in axes]), np.median([a.winding for a in axes])
    assert winding == pytest.approx(over["volume"], rel=RAY_REL_TOL)  # union
    assert parity < 0.9 * over["volume"]  # XOR: shared volume counted as outside
    sphere = CASES["sphere"]["mesh"]
    f = sphere.faces.copy()
    flip = np.random.default_rng(4).uniform(size=len(f)) < 0.2
    f[flip] = f[flip][:, ::-1]
    axes, _ = raycast.ray_volume(trimesh.Trimesh(sphere.vertices, f, process=False), backend=backend)
    assert np.median([a.parity for a in axes]) == pytest.approx(CASES["sphere"]["volume"], rel=RAY_REL_TOL)
    assert max(a.invalid_winding for a in axes) > 0.3  # flips break the winding count


# ------------------------------------------------------------------ watertight
@pytest.mark.parametrize("name", sorted(CASES))
def test_watertight_cases(name, tmp_path):
    case = CASES[name]
    cfg = watertight.WatertightConfig(cavities=case.get("cavities", "keep"))
    if case.get("reason"):
        with pytest.raises(Rejected) as exc:
            run_chain(case["mesh"], tmp_path, upto="watertight", watertight=cfg)
        assert exc.value.reason == case["reason"]
        return
    cols = run_chain(case["mesh"], tmp_path, upto="watertight", watertight=cfg)["watertight"]
    assert cols["volume_out"] == pytest.approx(case["volume"], rel=CASE_REL_TOL)
    assert cols["tier"] in ("closed", "repair", "remesh")
    if name in ("sphere", "torus", "box", "thin_plate", "two_bodies", "sphere_soup"):
        assert cols["tier"] == "closed"
        assert cols["volume_out"] == pytest.approx(case["mesh"].volume, rel=1e-12)  # unchanged
    if name == "overlapping":
        assert cols["overlapping"] is True and cols["bodies_out"] == 1
    if name.startswith("hollow"):
        assert cols["cavities"] == 1 and cols["cavity_policy"] == case["cavities"]
    if name == "sphere_debris":
        assert cols["debris_dropped"] == 20


@pytest.mark.parametrize(
    "name", ["sphere", "sphere_holes_5pct", "sphere_cap_removed", "torus", "box_open_top", "sphere_dup_flipped"]
)
def test_remesh_alone(name):
    from stages.geometry.remesh import remesh

    case = CASES[name]
    out, info = remesh(case["mesh"])
    assert watertight.verify(out) == ""
    assert info["resolution"] >= 128
    assert out.volume == pytest.approx(case["volume"], rel=CASE_REL_TOL)


def test_remesh_refines_for_thin_shapes():
    from stages.geometry.remesh import remesh

    plate = CASES["thin_plate"]
    out, info = remesh(plate["mesh"])
    assert info["resolution"] > 128
    assert out.volume == pytest.approx(plate["volume"], rel=CASE_REL_TOL)


def test_remesh_tier_closes_what_repair_cannot(tmp_path):
    # a non-planar hole larger than SMALL_HOLE_REL: a cut along two planes
    s = CASES["sphere"]["mesh"]
    c = s.triangles_center
    cut = s.copy()
    cut.update_faces(~((c[:, 0] > 0.55) & (c[:, 2] > 0.55)))
    cut.remove_unreferenced_vertices()
    cols = run_chain(cut, tmp_path, upto="watertight")["watertight"]
    assert cols["tier"] == "remesh" and cols["tiers_tried"] == ["closed", "repair", "remesh"]
    assert cols["volume_out"] == pytest.approx(s.volume, rel=0.01)


def test_soup_of_sheets_is_rejected(tmp_path):
    rng = np.random.default_rng(0)
    tris = rng.uniform(size=(100, 3, 3))
    soup = trimesh.Trimesh(tris.reshape(-1, 3), np.arange(300).reshape(-1, 3), process=False)
    with pytest.raises(Rejected) as exc:
        run_chain(soup, tmp_path, upto="watertight")
    assert exc.value.reason == "no_solid" and "winding number" in exc.value.message


def test_manifoldplus_tier_missing_binary_says_how_to_install(tmp_path):
    from stages.base import StageFailure

    cfg = watertight.WatertightConfig(tiers=("manifoldplus",), manifoldplus_bin="no-such-manifoldplus")
    with pytest.raises(StageFailure) as exc:
        run_chain(CASES["sphere"]["mesh"], tmp_path, upto="watertight", watertight=cfg)
    assert exc.value.reason == "manifoldplus_missing" and "ManifoldPlus" in exc.value.message


def test_manifoldplus_tier_runs_the_binary_contract(tmp_path):
    """Drives the subprocess contract (--input, --output, --depth) with a
    stand-in executable that copies its input; the real binary is opt-in."""
    exe = tmp_path / "fake-manifold"
    exe.write_text(
        "#!/bin/sh\nwhile [ $# -gt 0 ]; do case $1 in --input) i=$2;; --output) o=$2;; esac; shift; done\ncp "
        '"$i" "$o"\n'
    )
    exe.chmod(0o755)
    cfg = watertight.WatertightConfig(tiers=("manifoldplus",), manifoldplus_bin=str(exe))
    cols = run_chain(CASES["box"]["mesh"], tmp_path / "run", upto="watertight", watertight=cfg)["watertight"]
    assert cols["tier"] == "manifoldplus" and cols["volume_out"] == pytest.approx(CASES["box"]["volume"], rel=1e-9)


# ------------------------------------------------------------------ the chain
@pytest.mark.parametrize("name", ["sphere", "sphere_holes_5pct", "overlapping", "sphere_dup_flipped", "hollow_keep"])
def test_metrics_cross_check_passes(name, tmp_path):
    case = CASES[name]
    out = run_chain(
        case["mesh"], tmp_path, watertight=watertight.WatertightConfig(cavities=case.get("cavities", "keep"))
    )
    m, n = out["metrics"], out["normalize"]
    assert n["radius"] * n["scale"] * 2 == pytest.approx(1.0, abs=DIAMETER_TOL)
    assert m["volume"] == pytest.approx(case["volume"] * n["scale"] ** 3, rel=CASE_REL_TOL)
    assert m["volume_raw"] == pytest.approx(case["volume"], rel=CASE_REL_TOL)
    assert m["volume_rel_diff"] < 0.03
    if out["watertight"]["solid_method"] == "winding":  # an open source: the Monte-Carlo check, no rays cast
        assert m["ray_method"] == "gwn" and m["volume_ray_parity"] is None and m["volume_gwn"] is not None
    else:
        assert m["ray_method"] == ("winding" if out["watertight"]["source_winding_consistent"] else "parity")
        assert m["volume_ray_parity"] is not None and m["volume_ray_winding"] is not None


def test_cavity_fill_policy_is_caught_by_the_cross_check(tmp_path):
    # filling the cavity measures the exterior; rays of the source see the material
    case = CASES["hollow_fill"]
    with pytest.raises(Rejected) as exc:
        run_chain(case["mesh"], tmp_path, watertight=watertight.WatertightConfig(cavities="fill"))
    assert exc.value.reason == "crosscheck_mismatch"
    cfg = metrics.MetricsConfig(max_rel_diff=0.5)
    out = run_chain(case["mesh"], tmp_path / "b", watertight=watertight.WatertightConfig(cavities="fill"), metrics=cfg)
    assert out["metrics"]["volume_rel_diff"] == pytest.approx(0.125, rel=0.01)  # 1 - 0.5**3


def test_primitives_through_the_runner(tmp_path):
    """Normalized volume and area of every primitive: analytic (0.1%) and exact mesh value."""
    from helpers import glob_rows

    from pipeline.config import load_domain
    from pipeline.registry import STAGES
    from pipeline.runner import Runner, RunOptions
    from stages import artifacts as art

    cfg = load_domain("primitives", STAGES, ("ingest.count=7",))
    r = Runner(cfg, tmp_path, options=RunOptions(workers=0, quiet=True))
    r.run(["ingest", "watertight", "normalize", "metrics"])  # the labels' chain (render is tested on its own)
    ing = {x["asset_id"]: x for x in glob_rows(r.manifest_dir("ingest"))}
    norm = {x["asset_id"]: x for x in glob_rows(r.manifest_dir("normalize"))}
    rows = glob_rows(r.manifest_dir("metrics"))
    assert len(rows) == 7 and all(x["status"] == "ok" for x in rows)
    for m in rows:
        i, n = ing[m["asset_id"]], norm[m["asset_id"]]
        s = n["scale"]
        assert 2 * n["radius"] * s == pytest.approx(1.0, abs=DIAMETER_TOL)
        assert n["max_kept_norm"] <= 0.5 * (1 + DIAMETER_TOL)
        assert m["volume"] == pytest.approx(i["analytic_volume"] * s**3, rel=PRIMITIVE_REL_TOL)
        assert m["area"] == pytest.approx(i["analytic_area"] * s**2, rel=PRIMITIVE_REL_TOL)
        v, f = art.read_mesh(r.root / f"artifacts/ingest/{m['asset_id']}/mesh.npz")
        mesh = trimesh.Trimesh(v, f, process=False)
        assert m["volume_raw"] == pytest.approx(mesh.volume, rel=1e-9)
        assert m["area_raw"] == pytest.approx(mesh.area, rel=1e-9)
        assert m["volume_rel_diff"] < RAY_REL_TOL
        assert m["watertight_tier"] == "closed"


#: Shared (non-game) meshes labelled before issue 11; they must stay labelled.
SHARED_OK_BEFORE = {
    "rc_coral.stl",
    "textured_simple_reoriented.obj",
    "ycb_pear_vhacd.obj",
    "spot_textured.glb",
    "ods_penguin.obj",
    "ods_plane_holes.obj",
    "ods_sphere.obj",
    "ods_torus.obj",
    "ods_wingnut.obj",
    "tri_7_8ths_cube.stl",
    "tri_BoxTextured.glb",
    "tri_Duck.glb",
    "capsule.obj",
    "tri_featuretype.STL",
    "ods_hand_lowres.obj",
    "ods_human_man_smpl.obj",
}
#: Labelled since the winding-number remesh (open scan, soup of parts, holed wall) and the area guard
#: that no longer rejects closed floors (the open cube).
SHARED_OK_NOW = SHARED_OK_BEFORE | {
    "hab_mcap_montipora_capitata.ply",
    "igl_truck.obj",
    "tri_wallhole.obj",
    "ods_cube_no_bottom.obj",
}


@pytest.mark.long
def test_shared_meshes_are_verified_or_rejected(shared_meshes, tmp_path):
    import shutil

    from helpers import glob_rows

    from pipeline.config import load_domain
    from pipeline.registry import STAGES
    from pipeline.runner import Runner, RunOptions

    src = tmp_path / "src"
    for sub in sorted(shared_meshes.iterdir()):
        # the game assets and the objaverse_like kits have their own tests (test_winding.py, test_labels.py)
        if sub.is_dir() and sub.name not in ("gameassets", "objaverse_like"):
            shutil.copytree(sub, src / sub.name)
    cfg = load_domain("generic", STAGES, source=str(src))
    r = Runner(cfg, tmp_path / "out", options=RunOptions(workers=2, quiet=True))
    r.run(["ingest", "watertight", "normalize", "metrics"])
    ing = {x["asset_id"]: x["source_path"].split("/")[-1] for x in glob_rows(r.manifest_dir("ingest"))}
    wt = glob_rows(r.manifest_dir("watertight"))
    assert len(wt) == 21  # every mesh with faces
    for row in wt:
        assert row["status"] in ("ok", "rejected"), row
        if row["status"] == "rejected":
            assert row["reason"] in ("watertight_failed", "flat", "no_solid")
        elif row["tier"] == "closed" and row["cavities"] == 0 and not row["overlapping"]:
            assert row["volume_out"] == pytest.approx(row["volume_in"], rel=1e-12)
    ok = set()
    for row in glob_rows(r.manifest_dir("metrics")):
        assert row["status"] in ("ok", "rejected")
        if row["status"] == "ok":
            assert row["volume_rel_diff"] < 0.03
            ok.add(ing[row["asset_id"]])
    assert ok == SHARED_OK_NOW
