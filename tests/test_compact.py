"""Compact renders: 16-bit PNG depth, 1-bit masks, render.outputs, bytes per asset."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import open_image

from pipeline.config import ConfigError, load_domain
from pipeline.registry import STAGES
from pipeline.runner import Runner, RunOptions
from stages import artifacts as art
from stages import render
from stages.geometry import cameras

#: The issue's bound: depth encoding may move a back-projected point by at most this share of the diameter.
BACKPROJECTION_TOL = 1e-4
#: Budget for the corals preset (1024x768, 40 views, RGB + mask + depth), bytes per asset. Issue 12 set 10 MB
#: when 79% of the views were blown out (white compresses well); with issue 21's coral colours a view carries
#: surface detail: 12.4 MB measured for this coral (310 kB a view), so the bound is 14 MB.
CORALS_ASSET_BYTES = 14e6


def _run(tmp_path, domain, *overrides, stages=("ingest", "watertight", "normalize", "metrics", "render")):
    r = Runner(load_domain(domain, STAGES, overrides), tmp_path, options=RunOptions(workers=0, quiet=True))
    r.run(list(stages))
    return r


def test_depth_back_projection_is_unchanged_by_the_encoding():
    """A unit-diameter sphere rendered at the corals resolution: the points back-projected from
    the stored depth are within BACKPROJECTION_TOL of those from the renderer's float32 depth,
    and their distance to the true sphere is the same."""
    import pyvista as pv

    sphere = pv.Sphere(radius=0.5, theta_resolution=120, phi_resolution=120)
    pieces = [
        (
            np.asarray(sphere.points, float),
            sphere.faces.reshape(-1, 4)[:, 1:],
            {"kind": "neutral"},
            np.asarray(sphere.point_normals),
        )
    ]
    cfg = render.RenderConfig(**{**render.PRESETS["corals"], "views": 3})
    rng = np.random.default_rng(3)
    r = render.Renderer(pieces, render.sample_lighting(cfg, rng), cfg.width, cfg.height)
    try:
        for cam in render.sample_cameras(cfg, rng):
            _, mask, depth = r.render(cam)
            data, offset, step = art.encode_depth(depth)
            back = art.read_depth_bytes(data)
            assert back.dtype == np.float32 and np.array_equal(back > 0, depth > 0) and mask.any()
            assert step == art.DEPTH_STEP and offset == pytest.approx(depth[depth > 0].min())
            p_raw = cameras.backproject(depth.astype(np.float64), cam["K"], cam["c2w"])
            p_enc = cameras.backproject(back.astype(np.float64), cam["K"], cam["c2w"])
            assert np.abs(p_enc - p_raw).max() < BACKPROJECTION_TOL
            err_raw = np.abs(np.linalg.norm(p_raw, axis=1) - 0.5)
            err_enc = np.abs(np.linalg.norm(p_enc, axis=1) - 0.5)
            assert abs(np.median(err_enc) - np.median(err_raw)) < BACKPROJECTION_TOL
            assert len(data) < depth.nbytes / 10
    finally:
        r.close()


def test_stored_views_and_the_one_loader(tmp_path):
    r = _run(tmp_path, "primitives", "ingest.count=2", "render.views=3", "render.width=160", "render.height=120")
    views = r.table_rows("render", "views")
    assert len(views) == 6
    for v in views:
        assert v["depth"].endswith(".png") and v["depth_step"] == art.DEPTH_STEP and v["depth_offset"] > 0
        with open_image(r.root / v["mask"]) as im:
            assert im.mode == "1"  # 1-bit
        with open_image(r.root / v["depth"]) as im:
            assert im.mode.startswith("I;16") and "volsurf-depth" in im.text
        d = art.read_depth(r.root / v["depth"])
        on = d > 0
        assert np.array_equal(on, art.read_mask(r.root / v["mask"]))
        # an outside reader decodes with the row's two numbers alone
        q = np.asarray(open_image(r.root / v["depth"])).astype(np.float64)
        assert np.allclose(d[on], v["depth_offset"] + (q[on] - 1) * v["depth_step"], atol=1e-6)
    res = r.results["render"]
    assert res.bytes > 0 and res.bytes_per_asset() == res.bytes / 2


def test_render_outputs_chooses_what_is_written(tmp_path):
    r = _run(
        tmp_path,
        "primitives",
        "ingest.count=1",
        "render.views=2",
        "render.width=96",
        "render.height=72",
        'render.outputs=["rgb", "mask"]',
        "reconstruct.backend=depth",
        stages=("ingest", "watertight", "normalize", "metrics", "render", "reconstruct"),
    )
    (row,) = r.current_rows("render").values()
    assert row["status"] == "ok" and not [a for a in row["artifacts"] if "/depth/" in a]
    assert all(v["depth"] is None and v["depth_step"] is None for v in r.table_rows("render", "views"))
    (rec,) = r.current_rows("reconstruct").values()
    assert (rec["status"], rec["reason"]) == ("rejected", "no_depth")
    with pytest.raises(ConfigError, match=r"render\.outputs"):
        load_domain("primitives", STAGES, ('render.outputs=["rgb", "normals"]',))


def test_corals_preset_fits_the_size_budget(tmp_path):
    """Four of the preset's 40 views of one coral, at its 1024x768: bytes per view x 40 within budget."""
    r = _run(tmp_path, "corals", "ingest.count=1", "render.views=4")
    (row,) = r.current_rows("render").values()
    assert row["status"] == "ok" and (row["width"], row["height"]) == (1024, 768)
    per_view = r.results["render"].bytes / 4
    assert per_view * 40 <= CORALS_ASSET_BYTES, per_view
