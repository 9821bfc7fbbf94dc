"""``volsurf view``: a Rerun recording of one asset, read back with Rerun's own reader."""

from __future__ import annotations

import collections
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from card_data import cli_args
from typer.testing import CliRunner

from pipeline.cli import app

REPO = Path(__file__).resolve().parent.parent
cli = CliRunner()
#: Median distance of the recorded points to the recorded mesh, normalized units (depth backend: on the surface).
POINT_SURFACE_TOL = 0.01


def _entities(path):
    """{entity path: archetype short names} and {entity path: chunks} of an .rrd, by Rerun's reader."""
    from rerun.chunk import RrdReader

    store = RrdReader(path).store()
    arch = collections.defaultdict(set)
    for c in store.schema().component_columns():
        arch[c.entity_path].add((c.archetype or "").rsplit(".", 1)[-1])
    chunks = collections.defaultdict(list)
    for ch in store.stream():
        chunks[ch.entity_path].append(ch.to_record_batch())
    return arch, chunks


def _column(chunks, entity, name):
    """The (static) value of one component as a float array."""
    for rb in chunks[entity]:
        if name in rb.schema.names:
            return np.asarray(rb.column(name)[0].as_py(), float)
    raise KeyError(f"{entity} has no {name}")


def test_recording_holds_mesh_cameras_images_points(tiny_dataset, tmp_path):
    pytest.importorskip("rerun", reason="needs the Rerun SDK: pip install 'volsurf[view]'")
    runner, src, out = tiny_dataset
    recon = runner.current_rows("reconstruct")
    a = min(x for x, r in recon.items() if r["status"] == "ok")
    views = [v for v in runner.table_rows("render", "views") if v["asset_id"] == a]
    rrd = tmp_path / "asset.rrd"
    res = cli.invoke(app, ["view", a[:10], *cli_args(out, src), "--rrd", str(rrd)])
    assert res.exit_code == 0, res.output
    arch, chunks = _entities(str(rrd))
    assert "Mesh3D" in arch["/world/mesh"] and "Points3D" in arch["/world/points"]
    cams = sorted(e for e, s in arch.items() if "Pinhole" in s)
    assert len(cams) == len(views) == 3 and all("Transform3D" in arch[c] for c in cams)
    assert sum("Image" in s for e, s in arch.items()) == len(views)
    assert sum("SegmentationImage" in s for s in arch.values()) == len(views)
    assert sum("DepthImage" in s for s in arch.values()) == len(views)
    # the cameras declare OpenCV axes (RDF) and carry the recorded pose and intrinsics
    v0 = min(views, key=lambda v: v["view"])
    c2w = np.asarray(v0["c2w"]).reshape(4, 4)
    assert np.allclose(_column(chunks, cams[0], "Transform3D:translation"), c2w[:3, 3], atol=1e-5)
    rot = _column(chunks, cams[0], "Transform3D:mat3x3").reshape(3, 3, order="F")  # Rerun stores column-major
    assert np.allclose(rot, c2w[:3, :3], atol=1e-5)
    k = _column(chunks, cams[0], "Pinhole:image_from_camera").reshape(3, 3, order="F")
    assert np.allclose(k, np.asarray(v0["K"]).reshape(3, 3), rtol=1e-5)
    from rerun.components import ViewCoordinates

    assert _column(chunks, cams[0], "Pinhole:camera_xyz").tolist() == ViewCoordinates.RDF.as_arrow_array().to_pylist()
    pos = _column(chunks, "/world/points", "Points3D:positions").reshape(-1, 3)
    assert len(pos) == recon[a]["num_points"]
    # mesh and points share the cameras' frame: the mesh in the unit-diameter ball, the (depth-backend)
    # points back on its surface, not recentered
    import trimesh

    verts = _column(chunks, "/world/mesh", "Mesh3D:vertex_positions").reshape(-1, 3)
    faces = _column(chunks, "/world/mesh", "Mesh3D:triangle_indices").reshape(-1, 3).astype(int)
    assert np.linalg.norm(verts, axis=1).max() <= 0.5 + 1e-5
    _, dist, _ = trimesh.Trimesh(verts, faces, process=False).nearest.on_surface(pos[::20])
    assert np.median(dist) < POINT_SURFACE_TOL


def test_view_without_rerun_exits_2_with_the_install_command(tiny_dataset):
    _, src, out = tiny_dataset
    code = (
        "import sys; sys.modules['rerun'] = None; from pipeline.cli import main; "
        f"sys.argv = ['volsurf', 'view', 'x', *{cli_args(out, src)!r}]; main()"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], check=False, capture_output=True, text=True, cwd=REPO, timeout=120
    )
    assert proc.returncode == 2, proc.stderr
    assert "pip install 'volsurf[view]'" in proc.stderr


def test_view_of_an_unknown_asset_is_an_input_error(tiny_dataset):
    _, src, out = tiny_dataset
    res = cli.invoke(app, ["view", "nosuchasset", *cli_args(out, src)])
    assert res.exit_code == 2 and "no asset 'nosuchasset'" in res.output
