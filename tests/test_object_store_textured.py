"""A textured source rendered from its ingest pack on a bucket (``--out s3://…``), against the local S3 server.

Render draws a textured source from ingest's kept ``source/`` copy (the file and its MTL and texture,
or the glTF with its images), which it takes out of the ingest pack into the task's scratch folder. On a
bucket that pack is read by ranges from the bucket. A ``generic`` run over a textured OBJ and a textured
GLB, built here, goes to a local folder and to a bucket; the rows of every stage up to render and every
pack member must be the same, and render must have drawn the textures (``material = image``).
"""

from __future__ import annotations

import io

import numpy as np
import pytest
from object_store import sets
from test_object_store import _members, _rows_of, _stable
from typer.testing import CliRunner

from manifests import remote
from pipeline.cli import app

cli = CliRunner()
#: Small renders: the comparison is of bytes, not of looks.
SETTINGS = ("render.views=2", "render.width=64", "render.height=48")
STAGES_UP_TO_RENDER = ("ingest", "watertight", "normalize", "metrics", "render")
#: How much more red or blue than green a pixel of the red and blue texture has (0-255); grey has none.
TINT = 40

#: A unit box as an OBJ with texture coordinates, each face the whole texture (outward, counter-clockwise).
CORNERS = [(x, y, z) for z in (-0.5, 0.5) for y in (-0.5, 0.5) for x in (-0.5, 0.5)]
QUADS = [(1, 3, 4, 2), (5, 6, 8, 7), (1, 2, 6, 5), (4, 3, 7, 8), (1, 5, 7, 3), (2, 4, 8, 6)]


def _texture() -> bytes:
    """A 32 x 32 PNG: red above, blue below (a texture whose colours the render must show)."""
    from PIL import Image

    img = np.zeros((32, 32, 3), np.uint8)
    img[:16] = (220, 20, 20)
    img[16:] = (20, 20, 220)
    out = io.BytesIO()
    Image.fromarray(img).save(out, format="PNG")
    return out.getvalue()


def _obj() -> bytes:
    lines = ["mtllib box.mtl", *(f"v {x} {y} {z}" for x, y, z in CORNERS)]
    lines += ["vt 0 0", "vt 1 0", "vt 1 1", "vt 0 1", "usemtl skin"]
    for a, b, c, d in QUADS:
        lines += [f"f {a}/1 {b}/2 {c}/3", f"f {a}/1 {c}/3 {d}/4"]
    return ("\n".join(lines) + "\n").encode()


def _glb() -> bytes:
    """A box as a GLB whose material has the texture as its base colour (trimesh's exporter)."""
    import trimesh
    from PIL import Image

    box = trimesh.creation.box(extents=(1.0, 1.5, 2.0))
    uv = (box.vertices[:, :2] - box.vertices[:, :2].min(0)) / np.ptp(box.vertices[:, :2], axis=0)
    box.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.open(io.BytesIO(_texture())))
    return box.export(file_type="glb")


def _source(folder) -> None:
    (folder / "obj").mkdir(parents=True)
    (folder / "obj" / "box.obj").write_bytes(_obj())
    (folder / "obj" / "box.mtl").write_bytes(b"newmtl skin\nKd 1 1 1\nmap_Kd skin.png\n")
    (folder / "obj" / "skin.png").write_bytes(_texture())
    (folder / "box.glb").write_bytes(_glb())


def _run(source, out: str) -> None:
    args = ["run", "--to", "render", "--domain", "generic", "--source", str(source), "--out", out]
    res = cli.invoke(app, [*args, "--workers", "0", *sets(SETTINGS)])
    assert res.exit_code == 0, res.output


@pytest.mark.long  # about 18 s of CPU (two generic runs up to render); 106 s at load 16
def test_a_textured_source_renders_from_its_pack_on_a_bucket_as_locally(bucket, tmp_path):
    src = tmp_path / "src"
    _source(src)
    local, url = tmp_path / "local", f"{bucket}/datasets"
    _run(src, str(local))
    _run(src, url)
    here, there = local / "generic", remote.ObjectPath(url) / "generic"

    render = {r["asset_id"]: r for r in _rows_of(there / "manifests" / "render")}
    ingest = {r["asset_id"]: r for r in _rows_of(there / "manifests" / "ingest")}
    assert sorted(r["source_path"] for r in ingest.values()) == ["box.glb", "obj/box.obj"]
    assert all(ingest[a]["has_texture"] for a in ingest)
    assert {r["status"] for r in render.values()} == {"ok"} and len(render) == 2
    assert {r["material"] for r in render.values()} == {"image"}, render  # the textures were drawn
    for stage in (*STAGES_UP_TO_RENDER, "views"):
        a, b = _rows_of(here / "manifests" / stage), _rows_of(there / "manifests" / stage)
        assert a and _stable(a) == _stable(b), stage

    packs = sorted(p.relative_to(here).as_posix() for p in (here / "artifacts").rglob("*.zip"))
    assert len(packs) == 2 * 3  # ingest, watertight, render (normalize and metrics write none)
    for n in packs:  # the same members with the same bytes: the renders too
        assert _members((there / n).read_bytes()) == _members((here / n).read_bytes()), n
    for n in (p for p in packs if p.startswith("artifacts/render/")):  # drawn with the texture's colours
        members = _members((there / n).read_bytes())
        rgb, mask = (_decode(members[f"{d}/000.png"]) for d in ("images", "masks"))
        px = rgb[mask > 0][:, :3].astype(int)
        coloured = (px[:, 0] > px[:, 1] + TINT) | (px[:, 2] > px[:, 1] + TINT)
        assert len(px) and coloured.mean() > 0.5, (n, coloured.mean())


def _decode(data: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)))
