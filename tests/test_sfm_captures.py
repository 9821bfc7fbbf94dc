"""Photo scenes as people shoot them (issue 24): lens distortion, portrait and landscape photos in one scene,
photos stored sideways with an EXIF orientation. The scenes are rendered here (``sfm_scenes``): a bumpy,
noise-textured ellipsoid seen through a lens with radial distortion k1 = -0.15 (COLMAP's SIMPLE_RADIAL, OpenCV's
k1), 400x300 photos, vertical field of view 40°."""

from __future__ import annotations

import json

import numpy as np
import pytest
import sfm_scenes
from helpers import open_image
from PIL import Image

from stages import photos, sfm

K1 = -0.15
#: The issue's acceptance bounds: focal length within 1 %, mean reprojection error below 0.7 px.
FOCAL_TOL = 0.01
REPROJECTION_MAX_PX = 0.7
#: Without a lens model the focal comes out this much off at least (measured: 9.0 %).
PINHOLE_FOCAL_ERROR_MIN = 0.03
#: Undistorted masks against the pinhole lens's: intersection over union at least this (distorted: below).
MASK_IOU_MIN = 0.99
#: SIFT features per photo in these tests (400x300 photos: a quarter of the default keeps matching fast).
FEATURES = 2048
STAGES_TO_RENDER = ("ingest", "watertight", "normalize", "metrics", "segment", "sfm", "render")


def run_to_render(source, out, *overrides):
    from pipeline.config import load_domain
    from pipeline.registry import STAGES
    from pipeline.runner import Runner, RunOptions

    cfg = load_domain("food", STAGES, (f"sfm.max_features={FEATURES}", *overrides), str(source))
    r = Runner(cfg, out, options=RunOptions(workers=0, quiet=True))
    r.run([s.name for s in STAGES if s.name in STAGES_TO_RENDER])
    return r


def iou(a, b) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


def test_lens_model_matches_colmap():
    """photos.distort (numpy, what adoption resamples with) is COLMAP's OPENCV / FULL_OPENCV model."""
    pycolmap = pytest.importorskip("pycolmap")
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.6, 0.6, (500, 2))
    for model, coeffs in (
        ("OPENCV", [-0.15, 0.03, 0.001, -0.002]),
        ("FULL_OPENCV", [-0.15, 0.03, 0.001, -0.002, 0.01, 0.02, -0.01, 0.005]),
    ):
        cam = pycolmap.Camera.create_from_model_name(1, model, 400.0, 400, 300)
        cam.params = [410.0, 405.0, 200.5, 150.5, *coeffs]
        ref = cam.img_from_cam(np.concatenate([xy, np.ones((len(xy), 1))], 1))
        d = photos.distort(xy, photos.distortion_coeffs(coeffs))
        ours = d * [410.0, 405.0] + [200.0, 150.0]  # our K: COLMAP's principal point minus 0.5
        assert np.abs(ours + 0.5 - ref).max() < 1e-6


def test_user_cameras_with_distortion_become_pinhole_views(tmp_path):
    """cameras.json with ``distortion`` (OpenCV order): adoption undistorts photo and mask to the pinhole K, so
    K + c2w describe the view; the masks then match the pinhole lens's."""
    scene = tmp_path / "src" / "lens"
    true = sfm_scenes.photograph(scene, views=8, k1=K1, with_mesh=True)
    cams = {
        n: {"K": t["K"].ravel().tolist(), "c2w": t["c2w"].ravel().tolist(), "distortion": [K1]} for n, t in true.items()
    }
    (scene / "cameras.json").write_text(json.dumps(cams))
    r = run_to_render(tmp_path / "src", tmp_path / "out")
    row = next(iter(r.current_rows("render").values()))
    assert (row["status"], row["views"], row["views_undistorted"]) == ("ok", 8, 8), row
    for v in r.table_rows("render", "views"):
        name = f"IMG_{v['view']:03d}.png"
        adopted = np.asarray(open_image(r.root / v["mask"])) > 0
        given = np.asarray(Image.open(scene / "masks" / name)) > 0
        assert iou(adopted, true[name]["pinhole_mask"]) >= MASK_IOU_MIN > iou(given, true[name]["pinhole_mask"])
        assert np.allclose(v["K"], true[name]["K"].ravel())


def test_undistortion_restores_the_pinhole_photo(tmp_path):
    true = sfm_scenes.photograph(tmp_path, views=2, k1=K1)
    for name, t in true.items():
        img = photos.read_photo(tmp_path / "images" / name)
        mask = np.asarray(Image.open(tmp_path / "masks" / name)) > 0
        _out, m = photos.undistort(img, mask, t["K"], photos.distortion_coeffs([K1]))
        pin = t["pinhole_mask"]
        assert iou(m, pin) >= MASK_IOU_MIN > iou(mask, pin)


#: The distorted scene's principal point, pixels right and down of the centre (the issue's figurine had one).
PP_SHIFT = (12, -9)
#: Principal point recovered within this, pixels: a tenth of the shift. COLMAP's multi-threaded bundle
#: adjustment is not bit-reproducible: 0.25 px in one run, 1.10 px in another (CI).
PP_TOL_PX = 1.5


@pytest.mark.long  # a long acceptance run (13-32 s here): VOLSURF_LONG=1 runs it
def test_distorted_scene_recovers_focal_and_reprojects_below_0_7_px(tmp_path):
    """24 photos through a k1 = -0.15 lens with an off-centre principal point: the lens model chosen by
    measurement (SIMPLE_RADIAL, principal point refined, OPENCV tried and not kept: the lens has one coefficient)
    recovers focal, k1 and principal point; without a lens model (before) the focal is 9 % off."""
    pytest.importorskip("pycolmap")
    true = sfm_scenes.photograph(tmp_path, views=24, k1=K1, shift=PP_SHIFT)
    folder = tmp_path
    Kt = next(iter(true.values()))["K"]
    f_true = Kt[0, 0]
    names = sorted(true)
    after = sfm.colmap(folder / "images", names, sfm.SfmConfig(max_features=FEATURES, opencv_min_images=20), 1)
    pinhole = sfm.SfmConfig(max_features=FEATURES, camera_model="SIMPLE_PINHOLE")
    before = sfm.colmap(folder / "images", names, pinhole, 1)
    figures = {}
    for label, res in (("after", after), ("before", before)):
        assert len(res["cameras"]) == len(true), (label, res["unregistered"])
        f = np.mean([K[0, 0] for K, _, _ in res["cameras"].values()])
        figures[label] = (f / f_true - 1, res["error"], res["cameras_model"][0]["model"])
    print(
        f"distorted scene (k1={K1}): focal error and reprojection px, after {figures['after']}, "
        f"before {figures['before']}"
    )
    assert abs(figures["after"][0]) <= FOCAL_TOL and figures["after"][1] < REPROJECTION_MAX_PX, figures
    assert abs(figures["before"][0]) >= PINHOLE_FOCAL_ERROR_MIN and figures["before"][1] > figures["after"][1]
    k = after["cameras_model"][0]["params"][3]
    assert k == pytest.approx(K1, abs=0.02)  # the lens itself is recovered
    K, _, coeffs = next(iter(after["cameras"].values()))
    assert coeffs[0] == pytest.approx(k) and not any(coeffs[1:])  # and exported as OpenCV k1
    assert np.abs(K[:2, 2] - Kt[:2, 2]).max() <= PP_TOL_PX, (K, Kt)
    trials = {(t["model"], t["principal_point"]): t["kept"] for t in after["trials"]}
    assert trials == {("SIMPLE_RADIAL", False): True, ("SIMPLE_RADIAL", True): True, ("OPENCV", True): False}


def test_mixed_orientations_and_exif_register_every_photo(tmp_path):
    """20 photos, 4 of them portrait (2 of those stored sideways as JPEG with EXIF orientation 6): every photo
    registers (one COLMAP camera per upright size), the views come out upright and undistorted, and no warning
    about unregistered photos is raised. Through the runner: segment (user masks), sfm, render."""
    pytest.importorskip("pycolmap")
    portrait, rotated = (0, 5, 10, 15), (5, 15)
    scene = tmp_path / "src" / "phone"
    true = sfm_scenes.photograph(scene, views=20, k1=K1, portrait=portrait, exif_rotated=rotated, with_mesh=True)
    with Image.open(scene / "images" / "IMG_005.jpg") as im:
        assert im.size == (400, 300) and im.getexif()[photos.EXIF_ORIENTATION] == 6  # stored sideways
    r = run_to_render(tmp_path / "src", tmp_path / "out")
    row = next(iter(r.current_rows("sfm").values()))
    assert row["status"] == "ok", row
    assert (row["registered"], row["unregistered"], row["cameras"], row["photos_rotated"]) == (20, 0, 2, 2), row
    assert row["unregistered_photos"] == [] and row["camera_model"] == "SIMPLE_RADIAL"
    assert row["reprojection_error_px"] < REPROJECTION_MAX_PX
    assert not any("not registered" in w for w in row["warnings"] or [])
    ren = next(iter(r.current_rows("render").values()))
    assert (ren["status"], ren["views"], ren["views_rotated"], ren["views_undistorted"]) == ("ok", 20, 2, 20), ren
    views = {v["view"]: v for v in r.table_rows("render", "views")}
    for i, v in views.items():
        name = f"IMG_{i:03d}.jpg" if i in rotated else f"IMG_{i:03d}.png"
        assert (v["width"], v["height"]) == true[name]["size"]  # upright
        adopted = np.asarray(open_image(r.root / v["mask"])) > 0
        assert iou(adopted, true[name]["pinhole_mask"]) >= MASK_IOU_MIN - 0.01, name


def test_a_scene_past_its_budget_stops(tmp_path):
    """COLMAP is cancelled at the scene's budget (the stage rejects it ``sfm_timeout``), not left to the runner's
    kill."""
    import time

    pytest.importorskip("pycolmap")
    true = sfm_scenes.photograph(tmp_path, views=12)
    cfg = sfm.SfmConfig(budget_base_s=0.2, budget_per_photo_s=0.0)
    t0 = time.perf_counter()
    with pytest.raises(TimeoutError):
        sfm.colmap(tmp_path / "images", sorted(true), cfg, 1)
    assert time.perf_counter() - t0 < 30
    assert sfm.budget_s(sfm.SfmConfig(), 200) < 900  # 200 photos fit the default runner.timeout_s
