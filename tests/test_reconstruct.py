"""Reconstruct, features and export on a rendered primitives fixture."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import trimesh
from helpers import save_tiny_dinov3

from pipeline.config import load_domain
from pipeline.export import SCHEMA
from pipeline.registry import STAGES
from pipeline.runner import Runner, RunOptions
from stages import artifacts as art
from stages import reconstruct
from stages.base import Unavailable

#: The issue's accuracy bounds, as shares of the unit diameter.
DEPTH_SURFACE_TOL = 0.01
HULL_SURFACE_TOL = 0.03
VIEWS = 16
BASE = ("ingest.count=7", f"render.views={VIEWS}")
REPO = Path(__file__).resolve().parent.parent
torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")


def runner(out: Path, *overrides) -> Runner:
    cfg = load_domain("primitives", STAGES, BASE + tuple(overrides))
    return Runner(cfg, out, options=RunOptions(workers=0, quiet=True))


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    out = tmp_path_factory.mktemp("fixture")
    r = runner(out)
    r.run([s.name for s in STAGES if s.name not in ("reconstruct", "features")])
    assert r.results["render"].counts["ok"] == 7
    return out


def surface_distance(r: Runner, asset_id: str, points: np.ndarray, centroid, factor: float = 1.0) -> np.ndarray:
    """Distance to the normalized GT surface of cloud points mapped back from the cloud frame."""
    norm = r.current_rows("normalize")[asset_id]
    v, f = art.read_mesh(r.root / f"artifacts/ingest/{asset_id}/mesh.npz")
    mesh = trimesh.Trimesh((v - np.asarray(norm["center"])) * norm["scale"], f, process=False)
    _, d, _ = trimesh.proximity.closest_point(mesh, points[:, :3][::20] / factor + np.asarray(centroid))
    return d


# hull first: depth's rows are then the current ones, and the features tests below reuse them (no rerun)
@pytest.mark.parametrize("backend,tol", [("hull", HULL_SURFACE_TOL), ("depth", DEPTH_SURFACE_TOL)])
def test_weight_free_backends_lie_on_the_surface(rendered, backend, tol):
    r = runner(rendered, f"reconstruct.backend={backend}")
    r.run(["reconstruct"])
    rows = r.current_rows("reconstruct")
    shapes = {a: x["shape"] for a, x in r.current_rows("ingest").items()}
    assert len(rows) == 7
    for a, row in rows.items():
        assert row["status"] == "ok", row
        pts = art.read_npy(r.root / row["artifacts"][0])
        assert pts.dtype == np.float32 and pts.shape[1] == 4
        assert 20_000 <= len(pts) <= 50_000 and row["num_points"] == len(pts)
        assert pts[:, 3].min() >= 0 and pts[:, 3].max() <= 1
        assert np.allclose(pts[:, :3].mean(axis=0), 0, atol=5e-3)  # recentered (before the subsample)
        removed = (
            row["dropped_background"] + row["dropped_invalid"] + row["dropped_low_conf"] + row["dropped_subsample"]
        )
        assert row["points_raw"] - removed == len(pts)
        if backend == "hull" and shapes[a] == "torus":
            continue  # not convex: its hull is not its surface
        assert np.median(surface_distance(r, a, pts, row["centroid"], row["cloud_scale_factor"])) <= tol, (
            shapes[a],
            backend,
        )


# ---------------------------------------------------------------- model adapters
# the model adapters against upstream-exact loader fakes: tests/test_model_loaders.py


@pytest.mark.parametrize("backend", ["mapanything", "vggt"])
def test_model_backends_say_how_to_install(backend, tmp_path):
    with pytest.raises(Unavailable, match="pip install"):
        reconstruct.load_model(backend, str(tmp_path), "cpu")
    with pytest.raises(Unavailable, match=r"reconstruct\.model"):
        reconstruct.load_model(backend, "", "cpu")


# ---------------------------------------------------------------- features
@pytest.fixture(scope="module")
def tiny_dinov3(tmp_path_factory):
    return save_tiny_dinov3(tmp_path_factory.mktemp("tiny-dinov3"))


def test_features_with_a_tiny_dinov3(rendered, tiny_dinov3):
    args = (
        "reconstruct.backend=depth",
        f"features.model={tiny_dinov3}",
        "features.image_size=64",
        "features.batch_size=5",
    )
    r = runner(rendered, *args)
    r.run(["reconstruct", "features"])
    rows = r.current_rows("features")
    assert len(rows) == 7 and all(x["status"] == "ok" for x in rows.values())
    row = next(iter(rows.values()))
    f = art.read_npy(r.root / row["artifacts"][0])
    assert f.dtype == np.float16 and f.shape == (VIEWS, 48) and (row["num_views"], row["dim"]) == (VIEWS, 48)
    assert np.isfinite(f).all() and np.abs(f).sum() > 0
    # the same path gives the same numbers: preprocess + model by hand
    from stages import features

    model, dev = features.load(str(tiny_dinov3), "cpu")
    views = sorted(
        [v for v in r.table_rows("render", "views") if v["asset_id"] == row["asset_id"]], key=lambda v: v["view"]
    )
    imgs = [art.read_image(r.root / v["image"]) for v in views]
    masks = [art.read_mask(r.root / v["mask"]) for v in views]
    cfg = r.cfg("features")
    ref = features.embed(model, dev, features.preprocess(imgs, masks, 64, cfg.aspect), masks, cfg).astype(np.float16)
    assert np.array_equal(ref, f)
    # a second run reads the cache and computes nothing
    r2 = runner(rendered, *args)
    r2.run(["reconstruct", "features"])
    assert sum(r2.results["features"].counts.values()) == 0 and r2.results["features"].skipped == 7
    # mask-mean pooling is a different descriptor of the same shape
    r3 = runner(rendered, *args, "features.pooling=mask_mean")
    r3.run(["features"])
    g = art.read_npy(r3.root / r3.current_rows("features")[row["asset_id"]]["artifacts"][0])
    assert g.shape == f.shape and not np.array_equal(g, f)


def test_features_without_a_model_stay_pending(rendered, tmp_path):
    from typer.testing import CliRunner

    from pipeline.cli import app

    cli = CliRunner()
    args = [
        "--domain",
        "primitives",
        "--out",
        str(rendered),
        "--set",
        "ingest.count=7",
        "--set",
        f"render.views={VIEWS}",
        "--set",
        "reconstruct.backend=depth",
    ]
    res = cli.invoke(app, ["features", "-q", "-w", "0", *args])
    assert res.exit_code == 2 and "features.model" in res.output
    res = cli.invoke(app, ["run", "-q", "-w", "0", *args])
    assert res.exit_code == 0 and "skipped features" in res.output
    res = cli.invoke(app, ["status", *args])
    assert re.search(r"features\s+│\s+0\s+│\s+0\s+│\s+0\s+│\s+7", res.output), res.output


# ---------------------------------------------------------------- export
def test_export_table_and_readme_example(rendered, tiny_dinov3, monkeypatch):
    from pipeline.export import export

    r = runner(rendered, "reconstruct.backend=depth", f"features.model={tiny_dinov3}", "features.image_size=64")
    r.run(["reconstruct", "features"])
    table, path = export(r, r.domain.export)
    assert table.schema.equals(SCHEMA) and table.num_rows == 7
    for row in table.to_pylist():
        assert row["has_features"] and row["features_shape"] == [VIEWS, 48]
        for p in [row["points"], row["features"]] + [v[k] for v in row["views"] for k in ("image", "mask", "depth")]:
            assert art.exists(r.root / p), p
    # features of another config: rows stay, without features; --require drops them
    r2 = runner(rendered, "reconstruct.backend=depth")
    t2, _ = export(r2, r2.domain.export)
    assert t2.num_rows == 7
    assert table.column("split").to_pylist().count("train") == 6  # round(0.8 * 7), exact (pipeline.splits)
    # the README's ten-line example runs on it
    text = (REPO / "manifests" / "README.md").read_text()
    code = re.search(r"Load one sample.*?```python\n(.*?)```", text, re.S).group(1)
    link = rendered.parent / f"{rendered.name}-cwd"
    (link / "data").mkdir(parents=True, exist_ok=True)
    if not (link / "data" / "primitives").exists():
        (link / "data" / "primitives").symlink_to(r.root)
    monkeypatch.chdir(link)  # the example reads data/primitives, as after make dataset
    scope: dict = {}
    exec(compile(code, "README example", "exec"), scope)
    assert scope["points"].shape[1] == 4 and scope["images"].shape[0] == VIEWS and scope["K"].shape == (VIEWS, 3, 3)
    assert pq.read_table(path).num_rows == 7


def test_hull_reads_only_masks_and_cameras(rendered, monkeypatch):
    # decoding every view's depth and RGB was a third of the hull backend's time on corals
    r = runner(rendered, "reconstruct.backend=hull")

    def refuse(*_a, **_k):
        raise AssertionError("the hull backend read an image or a depth map")

    monkeypatch.setattr(art, "read_depth", refuse)
    monkeypatch.setattr(art, "read_image", refuse)
    inp = next(i for i in r.inputs("reconstruct")).inp
    res = reconstruct.run(inp, reconstruct.ReconstructConfig(backend="hull"), np.random.default_rng(0))
    assert res.artifacts


# last: its n_min makes every current reconstruct row a failure, which the tests above would redo
def test_too_few_points_and_percentile(rendered, tmp_path):
    r = runner(rendered, "reconstruct.backend=depth", "reconstruct.n_min=10000000", "reconstruct.n_max=20000000")
    r.run(["reconstruct"])
    assert {x["reason"] for x in r.current_rows("reconstruct").values()} == {"too_few_points"}
    pred = reconstruct.Prediction(
        np.random.default_rng(0).normal(size=(1000, 3)),
        np.linspace(1, 10, 1000),
        np.ones(1000, bool),
        np.zeros(1000, bool),
        np.zeros(1000, int),
    )
    cfg = reconstruct.ReconstructConfig(conf_percentile=10, n_max=500, n_min=1)
    pts, counts = reconstruct.aggregate(pred, cfg, np.random.default_rng(0))
    assert counts["dropped_low_conf"] == 100 and len(pts) == 500 and counts["dropped_subsample"] == 400
    again, _ = reconstruct.aggregate(pred, cfg, np.random.default_rng(0))
    assert np.array_equal(pts, again)  # seeded
