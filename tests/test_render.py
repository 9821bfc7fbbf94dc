"""Render: cameras proven against the mask and depth, textures, presets, determinism, flags."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from helpers import open_image
from PIL import Image, ImageDraw

from pipeline.config import load_domain
from pipeline.registry import STAGES
from pipeline.runner import Runner, RunOptions
from stages import artifacts as art
from stages import render
from stages.geometry import cameras

#: Acceptance numbers of the render issue.
MASK_IOU_MIN = 0.98
DEPTH_MEDIAN_MAX = 0.002  # normalized units
VIEWS = 4


def run_domain(tmp_path, source=None, overrides=(), domain="generic", stages_upto="render"):
    names = [s.name for s in STAGES]
    # sources below link to ../shared/meshes: following those links is opted into
    cfg = load_domain(
        domain, STAGES, ("ingest.follow_symlinks=true", *overrides), None if source is None else str(source)
    )
    r = Runner(cfg, tmp_path / "out", options=RunOptions(workers=0, quiet=True))
    r.run(names[: names.index(stages_upto) + 1])
    return r


def views_by_asset(r: Runner) -> dict:
    out = {}
    for v in r.table_rows("render", "views"):
        out.setdefault(v["asset_id"], []).append(v)
    return out


def normalized_mesh(r: Runner, asset_id: str) -> trimesh.Trimesh:
    """The ingest mesh in the normalized frame (what the render shows)."""

    norm = r.current_rows("normalize")[asset_id]
    v, f = art.read_mesh(r.root / f"artifacts/ingest/{asset_id}/mesh.npz")
    return trimesh.Trimesh((v - np.asarray(norm["center"])) * norm["scale"], f, process=False)


#: Supersampling of the reference rasterizer: PIL fills every pixel a polygon
#: touches, a dilation of up to a pixel that shrinks to 1/SS at SS x SS.
SS = 8


def raster_mask(mesh: trimesh.Trimesh, K, c2w, w, h) -> np.ndarray:
    """Independent mask: project the vertices with K and c2w, fill the triangles.

    Pixel centers sit at integer coordinates (OpenCV); a pixel is in the
    mask when most of its SS x SS sub-pixels are covered.
    """
    uv, _ = cameras.project(mesh.vertices, K, c2w)
    img = Image.new("L", (w * SS, h * SS), 0)
    draw = ImageDraw.Draw(img)
    for tri in (uv[mesh.faces] + 0.5) * SS - 0.5:
        draw.polygon([tuple(p) for p in tri], fill=255)
    sub = np.asarray(img, np.float32).reshape(h, SS, w, SS).mean(axis=(1, 3))
    return sub >= 127.5


def check_cameras(r: Runner, tmp_path) -> list[float]:
    ious = []
    for asset_id, views in views_by_asset(r).items():
        mesh = normalized_mesh(r, asset_id)
        for v in views:
            K, c2w = np.array(v["K"]).reshape(3, 3), np.array(v["c2w"]).reshape(4, 4)
            mask = art.read_mask(r.root / v["mask"])
            ref = raster_mask(mesh, K, c2w, v["width"], v["height"])
            iou = (mask & ref).sum() / (mask | ref).sum()
            ious.append(iou)
            assert iou >= MASK_IOU_MIN, (asset_id, v["view"], iou)
            depth = art.read_depth(r.root / v["depth"])
            assert ((depth > 0) == mask).all()
            pts = cameras.backproject(depth, K, c2w)
            _, dist, _ = trimesh.proximity.closest_point(mesh, pts[:: max(1, len(pts) // 3000)])
            assert np.median(dist) <= DEPTH_MEDIAN_MAX, (asset_id, v["view"], np.median(dist))
            R = c2w[:3, :3]
            assert np.allclose(R.T @ R, np.eye(3), atol=1e-9)
            assert np.allclose(trimesh.transformations.quaternion_matrix(v["quaternion"])[:3, :3], R, atol=1e-9)
    return ious


def test_cameras_match_mask_and_depth_on_primitives(tmp_path):
    # 4 of the 7 shapes (sphere, box, cylinder, capsule): the cameras do not depend on the shape
    r = run_domain(tmp_path, domain="primitives", overrides=("ingest.count=4", f"render.views={VIEWS}"))
    assert r.results["render"].counts["ok"] == 4
    assert len(check_cameras(r, tmp_path)) == 4 * VIEWS


@pytest.mark.long  # 15 s; the same check on primitives stays in the default suite
def test_cameras_match_mask_and_depth_on_shared_meshes(shared_meshes, tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for rel in (
        "generic/ods_penguin.obj",
        "generic/tri_Duck.glb",
        "human/ods_human_man_smpl.obj",
        "coral/rc_coral.stl",
    ):
        (src / Path(rel).name).symlink_to(shared_meshes / rel)
    r = run_domain(tmp_path, src, (f"render.views={VIEWS}",))
    assert r.results["render"].counts["ok"] == 4
    check_cameras(r, tmp_path)


def test_textures_and_materials(shared_meshes, tmp_path):
    src = tmp_path / "src"
    (src / "banana").mkdir(parents=True)
    for f in (shared_meshes / "food" / "ycb_banana").iterdir():
        (src / "banana" / f.name).symlink_to(f)
    (src / "Duck.glb").symlink_to(shared_meshes / "generic" / "tri_Duck.glb")
    (src / "penguin.obj").symlink_to(shared_meshes / "generic" / "ods_penguin.obj")
    sphere = trimesh.creation.icosphere(3)
    sphere.visual.vertex_colors = np.tile([200, 30, 30, 255], (len(sphere.vertices), 1))
    sphere.export(src / "red.ply")
    r = run_domain(tmp_path, src, ("render.views=2",))
    ing = {a: row["source_path"] for a, row in r.current_rows("ingest").items()}
    rows = {ing[a]: row for a, row in r.current_rows("render").items()}
    assert rows["Duck.glb"]["material"] == "image"
    assert rows["banana/textured_simple_reoriented.obj"]["material"] == "image"
    assert rows["red.ply"]["material"] == "vertex_color"
    assert rows["penguin.obj"]["material"] == "neutral"
    views = views_by_asset(r)

    def mean_rgb(name):
        a = next(k for k, v in ing.items() if v == name)
        v = views[a][0]
        rgb = art.read_image(r.root / v["image"]).astype(float)
        return rgb[art.read_mask(r.root / v["mask"])].mean(axis=0)

    red, duck, banana, grey = (
        mean_rgb(n) for n in ("red.ply", "Duck.glb", "banana/textured_simple_reoriented.obj", "penguin.obj")
    )
    assert red[0] > 2 * red[1] and red[0] > 2 * red[2]  # vertex colours reach the image
    assert duck[2] < 0.6 * duck[0] and banana[2] < 0.6 * banana[0]  # yellow textures, not grey
    assert abs(grey[0] - grey[2]) < 10  # neutral material is grey


def test_presets_set_resolution_and_views(tmp_path):
    gen = load_domain("generic", STAGES).stages["render"]
    assert (gen.width, gen.height, gen.views, gen.fov_range) == (682, 512, 40, (24.0, 28.0))
    cor = load_domain("generic", STAGES, ("render.preset=corals",)).stages["render"]
    assert (cor.width, cor.height, cor.fov_range, cor.lights_range) == (1024, 768, (22.0, 40.0), (32, 32))
    hum = load_domain("generic", STAGES, ("render.preset=human",)).stages["render"]
    assert hum.ambient_range == (0.22, 0.33)
    # explicit keys win over the preset
    mixed = load_domain("generic", STAGES, ("render.preset=corals", "render.width=100")).stages["render"]
    assert (mixed.width, mixed.height) == (100, 768)
    r = run_domain(
        tmp_path, domain="primitives", overrides=("ingest.count=1", "render.preset=corals", "render.views=3")
    )
    views = r.table_rows("render", "views")
    assert len(views) == 3 and {(v["width"], v["height"]) for v in views} == {(1024, 768)}
    img = open_image(r.root / views[0]["image"])
    assert img.size == (1024, 768)
    assert any(v["shift_px"] != [0, 0] for v in views)
    check_cameras(r, tmp_path)  # the image shift is in K


def test_camera_sampling_is_area_uniform_and_in_range():
    cfg = render.RenderConfig(views=20000)
    cams = render.sample_cameras(cfg, np.random.default_rng(0))
    el = np.array([c["elevation_deg"] for c in cams])
    d = np.array([c["distance"] for c in cams])
    assert np.abs(el).max() < 84.0
    # area-uniform: sin(elevation) is uniform, so |el| > 30 deg holds ~ 1 - sin(30)/sin(84) of views
    share = (np.abs(el) > 30).mean()
    assert share == pytest.approx(1 - 0.5 / np.sin(np.radians(84)), abs=0.02)
    assert d.min() >= 3.0 and d.max() <= 3.7 and np.median(d) < 3.35  # biased toward closer views
    assert all(np.abs(c["jitter"]).max() <= 0.03 for c in cams)


def test_renders_are_reproducible(tmp_path):
    a = run_domain(tmp_path / "a", domain="primitives", overrides=("ingest.count=2", "render.views=3"))
    b = run_domain(tmp_path / "b", domain="primitives", overrides=("ingest.count=2", "render.views=3"))
    va = sorted(a.table_rows("render", "views"), key=lambda v: (v["asset_id"], v["view"]))
    vb = sorted(b.table_rows("render", "views"), key=lambda v: (v["asset_id"], v["view"]))
    assert [v["c2w"] for v in va] == [v["c2w"] for v in vb]
    for x, y in zip(va, vb, strict=False):
        assert np.array_equal(art.read_image(a.root / x["image"]), art.read_image(b.root / y["image"]))
    # a changed render setting re-keys the stage
    c = run_domain(
        tmp_path / "a",
        domain="primitives",
        overrides=("ingest.count=2", "render.views=3", "render.fov_range=[30.0, 31.0]"),
    )
    assert c.results["render"].counts["ok"] == 2 and c.results["metrics"].skipped == 2


def test_clipped_views_are_flagged_and_rejected(tmp_path):
    r = run_domain(
        tmp_path,
        domain="primitives",
        overrides=("ingest.count=1", "render.views=3", "render.distance_range=[0.9, 0.9]"),
    )
    row = next(iter(r.current_rows("render").values()))
    assert (row["status"], row["reason"]) == ("rejected", "bad_views")
    assert row["views_clipped"] == 3
    flags = render.view_flags(np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4), bool), 0.01)
    assert flags["empty"] and flags["black"] and not flags["clipped"]


def test_preflight_reports_a_missing_backend_and_remembers_only_a_pass(monkeypatch):
    from stages.base import Unavailable
    from stages.render import renderer

    children = []
    real = renderer._selftest_in_child
    monkeypatch.setattr(renderer, "_selftest_in_child", lambda: children.append(1) or real())
    monkeypatch.setattr(renderer, "_passed", {})
    assert render.preflight(render.RenderConfig())["backend"].startswith("vtk")
    assert render.preflight(render.RenderConfig())["backend"].startswith("vtk")
    assert len(children) == 1  # a pass is remembered for this process and its GL environment
    with monkeypatch.context() as m:  # a backend that cannot work here (no X display)
        m.setenv("VTK_DEFAULT_OPENGL_WINDOW", "vtkXOpenGLRenderWindow")
        m.delenv("DISPLAY", raising=False)
        for tries in (2, 3):  # a failure is never remembered
            with pytest.raises(Unavailable, match="apt-get install"):
                render.preflight(render.RenderConfig())
            assert len(children) == tries
    assert render.preflight(render.RenderConfig())["backend"].startswith("vtk")
    assert len(children) == 3


#: Exposure: a halved light scale halves every unclipped pixel within this many 8-bit levels.
LINEAR_LSB_TOL = 1.0
#: ``auto`` keeps a view's saturated share below this (the 99th percentile of luminance is below 1).
AUTO_SAT_MAX = 0.01


def _sphere_pieces(color):
    s = trimesh.creation.icosphere(4, radius=0.5)
    mat = {"kind": "color", "color": color}
    return [(np.asarray(s.vertices), np.asarray(s.faces), mat, np.asarray(s.vertex_normals))]


def test_exposure_scale_is_linear_in_the_lights():
    from stages.render import exposure

    cfg = render.RenderConfig(views=2, width=96, height=72)
    rng = np.random.default_rng(3)
    cams, light = render.sample_cameras(cfg, rng), render.sample_lighting(cfg, rng)
    pieces = _sphere_pieces((0.3, 0.2, 0.1))  # dark: nothing clips at the paper's lights
    imgs = {}
    for k in (1.0, 0.5):
        r = render.Renderer(pieces, exposure.scaled(light, k), cfg.width, cfg.height)
        imgs[k] = [r.render(c) for c in cams]
        r.close()
    for (full, mask, _), (half, mask2, _) in zip(imgs[1.0], imgs[0.5], strict=False):
        assert np.array_equal(mask, mask2) and full[mask].max() < 255
        err = np.abs(full[mask].astype(float) / 2 - half[mask].astype(float))
        assert err.max() <= LINEAR_LSB_TOL + 0.5  # rounding of each image
    scaled = exposure.scaled(light, 0.5)
    assert scaled["ambient"] == light["ambient"] / 2 and scaled["intensity"][0] == light["intensity"][0] / 2
    assert scaled["specular"] == light["specular"] and scaled["diffuse"] == light["diffuse"]


def test_auto_exposure_stops_clipping_and_keeps_unclipped_assets(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for name, rgb in (("white", (255, 255, 255)), ("dark", (40, 30, 20))):
        sphere = trimesh.creation.icosphere(3)
        sphere.visual.vertex_colors = np.tile([*rgb, 255], (len(sphere.vertices), 1))
        sphere.export(src / f"{name}.ply")
    common = ("render.preset=corals", "render.views=3", "render.width=160", "render.height=120")
    runs = {mode: run_domain(tmp_path / mode, src, (*common, f"render.exposure={mode}")) for mode in ("paper", "auto")}
    got = {}
    for mode, r in runs.items():
        ing = {a: row["source_path"] for a, row in r.current_rows("ingest").items()}
        rows = {ing[a]: row for a, row in r.current_rows("render").items()}
        views = {ing[a]: vs for a, vs in views_by_asset(r).items()}
        got[mode] = (rows, views, r)
    paper, auto = got["paper"][0], got["auto"][0]
    # the paper's coral lights blow a white sphere out; auto scales them down, records it, and it no longer clips
    assert paper["white.ply"]["views_saturated"] == 3 and paper["white.ply"]["exposure_scale"] == 1.0
    assert paper["white.ply"]["exposure"] == "paper" and paper["white.ply"]["exposure_p99"] is None
    w = auto["white.ply"]
    assert w["exposure"] == "auto" and w["exposure_scale"] < 0.5 and w["exposure_p99"] > 1.0
    assert w["views_saturated"] == 0
    assert all(v["exposure_scale"] == w["exposure_scale"] for v in got["auto"][1]["white.ply"])
    assert all(v["saturated_share"] < AUTO_SAT_MAX for v in got["auto"][1]["white.ply"])
    # a dark asset the paper's lights do not clip keeps them exactly: the same pixels
    d = auto["dark.ply"]
    assert d["exposure_scale"] == 1.0 and d["exposure_p99"] < exposure_target()
    for va, vp in zip(got["auto"][1]["dark.ply"], got["paper"][1]["dark.ply"], strict=False):
        a = art.read_image(got["auto"][2].root / va["image"])
        p = art.read_image(got["paper"][2].root / vp["image"])
        assert np.array_equal(a, p)


def exposure_target() -> float:
    from stages.render import exposure

    return exposure.AUTO_P99_TARGET


@pytest.mark.long
def test_headless_render_rows_carry_no_display_noise(tmp_path, monkeypatch):
    # without a display VTK would try X first and print "bad X server connection" into every row's warnings
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("VTK_DEFAULT_OPENGL_WINDOW", raising=False)
    cfg = load_domain("primitives", STAGES, ("ingest.count=1", "render.views=2"))
    r = Runner(cfg, tmp_path / "out", options=RunOptions(workers=1, quiet=True))
    names = [s.name for s in STAGES]
    r.run(names[: names.index("render") + 1])
    (row,) = r.current_rows("render").values()
    assert row["status"] == "ok", row
    assert not any("X server" in w for w in row["warnings"] or []), row["warnings"]
