"""Every file under the source is a row, part of a row, or a counted skip (the census); FBX, Collada, USDZ,
.blend and 3DS are converted to GLB in the worker and match the GLB they were made from."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from formats_kit import make
from helpers import runner

from pipeline.report import census_line
from stages import convert
from stages.base import StageFailure
from stages.sources import scan_folder
from stages.sources.census import CENSUS_FILE, Census

#: Bounding boxes of a converted file and its GLB agree to this (GLB units: metres; float32 on the way).
BBOX_TOL = 1e-4
DUCK = "generic/tri_Duck.glb"
DUCK_FACES = 4212
HAS_BLENDER = convert.converter_for(".fbx") is not None and convert.converter_for(".fbx")[0].name == "blender"
HAS_ASSIMP = convert.converter_for(".3ds") is not None
INSTALL = {c.name: c.install for c in convert.CONVERTERS}
needs_blender = pytest.mark.skipif(not HAS_BLENDER, reason=f"no Blender module here: {INSTALL['blender']}")
needs_assimp = pytest.mark.skipif(not HAS_ASSIMP, reason=f"no assimp here: {INSTALL['assimp']}")


def _shared() -> Path:
    """../shared/meshes (conftest), or VOLSURF_SHARED_MESHES where a worktree sits elsewhere."""
    from conftest import SHARED_MESHES

    return SHARED_MESHES if SHARED_MESHES.is_dir() else Path(os.environ.get("VOLSURF_SHARED_MESHES", "/nonexistent"))


@pytest.fixture
def shared_meshes() -> Path:
    if not _shared().is_dir():
        pytest.skip("../shared/meshes not present (tests with real third-party meshes skip)")
    return _shared()


def preset(tmp: Path, src: Path, ingest: str = "") -> Path:
    tmp.mkdir(parents=True, exist_ok=True)
    p = tmp / "formats.toml"
    p.write_text(f'name = "formats"\nsource = "{src}"\nseed = 1\n[ingest]\n{ingest}\n')
    return p


def ingest(tmp: Path, src: Path, ingest_cfg: str = "", workers: int = 2):
    r = runner(preset(tmp, src, ingest_cfg), tmp / "out", workers=workers)
    r.run_stage("ingest")
    return r, {row["source_path"]: row for row in r.current_rows("ingest").values()}


def duck_rows(rows: dict) -> dict:
    return {k: v for k, v in rows.items() if k.startswith("duck.")}


# ------------------------------------------------------------------ census
def test_every_entry_is_a_row_part_of_one_or_a_counted_skip(tmp_path, shared_meshes, monkeypatch):
    from stages.sources import folder

    monkeypatch.setattr(folder, "MAX_DEPTH", 256)  # the real bound (2048) is past any openable path
    s = tmp_path / "src"
    (s / "kit").mkdir(parents=True)
    (s / "duck.glb").write_bytes((shared_meshes / DUCK).read_bytes())
    (s / "kit" / "shape.obj").write_text("mtllib shape.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (s / "kit" / "shape.mtl").write_text("newmtl m\nmap_Kd tex.png\n")
    (s / "kit" / "tex.png").write_bytes(b"\x89PNG fake")
    (s / "kit" / "copy.obj").write_text((s / "kit" / "shape.obj").read_text())  # a duplicate of shape.obj
    (s / "README.md").write_text("about\n")
    (s / "LICENSE").write_text("CC0\n")
    (s / "notes.txt").write_text("notes\n")
    (s / "meta.json").write_text("{}\n")
    (s / ".DS_Store").write_bytes(b"\0")
    (s / "thumbnail.jpg").write_bytes(b"\xff\xd8 not used by any mesh")
    (s / "scene.max").write_bytes(b"max")
    (s / "model.xyz").write_bytes(b"1 2 3")
    (s / "noext").write_bytes(b"?")
    os.mkfifo(s / "pipe")
    sock = socket.socket(socket.AF_UNIX)
    sock.bind(str(s / "sock"))
    (s / "dangling.obj").symlink_to(s / "missing.obj")
    (s / "looplink").symlink_to("looplink")
    (s / "dirlink").symlink_to(s / "kit")  # a folder link, not followed
    deep = s / "deep"
    for _ in range(257):
        deep = deep / "d"
    deep.mkdir(parents=True)
    (deep / "lost.obj").write_text("v 0 0 0\n")
    census = Census()
    try:
        items = scan_folder(s, census=census)
    finally:
        sock.close()
    c = census.counts
    assert c["read"] == 2 and c["duplicate"] == 1 and c["sidecar"] == 2  # shape.mtl, tex.png
    assert c["unsupported"] == 3  # scene.max, model.xyz, noext
    assert (c["ignored:docs"], c["ignored:metadata"], c["ignored:hidden"], c["ignored:image"]) == (3, 1, 1, 1)
    assert (c["skipped:fifo"], c["skipped:socket"], c["skipped:folder_symlink"]) == (1, 1, 1)
    assert c["skipped:broken_symlink"] == 1 and c["skipped:symlink_loop"] == 1 and c["skipped:too_deep"] == 1
    # every entry that is not a folder counted once, and the folder below the depth limit once
    top = [e for e in os.scandir(s) if not e.is_dir(follow_symlinks=False)]
    walked = len(top) + len(os.listdir(s / "kit")) + 1
    assert census.total == walked, census.to_dict()
    unsupported = {i.columns["source_path"]: i.spec["unsupported"] for i in items if "unsupported" in i.spec}
    assert set(unsupported) == {"scene.max", "model.xyz", "noext"}
    assert "3ds Max" in unsupported["scene.max"] and "(no suffix)" in unsupported["noext"]


def test_rows_for_unsupported_formats_and_the_census_in_status(tmp_path, shared_meshes):
    s = tmp_path / "src"
    s.mkdir()
    (s / "duck.glb").write_bytes((shared_meshes / DUCK).read_bytes())
    (s / "scene.max").write_bytes(b"max")
    (s / "notes.txt").write_text("hi\n")
    os.mkfifo(s / "pipe")
    r, rows = ingest(tmp_path, s, workers=0)
    assert rows["duck.glb"]["status"] == "ok"
    row = rows["scene.max"]
    assert (row["status"], row["reason"], row["format"]) == ("rejected", "unsupported_format", "max")
    recorded = r.read_census()
    assert recorded["counts"] == {"read": 1, "unsupported": 1, "ignored:docs": 1, "skipped:fifo": 1}
    assert (r.root / CENSUS_FILE).is_file()
    line = census_line(r)
    assert "1 read, 1 unsupported" in line and "fifo 1" in line and "docs 1" in line
    cli = [sys.executable, "-c", "from pipeline.cli import main; main()"]
    out = subprocess.run(
        [*cli, "status", "--out", str(tmp_path / "out"), "-d", str(preset(tmp_path, s))],
        capture_output=True,
        text=True,
        env={**os.environ, "COLUMNS": "250"},
        timeout=120,
    )
    assert "source census: 4 entries; rows: 1 read, 1 unsupported" in out.stdout, out.stdout + out.stderr
    from pipeline.card import write_card
    from pipeline.config import load_domain
    from pipeline.dataset import Dataset
    from pipeline.registry import STAGES
    from pipeline.report import status

    full = Dataset(load_domain(str(preset(tmp_path, s)), STAGES), tmp_path / "out", STAGES)  # the card's stages
    card = write_card(full, status(full))
    assert "Source census: 4 entries; rows: 1 read, 1 unsupported" in (card / "card.md").read_text()


def test_a_convertible_file_without_its_converter_says_what_to_install(tmp_path, monkeypatch):
    s = tmp_path / "src"
    s.mkdir()
    (s / "a.fbx").write_bytes(b"Kaydara FBX Binary  \0")
    monkeypatch.setattr(convert, "converter_for", lambda suffix: None)  # a machine without Blender or Assimp
    census = Census()
    (item,) = scan_folder(s, census=census)
    assert census.counts == {"unsupported": 1}
    assert "pip install 'volsurf[formats]'" in item.spec["unsupported"]


# ---------------------------------------------------------------- fidelity
@pytest.fixture(scope="module")
def kit(tmp_path_factory):
    """The duck as GLB and as FBX (embedded texture), Collada (external PNG), USDZ, .blend (packed), 3DS."""
    if not (HAS_BLENDER or HAS_ASSIMP):
        pytest.skip("no converter here")
    SHARED_MESHES = _shared()
    if not SHARED_MESHES.is_dir():
        pytest.skip("../shared/meshes not present")
    s = tmp_path_factory.mktemp("kit") / "src"
    s.mkdir()
    glb = s / "duck.glb"
    glb.write_bytes((SHARED_MESHES / DUCK).read_bytes())
    outs = [s / f"duck.{e}" for e in ("fbx", "dae", "usdz", "blend")] if HAS_BLENDER else []
    make(glb, outs + ([s / "duck.3ds"] if HAS_ASSIMP else []))
    return s


def test_converted_formats_match_their_glb(kit, tmp_path):
    """The issue's mixed folder: GLB, OBJ, FBX, DAE (+ its PNG), USDZ, .blend, 3DS, a .txt and a .max."""
    s = tmp_path / "mixed"
    s.mkdir()
    for f in kit.iterdir():
        (s / f.name).write_bytes(f.read_bytes())
    (s / "tri.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (s / "notes.txt").write_text("hi\n")
    (s / "scene.max").write_bytes(b"max")
    r, rows = ingest(tmp_path, s)
    census = r.read_census()
    assert census["entries"] == len(os.listdir(s))  # one row, part of a row, or a counted skip each
    converted = sum(1 for f in os.listdir(s) if f.endswith((".fbx", ".dae", ".usdz", ".blend", ".3ds")))
    assert census["counts"] == {
        "read": 2,
        "converted": converted,
        "unsupported": 1,
        "ignored:docs": 1,
        **({"sidecar": 1} if HAS_BLENDER else {}),  # the Collada's external Image_0.png
    }
    assert set(rows) == {f for f in os.listdir(s) if not f.endswith((".txt", ".png"))}
    assert rows["scene.max"]["reason"] == "unsupported_format" and rows["tri.obj"]["status"] == "ok"
    ref = rows["duck.glb"]
    assert ref["status"] == "ok" and ref["faces"] == DUCK_FACES
    for name, row in duck_rows(rows).items():
        if name == "duck.glb" or name.endswith(".png"):
            continue
        assert row["status"] == "ok", (name, row["reason"], row["error"])
        assert row["faces"] == DUCK_FACES, name
        assert row["up_axis"] == "y" and row["converted_from"] == name.rsplit(".", 1)[1]
        np.testing.assert_allclose(row["bbox_min"], ref["bbox_min"], atol=BBOX_TOL, err_msg=name)
        np.testing.assert_allclose(row["bbox_max"], ref["bbox_max"], atol=BBOX_TOL, err_msg=name)
        assert row["source_file"] == f"{name}{convert.CONVERTED_SUFFIX}"
        kept = sorted(a.split("/", 4)[-1] for a in row["artifacts"])
        assert name in kept and row["source_file"] in kept, kept
        if name != "duck.3ds":  # Assimp's 3DS writer drops the image; the other files keep it
            assert row["has_texture"], name
        want = "assimp" if name.endswith((".3ds", ".dae")) and HAS_ASSIMP else "blender"
        assert row["converter"].split()[0] == want, (name, row["converter"])


@needs_blender
def test_a_blend_never_runs_its_scripts(tmp_path, shared_meshes):
    SHARED_MESHES = shared_meshes
    s = tmp_path / "src"
    s.mkdir()
    marker = tmp_path / "ran"
    make(SHARED_MESHES / DUCK, [s / "evil.blend"], f"--script={marker}")
    # the file is live: Blender with scripts allowed runs it
    code = f"import bpy; bpy.ops.wm.open_mainfile(filepath={str(s / 'evil.blend')!r}, use_scripts=True)"
    subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=120, check=True)
    assert marker.read_text() == "ran"
    marker.unlink()
    _, rows = ingest(tmp_path, s, workers=0)
    row = rows["evil.blend"]
    assert row["status"] == "ok" and row["faces"] == DUCK_FACES
    assert not marker.exists()
    assert any("auto-exec off" in w for w in row["warnings"]), row["warnings"]


@needs_blender
def test_fbx_texture_paths_outside_the_root_are_not_read(tmp_path, shared_meshes):
    SHARED_MESHES = shared_meshes
    s, outside = tmp_path / "src", tmp_path / "outside"
    s.mkdir()
    outside.mkdir()
    make(SHARED_MESHES / DUCK, [s / "abs.fbx"], f"--absolute-textures={outside}")
    assert list(outside.glob("*.png")) and str(outside).encode() in (s / "abs.fbx").read_bytes()
    _, rows = ingest(tmp_path, s, workers=0)
    row = rows["abs.fbx"]
    assert row["status"] == "ok" and row["faces"] == DUCK_FACES
    assert row["has_texture"] is False  # the image outside was never embedded
    assert any("outside the source root" in w for w in row["warnings"]), row["warnings"]
    # the same FBX with its image inside the root keeps its texture
    for png in outside.glob("*.png"):
        (s / png.name).write_bytes(png.read_bytes())
    _, rows = ingest(tmp_path / "again", s, workers=0)
    assert rows["abs.fbx"]["has_texture"] is True, rows["abs.fbx"]["warnings"]


@needs_blender
def test_broken_hung_and_greedy_conversions_are_rows(kit, tmp_path):
    s = tmp_path / "src"
    s.mkdir()
    data = (kit / "duck.fbx").read_bytes()
    (s / "truncated.fbx").write_bytes(data[: len(data) // 3])
    (s / "garbage.dae").write_bytes(b"<?xml version='1.0'?><COLLADA><library_geometries>")
    _, rows = ingest(tmp_path, s)
    for name in ("truncated.fbx", "garbage.dae"):
        assert rows[name]["status"] == "failed" and rows[name]["reason"] in ("convert_failed", "unreadable"), rows[name]
        assert rows[name]["error"], name
    # a conversion past its clock, and one past its memory cap
    s2 = tmp_path / "src2"
    s2.mkdir()
    (s2 / "duck.fbx").write_bytes(data)
    _, rows = ingest(tmp_path / "t", s2, "convert_timeout_s = 0.3")
    assert (rows["duck.fbx"]["status"], rows["duck.fbx"]["reason"]) == ("failed", "convert_timeout")
    _, rows = ingest(tmp_path / "m", s2, "convert_memory_mb = 40")
    assert (rows["duck.fbx"]["status"], rows["duck.fbx"]["reason"]) == ("failed", "convert_failed")
    assert "out of memory: ingest.convert_memory_mb=40" in rows["duck.fbx"]["error"]


def _child(code: str) -> convert.Converter:
    """A converter whose child process runs ``code`` (the real capped child of :func:`convert.convert`)."""
    return convert.Converter(
        name="child",
        suffixes=(".x",),
        requires=(),
        executables=(),
        install="",
        version=lambda: "0",
        command=lambda src, dst, root: [sys.executable, "-c", code],
        report=lambda out: {"warnings": []},
    )


@pytest.mark.parametrize(
    "code, reason, says",
    [
        ("import ctypes; ctypes.string_at(0)", "convert_failed", "killed by signal 11"),
        ("import time, os; open('{tmp}/pid', 'w').write(str(os.getpid())); time.sleep(600)", "convert_timeout", "0.5"),
        ("b = bytearray(8 << 30)", "convert_failed", "out of memory: ingest.convert_memory_mb=256"),
        ("print('no file written')", "convert_failed", "no output written"),
    ],
    ids=["crash", "hang", "bomb", "silent"],
)
def test_a_converter_crash_hang_or_bomb_is_a_failed_conversion(tmp_path, code, reason, says):
    (tmp_path / "a.x").write_bytes(b"x")
    with pytest.raises(StageFailure) as err:
        convert.convert(tmp_path, ["a.x"], _child(code.format(tmp=tmp_path)), timeout_s=0.5, memory_mb=256)
    assert err.value.reason == reason and says in err.value.message, err.value.message
    if (tmp_path / "pid").exists():  # the hung child is gone, not left running
        with pytest.raises(ProcessLookupError):
            os.kill(int((tmp_path / "pid").read_text()), 0)


@needs_assimp
@needs_blender
def test_assimp_output_embeds_only_images_inside_the_staging_folder(kit, tmp_path):
    import io

    import trimesh

    assimp = next(c for c in convert.CONVERTERS if c.name == "assimp")
    s = tmp_path / "src"
    s.mkdir()
    (s / "duck.dae").write_bytes((kit / "duck.dae").read_bytes())
    (s / "Image_0.png").write_bytes((kit / "Image_0.png").read_bytes())
    for files, textured in ((["duck.dae", "Image_0.png"], True), (["duck.dae"], False)):
        glb, _ = convert.convert(s, files, assimp, timeout_s=120, memory_mb=2048)
        scene = trimesh.load(io.BytesIO(glb), file_type="glb", force="scene", process=False)
        (mesh,) = scene.geometry.values()
        assert len(mesh.faces) == DUCK_FACES
        # the Collada names its image by absolute path; only the staged copy is ever embedded
        has = getattr(mesh.visual.material, "baseColorTexture", None) is not None
        assert has is textured, files
