"""Splits, the hf / webdataset exports and the PyTorch loader on a tiny rendered fixture."""

from __future__ import annotations

import glob
import json
from pathlib import Path

import numpy as np
import pytest
from helpers import load_npy, open_image

from pipeline import splits
from pipeline.config import load_domain
from pipeline.export import export, export_as
from pipeline.registry import STAGES
from pipeline.runner import Runner, RunOptions

COUNT = 5
VIEWS = 3
BASE = (
    f"ingest.count={COUNT}",
    f"render.views={VIEWS}",
    "render.width=160",
    "render.height=120",
    "reconstruct.backend=depth",
    "reconstruct.n_min=500",
)


def runner(out: Path, *overrides) -> Runner:
    cfg = load_domain("primitives", STAGES, BASE + tuple(overrides))
    return Runner(cfg, out, options=RunOptions(workers=0, quiet=True))


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = tmp_path_factory.mktemp("export")
    r = runner(out)
    r.run([s.name for s in STAGES if s.name != "features"])
    assert r.results["reconstruct"].counts["ok"] == COUNT
    return out


# ---------------------------------------------------------------- splits
@pytest.mark.parametrize("n", [1, 7, 10, 101])
def test_split_counts_are_exact(n):
    ids = {f"{i:020x}": None for i in range(n)}
    shares = {"train": 0.7, "val": 0.2, "test": 0.1}
    got = splits.assign(ids, shares, 42)
    for s, share in shares.items():
        assert abs(list(got.values()).count(s) - share * n) < 1, (s, n)
    assert got == splits.assign(dict(reversed(list(ids.items()))), shares, 42)  # order-free
    if n >= 10:
        assert got != splits.assign(ids, shares, 7)  # the seed matters


def test_groups_never_straddle_and_zero_shares_stay_empty():
    rng = np.random.default_rng(0)
    ids = {f"{i:020x}": f"g{rng.integers(12)}" for i in range(200)}
    got = splits.assign(ids, splits.DEFAULT_SHARES, 42)
    by_group: dict[str, set] = {}
    for a, g in ids.items():
        by_group.setdefault(g, set()).add(got[a])
    assert all(len(s) == 1 for s in by_group.values())
    assert "test" not in got.values()
    largest = max(list(ids.values()).count(g) for g in set(ids.values()))
    assert abs(list(got.values()).count("train") - 160) < largest


def test_bad_shares_are_a_config_error(built):
    from typer.testing import CliRunner

    from pipeline.cli import app

    args = ["export", "--domain", "primitives", "--out", str(built)] + [x for o in BASE for x in ("--set", o)]
    res = CliRunner().invoke(app, [*args, "--set", "export.shares={train = 0.9, val = 0.2}"])
    assert res.exit_code == 2 and "sum to" in res.output and "export.shares" in res.output
    res = CliRunner().invoke(app, [*args, "--set", "export.group_by=nope"])
    assert res.exit_code == 2 and "group_by" in res.output
    res = CliRunner().invoke(app, [*args, "--format", "zip"])
    assert res.exit_code == 2 and "--format" in res.output


def test_export_groups_by_a_column(built):
    r = runner(built, "export.group_by=shape", "export.shares={train = 0.6, val = 0.2, test = 0.2}")
    table, _ = export(r, r.domain.export)
    rows = table.to_pylist()
    assert {x["split"] for x in rows} <= {"train", "val", "test"}
    assert [x["split"] for x in rows].count("train") == 3  # 5 assets of 5 shapes: exact


# ---------------------------------------------------------------- exports
def test_hf_export_loads_in_one_call(built, tmp_path, monkeypatch):
    datasets = pytest.importorskip("datasets", reason="pip install 'volsurf[export]' for the hf export")
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    r = runner(built, "export.shard_mb=0.05")
    table, _ = export(r, r.domain.export)
    folder = Path(export_as(r, table, "hf", r.domain.export))
    assert len(glob.glob(str(folder / "data" / "train-*.parquet"))) > 1  # bounded shards
    ds = datasets.load_dataset(str(folder), cache_dir=str(tmp_path / "cache"))
    want = {s: table.column("split").to_pylist().count(s) for s in set(table.column("split").to_pylist())}
    assert {s: len(ds[s]) for s in ds} == want
    by_id = {x["asset_id"]: x for x in table.to_pylist()}
    ex = ds["train"][0]
    row = by_id[ex["asset_id"]]
    from PIL import Image

    assert isinstance(ex["images"][0], Image.Image) and ex["images"][0].size == (160, 120)
    assert len(ex["images"]) == len(ex["masks"]) == VIEWS
    stored = np.asarray(open_image(r.root / row["views"][0]["image"]))
    assert np.array_equal(np.asarray(ex["images"][0]), stored)
    assert np.array_equal(np.asarray(ex["points"], np.float32), load_npy(r.root / row["points"]))
    assert np.asarray(ex["K"]).shape == (VIEWS, 3, 3) and ex["volume"] == row["volume"]
    assert "configs:" in (folder / "README.md").read_text()


def test_webdataset_shards_read_back_every_sample(built):
    wds = pytest.importorskip("webdataset", reason="pip install 'volsurf[export]' for the webdataset reader")
    r = runner(built, "export.shard_mb=0.05")
    table, _ = export(r, r.domain.export)
    folder = Path(export_as(r, table, "webdataset", r.domain.export))
    index = json.loads((folder / "index.json").read_text())
    tars = sorted(glob.glob(str(folder / "*.tar")))
    assert len(tars) == sum(len(s["shards"]) for s in index["splits"].values()) > 2
    seen = {}
    for s in wds.WebDataset(tars, shardshuffle=False).decode("pil"):
        seen[s["__key__"]] = s
    rows = {f"{x['asset_id']}_000": x for x in table.to_pylist()}
    assert set(seen) == set(rows)
    for key, s in seen.items():
        row = rows[key]
        assert s["json"]["volume"] == row["volume"] and s["json"]["view"] == [v["view"] for v in row["views"]]
        assert np.array_equal(s["points.npy"], load_npy(r.root / row["points"]))
        assert s["view000.png"].size == (160, 120) and f"mask{VIEWS - 1:03d}.png" in s


def test_dataloader_with_two_workers(built):
    torch = pytest.importorskip("torch")
    from manifests.torch_dataset import VolsurfDataset, collate

    r = runner(built)
    table, _ = export(r, r.domain.export)
    ds = VolsurfDataset(r.root)
    assert len(ds) == COUNT
    seen, total = [], 0
    loader = torch.utils.data.DataLoader(ds, batch_size=2, num_workers=2, collate_fn=collate)
    for batch in loader:
        b = len(batch["asset_id"])
        total += b
        seen += batch["asset_id"]
        assert batch["points"].shape[0] == b and batch["points"].shape[2] == 4
        assert batch["points_mask"].sum(1).tolist() == [len(ds[seen.index(a)]["points"]) for a in batch["asset_id"]]
        assert batch["K"].shape == (b, VIEWS, 3, 3) and batch["target"].shape == (b, 2)
        assert not batch["has_features"].any()
    assert total == COUNT and sorted(seen) == sorted(table.column("asset_id").to_pylist())
    train = VolsurfDataset(r.root, split="train", images=True)
    item = train[0]
    assert item["images"].shape == (VIEWS, 120, 160, 3) and len(train) < COUNT


def test_readme_loading_examples_run(built, tmp_path, monkeypatch):
    """manifests/README.md's PyTorch, Hugging Face and WebDataset examples, as written."""
    import re

    pytest.importorskip("torch")
    pytest.importorskip("datasets", reason="pip install 'volsurf[export]'")
    pytest.importorskip("webdataset", reason="pip install 'volsurf[export]'")
    r = runner(built)
    table, _ = export(r, r.domain.export)
    for fmt in ("hf", "webdataset"):
        export_as(r, table, fmt, r.domain.export)
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "primitives").symlink_to(r.root)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    monkeypatch.setenv("HF_DATASETS_CACHE", str(tmp_path / "cache"))
    text = (Path(__file__).resolve().parent.parent / "manifests" / "README.md").read_text()
    section = text[text.index("## Exports: PyTorch, Hugging Face, WebDataset") :]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    assert len(blocks) == 3
    scopes = []
    for code in blocks:
        scope: dict = {}
        exec(compile(code, "manifests/README.md example", "exec"), scope)
        scopes.append(scope)
    assert scopes[0]["batch"]["points"].shape[0] == 4  # the 4 train assets of 5
    assert scopes[1]["points"].shape[1] == 4 and len(scopes[1]["ds"]["train"]) == 4
    assert scopes[2]["s"]["points.npy"].shape[1] == 4
