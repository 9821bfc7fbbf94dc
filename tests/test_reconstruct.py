"""Reconstruct, features and export on a rendered primitives fixture."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import trimesh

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


@pytest.mark.parametrize("backend,tol", [("depth", DEPTH_SURFACE_TOL), ("hull", HULL_SURFACE_TOL)])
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


# ---------------------------------------------------------------- model adapters
def _views(r: Runner, asset_id: str):
    inp = next(i for i in r.inputs("reconstruct") if i.asset_id == asset_id).inp
    return reconstruct.load_views(inp)


class FakeMapAnything:
    """Returns MapAnything's documented ``infer`` output: per view a dict with
    pts3d (1, H, W, 3) world points, conf (1, H, W) >= 1, mask (1, H, W, 1), at
    half the input resolution, with masked pixels set to zero (as the model does)."""

    def __init__(self, views):
        self.views = views

    def infer(self, inputs, **kw):
        assert kw["apply_mask"] is True and len(inputs) == len(self.views)
        out = []
        for v in self.views:
            h, w = v.mask.shape[0] // 2, v.mask.shape[1] // 2
            vv, uu = np.mgrid[0:h, 0:w]
            d = v.depth[vv * 2, uu * 2]
            m = v.mask[vv * 2, uu * 2]
            K = v.K.copy()
            K[:2] /= 2
            z = np.where(m, d, 1.0)
            pc = np.stack([(uu - K[0, 2]) / K[0, 0] * z, (vv - K[1, 2]) / K[1, 1] * z, z], -1)
            pw = pc @ v.c2w[:3, :3].T + v.c2w[:3, 3]
            pw[~m] = 0.0
            out.append(
                {
                    "pts3d": torch.from_numpy(pw[None]).float(),
                    "conf": torch.from_numpy(1 + 5 * m[None].astype(np.float32)),
                    "mask": torch.from_numpy(m[None, ..., None]),
                }
            )
        return out


class FakeVGGT:
    """Returns VGGT's documented forward output: world_points (1, S, H, W, 3) and
    world_points_conf (1, S, H, W) for every pixel (background included)."""

    def __init__(self, views):
        self.views = views

    def __call__(self, images):
        S = len(self.views)
        h, w = 100, 150
        wp = np.zeros((1, S, h, w, 3), np.float32)
        for i, v in enumerate(self.views):
            vv = (np.arange(h) * v.mask.shape[0] / h).astype(int)
            uu = (np.arange(w) * v.mask.shape[1] / w).astype(int)
            d = v.depth[np.ix_(vv, uu)]
            K = v.K
            U, V = np.meshgrid(uu, vv)
            z = np.where(d > 0, d, 5.0)  # background: some far garbage
            pc = np.stack([(U - K[0, 2]) / K[0, 0] * z, (V - K[1, 2]) / K[1, 1] * z, z], -1)
            wp[0, i] = pc @ v.c2w[:3, :3].T + v.c2w[:3, 3]
        return {
            "world_points": torch.from_numpy(wp),
            "world_points_conf": torch.ones(1, S, h, w) * 2.0,
            "depth": torch.zeros(1, S, h, w, 1),
            "pose_enc": torch.zeros(1, S, 9),
        }


@pytest.mark.parametrize("backend", ["mapanything", "vggt"])
def test_model_adapters_on_documented_outputs(rendered, backend):
    r = runner(rendered, "reconstruct.backend=depth")
    asset_id = sorted(r.current_rows("ingest"))[0]
    views = _views(r, asset_id)
    fake = FakeMapAnything(views) if backend == "mapanything" else FakeVGGT(views)
    loader = (
        (lambda paths: [{"img": p} for p in paths])
        if backend == "mapanything"
        else (lambda paths: torch.zeros(len(paths), 3, 4, 4))
    )
    pred = reconstruct.predict_model(backend, fake, views, "cpu", load_images=loader)
    cfg = reconstruct.ReconstructConfig(n_min=1000)
    pts, counts = reconstruct.aggregate(pred, cfg, np.random.default_rng(0))
    assert counts["dropped_background"] > 0
    if backend == "mapanything":
        assert not (np.abs(pred.points[pred.valid & ~pred.background]).sum(axis=1) == 0).any()  # zeros selected away
    assert pts[:, 3].min() >= 1  # model confidence kept as is
    d = surface_distance(r, asset_id, pts, counts["centroid"], counts["cloud_scale_factor"])
    assert np.median(d) < 0.02  # the mask selection kept surface points only


@pytest.mark.parametrize("backend", ["mapanything", "vggt"])
def test_model_backends_say_how_to_install(backend, tmp_path):
    with pytest.raises(Unavailable, match="pip install"):
        reconstruct.load_model(backend, str(tmp_path), "cpu")
    with pytest.raises(Unavailable, match="reconstruct.model"):
        reconstruct.load_model(backend, "", "cpu")


# ---------------------------------------------------------------- features
@pytest.fixture(scope="module")
def tiny_dinov3(tmp_path_factory):
    from transformers import DINOv3ViTConfig, DINOv3ViTModel

    torch.manual_seed(0)
    cfg = DINOv3ViTConfig(
        hidden_size=48,
        num_hidden_layers=2,
        num_attention_heads=2,
        intermediate_size=96,
        patch_size=16,
        image_size=64,
        num_register_tokens=2,
    )
    path = tmp_path_factory.mktemp("tiny-dinov3")
    DINOv3ViTModel(cfg).save_pretrained(path)
    return path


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
            assert (r.root / p).exists(), p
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
