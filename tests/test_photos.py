"""Real-photo scenes (the food domain): photos become views, no render stage."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from PIL import Image

from pipeline.config import load_domain
from pipeline.registry import STAGES
from pipeline.runner import Runner, RunOptions
from stages import artifacts as art
from stages import render
from stages.geometry import cameras

VIEWS = 12


def make_scene(folder, with_cameras=True):
    """A 'photographed' ellipsoid: our renderer plays the camera, in the mesh's own units."""
    mesh = trimesh.creation.icosphere(4, radius=1.0)
    mesh.apply_transform(np.diag([6.0, 4.0, 3.0, 1.0]))  # centimetres, say
    mesh.apply_translation([10.0, -5.0, 2.0])
    (folder / "images").mkdir(parents=True)
    (folder / "masks").mkdir()
    mesh.export(folder / "mesh.obj")
    light = render.sample_lighting(render.RenderConfig(), np.random.default_rng(0))
    r = render.Renderer(
        [(mesh.vertices, mesh.faces, {"kind": "color", "color": (0.9, 0.6, 0.3)}, mesh.vertex_normals)], light, 320, 240
    )
    cams = {}
    rng = np.random.default_rng(1)
    az, el = cameras.sample_directions(VIEWS, 70.0, rng)
    center, diameter = mesh.bounds.mean(axis=0), 12.0
    for i in range(VIEWS):
        pos = center + 3.4 * diameter * cameras.direction(az[i], el[i])
        c2w = cameras.look_at(pos, center, np.array([0, 0, 1.0]))
        cam = dict(position=pos, focal=center, c2w=c2w, fov_deg=26.0, distance=3.4 * diameter, shift=(0, 0))
        rgb, mask, _ = r.render(cam, extent=diameter)  # photos are not in the unit frame
        Image.fromarray(rgb).save(folder / "images" / f"IMG_{i:02d}.jpg", quality=95)
        Image.fromarray(mask.astype(np.uint8) * 255).save(folder / "masks" / f"IMG_{i:02d}.png")
        cams[f"IMG_{i:02d}.jpg"] = {
            "K": cameras.intrinsics(320, 240, 26.0).ravel().tolist(),
            "c2w": c2w.ravel().tolist(),
        }
    r.close()
    if with_cameras:
        (folder / "cameras.json").write_text(json.dumps(cams))
    return mesh


def run(source, out, *overrides):
    cfg = load_domain("food", STAGES, overrides, str(source))
    r = Runner(cfg, out, options=RunOptions(workers=0, quiet=True))
    r.run([s.name for s in STAGES])
    return r


def test_photo_scene_becomes_views_and_a_point_cloud(tmp_path):
    mesh = make_scene(tmp_path / "src" / "pasta")
    r = run(tmp_path / "src", tmp_path / "out", "reconstruct.n_min=5000")
    ing = next(iter(r.current_rows("ingest").values()))
    assert (ing["status"], ing["format"], ing["photos"]) == ("ok", "photos", VIEWS)
    m = next(iter(r.current_rows("metrics").values()))
    assert m["volume_raw"] == pytest.approx(mesh.volume, rel=1e-9)
    row = next(iter(r.current_rows("render").values()))
    assert (row["status"], row["backend"], row["views"]) == ("ok", "photos", VIEWS)
    views = r.table_rows("render", "views")
    assert len(views) == VIEWS and all(v["depth"] is None and v["K"] is not None for v in views)
    assert all(art.exists(r.root / v["image"]) and art.exists(r.root / v["mask"]) for v in views)
    rc = next(iter(r.current_rows("reconstruct").values()))
    assert rc["status"] == "ok", rc
    pts = art.read_npy(r.root / rc["artifacts"][0])
    norm = next(iter(r.current_rows("normalize").values()))
    unit = trimesh.Trimesh((mesh.vertices - np.asarray(norm["center"])) * norm["scale"], mesh.faces)
    _, d, _ = trimesh.proximity.closest_point(
        unit, pts[::20, :3] / rc["cloud_scale_factor"] + np.asarray(rc["centroid"])
    )
    assert np.median(d) < 0.03  # cameras moved into the normalized frame correctly


def test_photos_without_cameras_that_sfm_cannot_register_are_rejected(tmp_path):
    pytest.importorskip("pycolmap")
    from stages import sfm

    make_scene(tmp_path / "src" / "soup", with_cameras=False)  # one flat colour: no features to match
    r = run(tmp_path / "src", tmp_path / "out", "reconstruct.n_min=5000")
    seg = next(iter(r.current_rows("segment").values()))
    assert (seg["status"], seg["mask_source"], seg["masks_user"]) == ("ok", "user", VIEWS)
    row = next(iter(r.current_rows("sfm").values()))
    assert (row["status"], row["reason"], row["images"]) == ("rejected", "sfm_failed", VIEWS)
    assert f"of {VIEWS} images registered" in row["error"] and "cameras.json" in row["error"]
    # every photo accounted for, with COLMAP's cause, and the message names the main one and its fix
    assert row["unregistered"] == VIEWS - row["registered"] == len(row["unregistered_photos"])
    cause = row["unregistered_photos"][0].split(": ", 1)[1].split(" ")[0]
    assert cause in sfm.ADVICE and f"unregistered: {cause}" in row["error"] and sfm.ADVICE[cause] in row["error"]
    assert r.current_rows("render") == {}


def test_photo_scene_without_ground_truth_is_rejected(tmp_path):
    scene = tmp_path / "src" / "bread"
    make_scene(scene)
    (scene / "mesh.obj").unlink()
    cfg = load_domain("food", STAGES, (), str(tmp_path / "src"))
    r = Runner(cfg, tmp_path / "out", options=RunOptions(workers=0, quiet=True))
    r.run(["ingest"])
    row = next(iter(r.current_rows("ingest").values()))
    assert (row["status"], row["reason"]) == ("rejected", "no_ground_truth_mesh")


def test_without_pycolmap_scenes_lacking_cameras_stay_pending(tmp_path, monkeypatch):
    from stages import sfm
    from stages.base import Unavailable

    def missing():
        raise Unavailable(f"sfm stage needs pycolmap (No module named 'pycolmap'): {sfm.INSTALL}")

    monkeypatch.setattr(sfm, "_require", missing)
    make_scene(tmp_path / "src" / "with_cameras")
    make_scene(tmp_path / "src" / "without", with_cameras=False)
    r = run(tmp_path / "src", tmp_path / "out", "reconstruct.n_min=5000")
    assert "pycolmap" in r.skipped["sfm"] and "1 of 2 assets" in r.skipped["sfm"]
    ids = {row["source_path"]: a for a, row in r.current_rows("ingest").items()}
    assert set(r.current_rows("sfm")) == {ids["with_cameras"]}  # the other has no row: pending
    assert r.current_rows("reconstruct")[ids["with_cameras"]]["status"] == "ok"


#: Row columns that say what a stage decided and wrote (not when or how long): equal in both layouts.
DECIDED = ("asset_id", "status", "reason", "key", "artifacts")
#: The scene whose cameras COLMAP recovers: photos, and SIFT features per photo (400x300: a quarter of the
#: default keeps matching fast, as in tests/test_sfm_captures.py).
SFM_VIEWS = 20
SFM_FEATURES = 2048


@pytest.mark.long  # about 20 s; the other photo tests run in the default (packed) layout
def test_food_photo_stages_in_the_default_packed_layout_read_back_as_the_files_layout(tmp_path):
    """The food domain run in the default layout (packed) and with ``artifacts.layout = files`` pinned, on the
    same two photo scenes (one with user cameras, one whose cameras COLMAP recovers; both with user masks): the
    same rows; one pack per asset for every stage that writes artifacts (ingest's scene copy, sfm's cameras,
    render's adopted views, reconstruct's cloud), folders in the files run; every artifact the rows and the
    views table name reads back (through the store) with the files layout's bytes; validate is clean and a
    trainer's samples are the same. (Segment writes nothing for user masks: its model-made masks in packed
    layout are read in tests/test_segment.py.)"""
    pytest.importorskip("pycolmap")
    import sfm_scenes
    from helpers import layout_of

    from manifests import store
    from manifests.trainer import load_sample
    from pipeline.export import build
    from pipeline.report import validate

    make_scene(tmp_path / "src" / "pasta")
    sfm_scenes.photograph(tmp_path / "src" / "phone", views=SFM_VIEWS, with_mesh=True)
    # one COLMAP thread: the two runs then recover the same cameras to the bit (two threads do not)
    sets = ("reconstruct.n_min=5000", f"sfm.max_features={SFM_FEATURES}", "sfm.threads=1")
    files = run(tmp_path / "src", tmp_path / "files", *sets, "artifacts.layout=files")
    packed = run(tmp_path / "src", tmp_path / "packed", *sets)  # the default
    sfm_rows = packed.current_rows("sfm")
    assert {(r["status"], r["camera_source"]) for r in sfm_rows.values()} == {("ok", "user"), ("ok", "sfm")}, sfm_rows
    wrote = set()
    for st in packed.stages:
        rf, rp = files.current_rows(st.name), packed.current_rows(st.name)
        assert {a: tuple(map(str, (r[c] for c in DECIDED))) for a, r in rp.items()} == {
            a: tuple(map(str, (r[c] for c in DECIDED))) for a, r in rf.items()
        }, st.name
        for a, row in rp.items():
            if not row["artifacts"]:
                continue
            wrote.add(st.name)
            assert layout_of(packed.asset_dir(st.name, a)) == "packed", st.name
            assert layout_of(files.asset_dir(st.name, a)) == "files", st.name
            for path in row["artifacts"]:
                assert store.read_bytes(packed.root / path) == (files.root / path).read_bytes(), path
    assert {"ingest", "sfm", "render", "reconstruct"} <= wrote, wrote  # so each was read back
    assert {r["mask_source"] for r in packed.current_rows("segment").values()} == {"user"}
    views = packed.table_rows("render", "views")
    assert len(views) == VIEWS + SFM_VIEWS
    for v in views:
        for col in ("image", "mask"):
            assert store.read_bytes(packed.root / v[col]) == (files.root / v[col]).read_bytes()
        assert art.read_mask(packed.root / v["mask"]).any()
    assert validate(packed) == [] and validate(files) == []
    key = lambda x: (x["asset_id"], x["sample"])  # noqa: E731
    tf, tp = (sorted(build(r, r.domain.export).to_pylist(), key=key) for r in (files, packed))
    assert len(tf) == len(tp) > 0
    for row_f, row_p in zip(tf, tp, strict=True):
        sf = load_sample(files.root, row_f, images=True, masks=True)
        sp = load_sample(packed.root, row_p, images=True, masks=True)
        for k in ("points", "images", "masks", "K", "c2w"):
            assert np.array_equal(sf[k], sp[k]), k
