"""Ingest: sources, asset ids, primitives, real meshes, rejections."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import trimesh
from helpers import glob_rows, runner

from stages import artifacts as art
from stages.generators import primitives
from stages.sources import scan_folder

#: Tessellated primitives must match the analytic volume and area this well.
TESSELLATION_REL_TOL = 1e-3


def folder_preset(tmp_path, folder, extra=""):
    p = tmp_path / "folder.toml"
    p.write_text(f'name = "folder"\nsource = "{folder}"\nseed = 1\n{extra}')
    return p


def ingest_rows(tmp_path, folder, overrides=(), extra=""):
    r = runner(folder_preset(tmp_path, folder, extra), tmp_path / "out", overrides, workers=0)
    r.run(["ingest"])
    return r, {row["source_path"]: row for row in glob_rows(r.manifest_dir("ingest"))}


@pytest.mark.parametrize("index", range(len(primitives.SHAPES)))
def test_primitive_tessellation_matches_analytic(index):
    params = primitives.draw_params(42, index)
    mesh = primitives.build(params)
    vol, area = primitives.analytic(params)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume == pytest.approx(vol, rel=TESSELLATION_REL_TOL)
    assert mesh.area == pytest.approx(area, rel=TESSELLATION_REL_TOL)


def test_ellipsoid_area_against_numeric_integral():
    from scipy import integrate

    a, b, c = 2.0, 1.3, 0.6

    def integrand(phi, theta):  # |dr/dtheta x dr/dphi| of the parametrized ellipsoid
        st, ct, sp, cp = np.sin(theta), np.cos(theta), np.sin(phi), np.cos(phi)
        return st * np.sqrt((b * c * st * cp) ** 2 + (a * c * st * sp) ** 2 + (a * b * ct) ** 2)

    numeric, _ = integrate.dblquad(integrand, 0, np.pi, 0, 2 * np.pi)
    assert primitives.ellipsoid_area(a, b, c) == pytest.approx(numeric, rel=1e-9)
    assert primitives.ellipsoid_area(1.0, 1.0, 1.0) == pytest.approx(4 * np.pi)


def test_primitives_domain_records_analytic_values(probe_preset, tmp_path):
    r = runner(probe_preset(count=7), tmp_path / "out", workers=0)
    r.run(["ingest"])
    rows = glob_rows(r.manifest_dir("ingest"))
    assert sorted(row["shape"] for row in rows) == sorted(primitives.SHAPES)
    for row in rows:
        v, f = art.read_mesh(r.root / row["artifacts"][0])
        mesh = trimesh.Trimesh(v, f, process=False)
        assert row["status"] == "ok" and row["bodies"] == 1 and row["faces"] == len(f)
        assert mesh.volume == pytest.approx(row["analytic_volume"], rel=TESSELLATION_REL_TOL)
        assert row["texture"] == "none" and row["has_texture"] is False


def test_generated_ids_are_stable_and_distinct(probe_preset, tmp_path):
    r1 = runner(probe_preset(count=7), tmp_path / "a", workers=0)
    r2 = runner(probe_preset(count=7), tmp_path / "b", workers=0)
    ids1 = [i.asset_id for i in r1.inputs("ingest")]
    assert ids1 == [i.asset_id for i in r2.inputs("ingest")]
    assert len(set(ids1)) == 7


def test_shared_meshes_one_row_per_file(shared_meshes, tmp_path):
    r, rows = ingest_rows(tmp_path, shared_meshes)
    files = sorted(
        p.relative_to(shared_meshes).as_posix()
        for p in shared_meshes.rglob("*")
        if p.suffix.lower() in (".obj", ".glb", ".gltf", ".ply", ".stl", ".off")
    )
    assert sorted(rows) == files
    for _path, row in rows.items():
        assert row["status"] in ("ok", "rejected", "failed")
        if row["status"] != "ok":
            assert row["reason"]
    assert (rows["generic/ajc_igea.ply"]["status"], rows["generic/ajc_igea.ply"]["reason"]) == ("rejected", "no_faces")
    assert rows["generic/tri_Duck.glb"]["has_texture"] is True
    assert rows["food/ycb_banana/textured_simple_reoriented.obj"]["has_texture"] is True
    # an OBJ whose texture file is missing gets trimesh's 2x2 placeholder: not textured
    assert rows["generic/ods_cube_no_bottom.obj"]["has_texture"] is False
    assert rows["generic/tri_soup.stl"]["bodies"] == 100
    banana = rows["food/ycb_banana/textured_simple_reoriented.obj"]
    names = sorted(a.split("/", 3)[3] for a in banana["artifacts"])
    assert names == [
        "mesh.npz",
        "source/texture_map.png",
        "source/textured_simple_reoriented.mtl",
        "source/textured_simple_reoriented.obj",
        "source_names.json",
        "source_sha256.json",
    ]
    assert banana["file_bytes"] > 4_000_000
    # the merged geometry keeps the source's area
    v, f = art.read_mesh(r.root / next(a for a in banana["artifacts"] if a.endswith("mesh.npz")))
    assert trimesh.Trimesh(v, f, process=False).area == pytest.approx(0.0216482, rel=1e-4)


def test_scene_transforms_are_applied(tmp_path):
    a = trimesh.creation.box(extents=[1, 1, 1])
    scene = trimesh.Scene()
    scene.add_geometry(a, node_name="a", transform=trimesh.transformations.translation_matrix([10, 0, 0]))
    scene.add_geometry(a.copy(), node_name="b", transform=trimesh.transformations.scale_matrix(2.0))
    src = tmp_path / "src"
    src.mkdir()
    scene.export(src / "two.glb")
    _r, rows = ingest_rows(tmp_path, src)
    row = rows["two.glb"]
    assert row["geometries"] == 2 and row["bodies"] == 2
    assert row["bbox_min"] == pytest.approx([-1, -1, -1]) and row["bbox_max"] == pytest.approx([10.5, 1, 1])


def test_identical_files_are_one_asset_and_sidecars_count(shared_meshes, tmp_path):
    src = tmp_path / "src"
    shutil.copytree(shared_meshes / "food" / "ycb_banana", src / "a")
    shutil.copytree(shared_meshes / "food" / "ycb_banana", src / "b")
    items = scan_folder(src)
    assert len(items) == 1 and items[0].duplicates == ["b/textured_simple_reoriented.obj"]
    # a different texture is a different asset, though the OBJ is the same
    (src / "b" / "texture_map.png").write_bytes(b"\x89PNG not the same")
    assert len({i.asset_id for i in scan_folder(src)}) == 2


def test_rejections_and_failures(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    (src / "corrupt.glb").write_bytes(b"glTF\x02\x00\x00\x00garbage that is not a glb")
    (src / "empty.obj").write_text("# nothing\n")
    (src / "nan.obj").write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n")
    (src / "line.obj").write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")
    trimesh.creation.icosphere(subdivisions=3).export(src / "big.stl")
    trimesh.creation.box().export(src / "ok.off")
    _, rows = ingest_rows(tmp_path, src, ["ingest.max_faces=500"])
    got = {k: (v["status"], v["reason"]) for k, v in rows.items()}
    assert got == {
        "corrupt.glb": ("failed", "unreadable"),
        "empty.obj": ("rejected", "empty"),
        "nan.obj": ("rejected", "non_finite"),
        "line.obj": ("rejected", "degenerate"),
        "big.stl": ("rejected", "too_large"),
        "ok.off": ("ok", None),
    }
    assert rows["corrupt.glb"]["error"]  # the parser's message is kept
    assert rows["big.stl"]["faces"] == 1280  # measurement kept on the rejected row


def test_missing_source_folder_is_a_clear_error(tmp_path):
    from stages.sources import SourceError

    r = runner(folder_preset(tmp_path, tmp_path / "nope"), tmp_path / "out", workers=0)
    with pytest.raises(SourceError, match="--source"):
        r.run(["ingest"])


def test_generated_ids_survive_last_bit_changes_in_the_draws():
    """A numpy release may draw a float a last bit apart; the asset id and the geometry must not follow."""
    from stages.generators import GENERATORS
    from stages.sources.items import stable_params

    for name in ("primitives", "corals"):
        gen = GENERATORS[name]
        for i in range(8):
            params = gen.draw_params(42, i, None)
            nudged = _nudge(params)
            assert nudged != params
            assert stable_params(nudged) == stable_params(params), (name, i)


def _nudge(value):
    import numpy as np

    if isinstance(value, float):
        return float(np.nextafter(value, np.inf))
    if isinstance(value, dict):
        return {k: _nudge(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_nudge(v) for v in value]
    return value
