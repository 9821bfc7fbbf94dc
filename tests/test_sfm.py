"""Photo scenes without cameras: COLMAP structure from motion, the views frame, hull on recovered cameras.

The scene: 30 renders of a real shared mesh (Keenan Crane's Spot, public
domain) written as plain images. Spot's own texture is too smooth for SIFT at
this resolution (about 75 keypoints a view, nothing registers), so the renders
paint a seeded multi-octave noise image on its UV map; the ground truth is the
unchanged shared file.
"""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest
from helpers import load_npy, open_image
from PIL import Image

from pipeline.config import load_domain
from pipeline.registry import STAGES
from pipeline.runner import Runner, RunOptions
from stages import artifacts as art
from stages import render, sfm
from stages.geometry import cameras
from stages.geometry.sphere import minimum_sphere

pycolmap = pytest.importorskip("pycolmap")

VIEWS, WIDTH, HEIGHT, FOV = 30, 400, 300, 30.0
#: Camera distance, bounding-box diagonals (the object fills most of the frame: SIFT needs the pixels).
DISTANCE = 1.5
#: The issue's acceptance bounds.
MIN_REGISTERED_SHARE = 0.9
CENTRE_TOL = 0.02  # of the scene size (the true camera centres' largest distance)
HULL_SURFACE_TOL = 0.03  # median distance of hull points to the mesh, unit diameter (as tests/test_reconstruct.py)
SPOT = "generic/ajc_spot_textured/spot_textured.glb"


def noise_texture(size: int = 512, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = np.zeros((size, size, 3))
    for cells, w in ((16, 1.0), (64, 0.8), (256, 0.6)):
        a = (rng.uniform(0, 1, (cells, cells, 3)) * 255).astype(np.uint8)
        out += w * np.asarray(Image.fromarray(a).resize((size, size), Image.BICUBIC), float) / 255
    out = (out - out.min()) / (out.max() - out.min())
    return (out * 255).astype(np.uint8)


def photograph(mesh_file, folder, with_cameras: bool, with_masks: bool = True, with_mesh: bool = True) -> dict:
    """30 views around the mesh in its own units, as a photo scene; returns the true cameras."""
    pieces = [
        (v, f, {**m, "image": noise_texture()} if m["kind"] == "image" else m, n)
        for v, f, m, n in render.pieces_from_source(mesh_file)
    ]
    allv = np.concatenate([p[0] for p in pieces])
    center, diam = (allv.min(0) + allv.max(0)) / 2, float(np.linalg.norm(allv.max(0) - allv.min(0)))
    light = render.sample_lighting(render.RenderConfig(), np.random.default_rng(0))
    r = render.Renderer(pieces, light, WIDTH, HEIGHT)
    rng = np.random.default_rng(3)
    az = np.linspace(0, 360, VIEWS, endpoint=False) + rng.uniform(-5, 5, VIEWS)
    el = np.where(np.arange(VIEWS) % 2 == 0, 20.0, 45.0) + rng.uniform(-5, 5, VIEWS)
    (folder / "images").mkdir(parents=True)
    if with_masks:
        (folder / "masks").mkdir()
    cams = {}
    for i in range(VIEWS):
        pos = center + DISTANCE * diam * cameras.direction(az[i], el[i])
        c2w = cameras.look_at(pos, center, np.array([0, 0, 1.0]))
        cam = dict(position=pos, focal=center, c2w=c2w, fov_deg=FOV, distance=DISTANCE * diam, shift=(0, 0))
        rgb, mask, _ = r.render(cam, extent=diam)
        Image.fromarray(rgb).save(folder / "images" / f"IMG_{i:02d}.png")
        if with_masks:  # the masks a user (or a segmenter) would bring: here the renderer's alpha
            Image.fromarray(mask.astype(np.uint8) * 255).save(folder / "masks" / f"IMG_{i:02d}.png")
        K = cameras.intrinsics(WIDTH, HEIGHT, FOV)
        cams[f"IMG_{i:02d}.png"] = {"K": K.ravel().tolist(), "c2w": c2w.ravel().tolist()}
    r.close()
    if with_cameras:
        (folder / "cameras.json").write_text(json.dumps(cams))
    if with_mesh:
        shutil.copy(mesh_file, folder / "mesh.glb")
    return cams


def similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Umeyama: scale s, rotation R, translation t with dst ≈ s R src + t."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (a**2).sum(1).mean())
    return s, R, md - s * R @ ms


def carved_volume(views: list[dict], root) -> float:
    """Normalized volume of the visual hull of views rows: cells inside every view's mask (a 96-cube grid over the
    hull's root box), over the (2R)^3 of the carved cells' minimum sphere."""
    cells = 96
    h = 1.1 / cells
    idx = np.stack(np.meshgrid(*[np.arange(cells)] * 3, indexing="ij"), -1).reshape(-1, 3)
    centres = -0.55 + (idx + 0.5) * h
    vs = [
        (np.reshape(v["K"], (3, 3)), np.reshape(v["c2w"], (4, 4)), np.asarray(open_image(root / v["mask"])) > 0)
        for v in views
    ]
    seen, inside = sfm._inside(centres, vs)
    occ = centres[(seen == len(vs)) & (inside == len(vs))]
    _, radius, _ = minimum_sphere(occ)
    return len(occ) * h**3 / (2 * radius) ** 3


def _ids(r: Runner) -> dict[str, str]:
    return {row["source_path"]: a for a, row in r.current_rows("ingest").items()}


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    from conftest import SHARED_MESHES

    if not (SHARED_MESHES / SPOT).is_file():
        pytest.skip("../shared/meshes not present (tests with real third-party meshes skip)")
    src = tmp_path_factory.mktemp("photos")
    true = photograph(SHARED_MESHES / SPOT, src / "cow_cameras", with_cameras=True)
    photograph(SHARED_MESHES / SPOT, src / "cow_sfm", with_cameras=False)
    photograph(SHARED_MESHES / SPOT, src / "cow_photos_only", with_cameras=False, with_masks=False)
    (src / "cow_photos_only" / "prompt.txt").write_text("cow")
    bread = src / "bread_no_mesh"
    (bread / "images").mkdir(parents=True)
    (bread / "masks").mkdir()
    shutil.copy(src / "cow_sfm" / "images" / "IMG_00.png", bread / "images")
    shutil.copy(src / "cow_sfm" / "masks" / "IMG_00.png", bread / "masks")
    return src, true


@pytest.mark.long  # a long acceptance run (13-32 s here): VOLSURF_LONG=1 runs it
def test_photos_only_run_without_models(scenes, tmp_path_factory):
    """`volsurf run --domain food` on photos without cameras, with and without masks, no model installed."""
    from typer.testing import CliRunner

    from pipeline.cli import app

    src, true = scenes
    out = tmp_path_factory.mktemp("out")
    sets = ("reconstruct.n_min=10000", "reconstruct.n_max=100000000")
    args = ["--domain", "food", "--source", str(src), "--out", str(out), "--set", sets[0], "--set", sets[1]]
    res = CliRunner().invoke(app, ["run", "-q", "-w", "0", *args])
    assert res.exit_code == 0, res.output
    assert re.search(r"skipped segment:.*segment\.model", res.output.replace("\n", " ")), res.output
    cfg = load_domain("food", STAGES, sets, str(src))
    r = Runner(cfg, out, options=RunOptions(workers=0, quiet=True))
    ids = _ids(r)
    ing = r.current_rows("ingest")
    bread = ing[ids["bread_no_mesh"]]
    assert (bread["status"], bread["reason"]) == ("rejected", "no_ground_truth_mesh") and "mesh.<" in bread["error"]
    # photos without masks wait for a segmenter: no segment row, pending in status
    assert ids["cow_photos_only"] not in r.current_rows("segment")
    status = CliRunner().invoke(app, ["status", *args])
    assert re.search(r"segment\s+│\s+2\s+│\s+0\s+│\s+0\s+│\s+1", status.output), status.output
    # masks + cameras and masks only both end reconstructed
    rc = r.current_rows("reconstruct")
    for name in ("cow_cameras", "cow_sfm"):
        assert rc[ids[name]]["status"] == "ok", rc[ids[name]]
    row = r.current_rows("sfm")[ids["cow_sfm"]]
    assert (row["status"], row["camera_source"], row["images"]) == ("ok", "sfm", VIEWS)
    assert row["registered_share"] >= MIN_REGISTERED_SHARE and row["reprojection_error_px"] < 1.0, row
    assert r.current_rows("sfm")[ids["cow_cameras"]]["camera_source"] == "user"
    ren = r.current_rows("render")
    assert (ren[ids["cow_sfm"]]["frame"], ren[ids["cow_sfm"]]["camera_source"]) == ("sfm_views", "sfm")
    assert (ren[ids["cow_cameras"]]["frame"], ren[ids["cow_cameras"]]["mask_source"]) == ("mesh_normalized", "user")

    # recovered camera centres = true ones up to a similarity, within 2% of the scene size
    rec = art.read_json(r.root / row["artifacts"][0])
    names = sorted(n for n in rec if rec[n] is not None)
    est = np.array([np.reshape(rec[n]["c2w_sfm"], (4, 4))[:3, 3] for n in names])
    ref = np.array([np.reshape(true[n]["c2w"], (4, 4))[:3, 3] for n in names])
    s, R, t = similarity(est, ref)
    err = np.linalg.norm(s * est @ R.T + t - ref, axis=1)
    size = max(np.linalg.norm(a - b) for a in ref for b in ref)
    assert err.max() <= CENTRE_TOL * size, (err.max() / size, err.mean() / size)
    # the views frame's cameras match the same centres too (rotation and scale only change)
    views = {v["image"]: v for v in r.table_rows("render", "views") if v["asset_id"] == ids["cow_sfm"]}
    assert len(views) == row["registered"] and all(v["c2w"] is not None for v in views.values())

    # the hull from the recovered cameras: the same normalized volume as from the true cameras, within the hull's
    # own error (the true-camera hull against the mesh); both clouds lie on the mesh's surface
    import trimesh

    from stages.ingest import load_mesh_npz

    m = r.current_rows("metrics")
    gt = m[ids["cow_cameras"]]
    by_asset = {}
    for v in r.table_rows("render", "views"):
        by_asset.setdefault(v["asset_id"], []).append(v)
    vols = {name: carved_volume(by_asset[ids[name]], r.root) for name in ("cow_cameras", "cow_sfm")}
    norm = r.current_rows("normalize")[ids["cow_cameras"]]
    vtx, fcs = load_mesh_npz(r.root / f"artifacts/ingest/{ids['cow_cameras']}/mesh.npz")
    unit = trimesh.Trimesh((vtx - np.asarray(norm["center"])) * norm["scale"], fcs, process=False)
    # the hull's own error: its normalized volume against the mesh's (each over its own minimum sphere)
    _, r_mesh, _ = minimum_sphere(np.asarray(unit.vertices))
    mesh_vol = gt["volume"] / (2 * r_mesh) ** 3
    hull_error = abs(vols["cow_cameras"] - mesh_vol) / mesh_vol
    assert abs(vols["cow_sfm"] - vols["cow_cameras"]) / vols["cow_cameras"] <= hull_error, (vols, hull_error)
    # the sfm cloud, taken into the mesh's frame by the cameras' similarity, lies on the surface like the true one
    v_sfm = sorted(by_asset[ids["cow_sfm"]], key=lambda v: v["view"])
    v_true = {v["view"]: v for v in by_asset[ids["cow_cameras"]]}
    a = np.array([np.reshape(v["c2w"], (4, 4))[:3, 3] for v in v_sfm])
    b = np.array([np.reshape(v_true[v["view"]]["c2w"], (4, 4))[:3, 3] for v in v_sfm])
    s2, R2, t2 = similarity(a, b)
    dists = {}
    for name in ("cow_cameras", "cow_sfm"):
        pts = load_npy(r.root / rc[ids[name]]["artifacts"][0])
        # back from the cloud frame (own sphere) to the backend frame: cloud = (points - centroid) * factor
        p = pts[:, :3] / rc[ids[name]]["cloud_scale_factor"] + np.asarray(rc[ids[name]]["centroid"])
        if name == "cow_sfm":
            p = s2 * p @ R2.T + t2
        _, d, _ = trimesh.proximity.closest_point(unit, p[::10])
        dists[name] = float(np.median(d))
    assert dists["cow_sfm"] <= HULL_SURFACE_TOL and dists["cow_cameras"] <= HULL_SURFACE_TOL, dists

    # no label depends on the SfM frame: both scenes carry the mesh's ground truth (up to the last bits of
    # the per-asset seeded outlier subset of normalize)
    for col in ("volume", "area", "volume_raw", "area_raw"):
        assert m[ids["cow_sfm"]][col] == pytest.approx(gt[col], rel=1e-9)
    from pipeline.export import build

    table = {x["asset_id"]: x for x in build(r, r.domain.export).to_pylist()}
    assert (table[ids["cow_sfm"]]["camera_frame"], table[ids["cow_cameras"]]["camera_frame"]) == (
        "sfm_views",
        "mesh_normalized",
    )
    for col in ("volume", "area"):
        assert table[ids["cow_sfm"]][col] == pytest.approx(table[ids["cow_cameras"]][col], rel=1e-9)
    print(
        f"sfm: {row['registered']}/{VIEWS} registered, reprojection {row['reprojection_error_px']:.3f} px, "
        f"centres max {err.max() / size:.4f} mean {err.mean() / size:.4f} of the scene size; hull normalized volume "
        f"true cameras {vols['cow_cameras']:.4f}, sfm {vols['cow_sfm']:.4f}, hull error vs mesh {hull_error:.4f}; "
        f"median surface distance {dists}; "
        f"views-frame scale against the mesh frame {s2:.4f}"
    )


def _sphere_views(scale: float):
    """Cameras around a sphere of radius 0.3 * scale and their exact silhouettes."""
    rng = np.random.default_rng(0)
    az, el = cameras.sample_directions(12, 60.0, rng)
    views = []
    K = cameras.intrinsics(160, 120, 40.0)
    v, u = np.mgrid[0:120, 0:160]
    for a, e in zip(az, el, strict=False):
        c2w = cameras.look_at(3.0 * scale * cameras.direction(a, e), np.zeros(3), np.array([0, 0, 1.0]))
        rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
        d = rays @ c2w[:3, :3].T
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        o = c2w[:3, 3]
        # ray-sphere: distance of the centre to the ray below the radius
        closest = np.linalg.norm(np.cross(d, -o), axis=-1)
        views.append((K, c2w, closest < 0.3 * scale))
    pts = rng.normal(size=(200, 3))
    pts = 0.3 * scale * pts / np.linalg.norm(pts, axis=1, keepdims=True)
    return pts, views


def test_views_frame_does_not_depend_on_the_sfm_scale():
    pts1, v1 = _sphere_views(1.0)
    pts2, v2 = _sphere_views(37.0)
    c1, s1, _ = sfm.views_frame(pts1, v1)
    c2, s2, _ = sfm.views_frame(pts2, v2)
    assert s1 == pytest.approx(37.0 * s2, rel=1e-6)
    for (_, a, _), (_, b, _) in zip(v1, v2, strict=False):
        assert np.allclose(sfm.to_views_frame(a, c1, s1), sfm.to_views_frame(b, c2, s2), atol=1e-6)
    # the carved sphere gets diameter about 1 (the carve is coarse: a few cells of slack)
    assert 1 / (2 * 0.3 * s1) == pytest.approx(1.0, abs=0.1)
