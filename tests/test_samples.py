"""View-subset samples, the cloud frame and the confidence on a concave mesh (a torus file)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from helpers import load_npy, save_tiny_dinov3

from pipeline import dataset as dataset_mod
from pipeline import keys
from pipeline.config import load_domain
from pipeline.export import export
from pipeline.registry import STAGES
from pipeline.runner import Runner, RunOptions
from stages.reconstruct import draw_view_sets

VIEWS = 30
COUNTS = (1, 5, 30)
PER_COUNT = 2
#: Clouds, features and labels of a mesh and of the same mesh scaled 10x agree to this.
RESCALE_ATOL = 1e-5
#: Labels agree to float32 tolerance (the PLY stores float32 vertices, rounded differently at 10x).
LABEL_RTOL = 1e-6
BASE = (
    f"render.views={VIEWS}",
    "render.width=96",
    "render.height=72",
    f"reconstruct.view_counts={list(COUNTS)}",
    f"reconstruct.samples_per_count={PER_COUNT}",
    "reconstruct.n_min=200",
    "reconstruct.hull_max_level=7",
)


# ---------------------------------------------------------------- view sets
def test_view_sets_are_deterministic_distinct_and_in_range():
    views = list(range(0, 60, 2))  # view indices need not be contiguous
    a = draw_view_sets(views, [1, 5, 30, 100], 3, np.random.default_rng(7))
    b = draw_view_sets(views, [1, 5, 30, 100], 3, np.random.default_rng(7))
    assert a == b
    assert [len(s) for s in a] == [30, 5, 5, 5, 1, 1, 1]  # largest first; 100 capped to 30, all views once
    assert all(set(s) <= set(views) and s == sorted(s) and len(set(s)) == len(s) for s in a)
    for c in (5, 1):
        sets = [tuple(s) for s in a if len(s) == c]
        assert len(set(sets)) == len(sets)
    assert draw_view_sets(views, [5], 3, np.random.default_rng(8)) != a[1:4]
    assert len(draw_view_sets([0, 1, 2], [2], 10, np.random.default_rng(0))) == 3  # only C(3, 2) exist


# ---------------------------------------------------------------- pipeline on a torus
def _torus(scale: float) -> trimesh.Trimesh:
    m = trimesh.creation.torus(1.0, 0.35, major_sections=48, minor_sections=24)
    m.apply_transform(trimesh.transformations.rotation_matrix(0.5, [1, 0, 0]))  # see into the hole
    m.apply_scale(scale)
    return m


def _run(out: Path, src: Path, *overrides) -> Runner:
    cfg = load_domain("generic", STAGES, BASE + tuple(overrides), source=str(src))
    r = Runner(cfg, out, options=RunOptions(workers=0, quiet=True))
    r.run([s.name for s in STAGES if s.name != "features"])
    return r


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """The same torus in source units 1 and 10, run with one seed (the asset ids differ)."""
    mp = pytest.MonkeyPatch()
    mp.setattr(dataset_mod, "asset_seed", lambda seed, asset_id, stage: keys.asset_seed(seed, "torus", stage))
    out = []
    try:
        for scale in (1.0, 10.0):
            src = tmp_path_factory.mktemp(f"src{scale:g}")
            _torus(scale).export(src / "torus.ply")
            out.append(_run(tmp_path_factory.mktemp(f"out{scale:g}"), src))
        yield out
    finally:
        mp.undo()


def _samples(r: Runner) -> list[dict]:
    return sorted(r.table_rows("reconstruct", "samples"), key=lambda x: x["sample"])


def test_clouds_from_1_5_30_views_are_recorded_with_counts(pair):
    r = pair[0]
    rows = _samples(r)
    assert [x["n_views"] for x in rows] == [30, 5, 5, 1, 1]
    for x in rows:
        assert x["status"] == "ok" and len(x["views"]) == x["n_views"]
        pts = load_npy(r.root / x["points"])
        assert len(pts) == x["num_points"] and x["num_points"] >= 200
        assert x["points_raw"] - x["dropped_low_conf"] - x["dropped_subsample"] - x["dropped_background"] - x[
            "dropped_invalid"
        ] == len(pts)
        assert x["surface_error_median"] is not None
    err = {c: np.mean([x["surface_error_p90"] for x in rows if x["n_views"] == c]) for c in COUNTS}
    # few-view hulls are coarse, and the rows say how coarse
    assert err[1] > err[5] > err[30]
    rc = next(iter(r.current_rows("reconstruct").values()))
    assert (rc["samples"], rc["samples_ok"], rc["view_counts"]) == (5, 5, [30, 5, 1])


def test_cloud_frame_is_its_own_sphere(pair):
    from stages.geometry.sphere import minimum_sphere

    r = pair[0]
    for x in _samples(r):
        pts = load_npy(r.root / x["points"])
        _, rad, _ = minimum_sphere(pts[:, :3].astype(np.float64))
        assert rad == pytest.approx(0.5, rel=1e-4)
        assert np.allclose(pts[:, :3].mean(axis=0), 0, atol=2e-3 * x["cloud_scale_factor"] + 1e-6)


def test_rescaled_source_gives_the_same_clouds_and_labels(pair):
    a, b = pair
    sa, sb = _samples(a), _samples(b)
    assert [x["views"] for x in sa] == [x["views"] for x in sb]
    for x, y in zip(sa, sb, strict=False):
        pa_, pb_ = load_npy(a.root / x["points"]), load_npy(b.root / y["points"])
        assert pa_.shape == pb_.shape and np.allclose(pa_, pb_, atol=RESCALE_ATOL)
    ta, _ = export(a, a.domain.export)
    tb, _ = export(b, b.domain.export)
    for col in ("volume", "area", "sphericity", "cloud_scale_factor"):
        assert np.allclose(ta.column(col).to_pylist(), tb.column(col).to_pylist(), rtol=LABEL_RTOL), col
    ratio = np.array(tb.column("volume_raw").to_pylist()) / np.array(ta.column("volume_raw").to_pylist())
    assert np.allclose(ratio, 1000, rtol=LABEL_RTOL)


def test_rescaled_source_gives_the_same_features(pair, tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("transformers")
    save_tiny_dinov3(tmp_path / "dino")
    feats = []
    for r in pair:
        sets = (*BASE, f"features.model={tmp_path / 'dino'}", "features.image_size=64")
        r2 = Runner(
            load_domain("generic", STAGES, sets, source=r.domain.source),
            r.root.parent,
            options=RunOptions(workers=0, quiet=True),
        )
        r2.run(["features"])
        row = next(iter(r2.current_rows("features").values()))
        feats.append(load_npy(r2.root / row["artifacts"][0]).astype(np.float32))
    assert feats[0].shape == (VIEWS, 48) and np.allclose(feats[0], feats[1], atol=1e-3)


def test_confidence_is_not_constant_on_a_concave_shape(pair, tmp_path):
    r = pair[0]
    hull = load_npy(r.root / _samples(r)[0]["points"])[:, 3]
    assert hull.std() > 0.05 and 0 < hull.min() and hull.max() <= 1
    d = Runner(
        load_domain("generic", STAGES, (*BASE, "reconstruct.backend=depth"), source=r.domain.source),
        r.root.parent,
        options=RunOptions(workers=0, quiet=True),
    )
    d.run(["reconstruct"])
    x = _samples(d)[0]
    conf = load_npy(d.root / x["points"])[:, 3]
    assert conf.std() > 0.01 and conf.min() >= 0.5  # the default filter dropped the contradicted ones
    assert x["dropped_low_conf"] > 0 and x["conf_threshold"] == 0.5
    one = next(s for s in _samples(d) if s["n_views"] == 1)
    assert np.all(load_npy(d.root / one["points"])[:, 3] == 1.0)  # nothing to check a single view against
