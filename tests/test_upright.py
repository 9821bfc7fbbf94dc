"""ingest.up_axis: a +y-up glTF of a standing figure is turned +z up, renders upright, with the same labels."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from helpers import open_image

from pipeline.config import load_domain
from pipeline.registry import STAGES
from pipeline.runner import Runner, RunOptions
from stages.ingest import UP_ROTATIONS

#: A standing figure's mask at elevation 0 is at least this many times taller than wide.
UPRIGHT_MIN_ASPECT = 1.8
LABEL_RTOL = 1e-9
SETS = (
    "render.views=4",
    "render.width=96",
    "render.height=96",
    "render.min_elevation_deg=-3.0",
    "render.max_elevation_deg=3.0",
    "render.max_bad_view_share=1.0",
)


@pytest.fixture(scope="module")
def figure(tmp_path_factory):
    """A body and a head stacked along +y (glTF's up), saved as GLB; vertices spread evenly
    (the normalize stage's outlier filter weighs vertices, not area)."""
    body = trimesh.creation.capsule(height=1.3, radius=0.22, count=[24, 24])  # along z, 1.74 tall
    body.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))  # z -> y
    head = trimesh.creation.icosphere(subdivisions=2, radius=0.2)
    head.apply_translation([0, 0.87 + 0.15, 0])
    src = tmp_path_factory.mktemp("figure")
    trimesh.util.concatenate([body, head]).export(src / "figure.glb")
    return src


def _run(out, src, *sets) -> Runner:
    cfg = load_domain("generic", STAGES, SETS + sets, source=str(src))
    r = Runner(cfg, out, options=RunOptions(workers=0, quiet=True))
    r.run([s.name for s in STAGES if s.name not in ("reconstruct", "features")])
    return r


def _aspects(r: Runner) -> list[float]:
    out = []
    for v in r.table_rows("render", "views"):
        rows, cols = np.nonzero(np.asarray(open_image(r.root / v["mask"])) > 0)
        out.append((rows.max() - rows.min() + 1) / (cols.max() - cols.min() + 1))
    return out


def test_gltf_figure_stands_upright_with_the_same_labels(figure, tmp_path):
    up = _run(tmp_path / "auto", figure)
    ing = next(iter(up.current_rows("ingest").values()))
    assert ing["up_axis"] == "y" and np.allclose(ing["up_rotation"], UP_ROTATIONS["y"].ravel())
    lo, hi = np.array(ing["bbox_min"]), np.array(ing["bbox_max"])
    # tall along z now
    assert np.argmax(hi - lo) == 2 and hi[2] - lo[2] == pytest.approx(0.87 + 0.15 + 0.2 + 0.87, abs=0.01)
    aspects = _aspects(up)
    assert len(aspects) == 4 and min(aspects) >= UPRIGHT_MIN_ASPECT, aspects
    # read as z-up (what volsurf did before up_axis) the figure lies on its side in every view
    side = _run(tmp_path / "z", figure, "ingest.up_axis=z")
    assert next(iter(side.current_rows("ingest").values()))["up_axis"] == "z"
    assert max(_aspects(side)) < 1.0
    a, b = next(iter(up.current_rows("metrics").values())), next(iter(side.current_rows("metrics").values()))
    for col in ("volume", "area", "volume_raw", "area_raw", "sphericity"):
        assert a[col] == pytest.approx(b[col], rel=LABEL_RTOL), col
