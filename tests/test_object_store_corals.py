"""The corals preset end to end on ``--out s3://…`` against the local S3 server (issue 26, acceptance 2).

One small corals config (two corals, three small views, the hull backend, features from a tiny random
DINOv3 saved here) runs every stage into a local folder and into a bucket; then ``validate``, ``export
--format parquet|hf|webdataset``, ``card`` and ``view`` run on each. Every manifest row (less the run
columns), every pack's members and bytes, ``dataset.parquet``'s rows and the published export folders
must be the local run's; the card's files too, but for what names the folder and the time.
"""

from __future__ import annotations

import math
import uuid

import pyarrow.dataset as pads
import pytest
from helpers import save_tiny_dinov3
from object_store import bucket_packs, objects
from test_object_store import _differing, _members, _rows_of, _sets, _stable
from test_object_store_exports import _card_content, _entities, _local_files, _no_leftovers, _published
from typer.testing import CliRunner

from manifests import remote
from pipeline.cli import app

cli = CliRunner()
#: A small corals pipeline: every stage, two corals, renders of 3 small views, samples of 1 and 3 views,
#: the hull backend at a coarse level (no reconstruction model here); features.model is added per run.
CORALS = (
    "ingest.count=2",
    "artifacts.layout=packed",
    "render.views=3",
    "render.width=96",
    "render.height=72",
    "reconstruct.view_counts=[1,3]",
    "reconstruct.backend=hull",
    "reconstruct.n_min=100",
    "reconstruct.hull_max_level=6",
)
#: The commands run on each output after the run, in order; each must exit 0.
AFTER = (
    ["validate"],
    ["export", "--format", "parquet"],
    ["export", "--format", "hf"],
    ["export", "--format", "webdataset"],
    ["card"],
)
#: Stages of the corals preset that write a pack per asset.
PACKED = ("ingest", "watertight", "render", "reconstruct", "features")


def _comparable(rows: list[dict]) -> list[dict]:
    """Rows less the run columns (:func:`test_object_store._stable`), NaN (a coral's analytic volume and area:
    none) written as ``"nan"`` so that two equal rows compare equal."""

    def fix(v):
        if isinstance(v, float) and math.isnan(v):
            return "nan"
        return (
            [fix(x) for x in v]
            if isinstance(v, list)
            else {k: fix(x) for k, x in v.items()}
            if isinstance(v, dict)
            else v
        )

    return _stable([fix(r) for r in rows])


def _invoke(cmd: list[str], out: str) -> str:
    res = cli.invoke(app, [*cmd, "--domain", "corals", "--out", out])
    assert res.exit_code == 0, (cmd, out, res.output)
    return res.output


@pytest.fixture(scope="module")
def corals(s3_server, tmp_path_factory):
    """(local domain folder, bucket domain prefix, validate's output on each): one corals config run into
    each, then every command of :data:`AFTER`."""
    pytest.importorskip("torch", reason="features needs torch: pip install 'volsurf[features]'")
    model = save_tiny_dinov3(tmp_path_factory.mktemp("dino"))
    overrides = (*CORALS, f"features.model={model}")
    name = f"volsurf-{uuid.uuid4().hex[:12]}"
    remote.filesystem("s3").mkdir(name)
    local, url = tmp_path_factory.mktemp("local"), f"s3://{name}/datasets"
    said = {}
    for out in (str(local), url):
        _invoke(["run", "--workers", "2", *_sets(overrides)], out)
        said[out] = [_invoke(cmd, out) for cmd in AFTER]
    return local / "corals", remote.ObjectPath(url) / "corals", said[str(local)][0], said[url][0]


@pytest.mark.long  # two corals pipelines with features, then the exports and cards of each: minutes here
def test_corals_on_a_bucket_match_a_local_run(corals):
    """Every manifest row, every pack member and byte, validate's verdict and dataset.parquet's rows of
    the bucket run are the local run's."""
    local, root, valid_here, valid_there = corals
    assert "valid" in valid_here and "valid" in valid_there and "invalid" not in valid_there
    names = objects(str(root))
    assert not [n for n in names if n.rsplit("/", 1)[-1].startswith(".tmp-") or n.startswith("locks/")]
    packs = bucket_packs(names)  # by their local names
    assert sorted(packs) == sorted(str(p.relative_to(local)) for p in (local / "artifacts").rglob("*.zip"))
    assert sorted({n.split("/")[1] for n in packs}) == sorted(PACKED) and len(packs) == 2 * len(PACKED)
    for n, there in packs.items():
        assert _members((root / there).read_bytes()) == _members((local / n).read_bytes()), n

    manifests = sorted({n.split("/")[1] for n in names if n.startswith("manifests/")})
    assert manifests == sorted(p.name for p in (local / "manifests").iterdir())
    for m in manifests:
        a, b = _rows_of(local / "manifests" / m), _rows_of(root / "manifests" / m)
        assert a and _comparable(a) == _comparable(b), (m, _differing(_comparable(a), _comparable(b)))
    a = pads.dataset(str(local / "dataset.parquet")).to_table().to_pylist()
    b = pads.dataset(root.path + "/dataset.parquet", filesystem=root.fs).to_table().to_pylist()
    assert len(a) == 2 * 2 and _comparable(a) == _comparable(b)  # two corals, samples of 1 and 3 views


@pytest.mark.long
@pytest.mark.parametrize("fmt", ["hf", "webdataset"])
def test_corals_exports_on_a_bucket_are_the_local_exports(corals, fmt):
    """The published version of each export holds the local export's files byte for byte."""
    local, root, _, _ = corals
    _, files = _published(root / "export" / fmt)
    assert files and files == _local_files(local / "export" / fmt)
    _no_leftovers(root)


@pytest.mark.long
def test_corals_card_on_a_bucket_is_the_local_card(corals):
    """The card's files are the local card's, but for what names the folder and the time."""
    local, root, _, _ = corals
    _, files = _published(root / "card")
    mine = _local_files(local / "card")
    assert sorted(files) == sorted(mine) and "index.html" in files
    assert not [n for n in files if _card_content(n, files[n]) != _card_content(n, mine[n])]


@pytest.mark.long
def test_view_reads_a_corals_bucket_dataset(corals, tmp_path):
    """``view`` of a coral on the bucket records the entities of the local recording."""
    pytest.importorskip("rerun", reason="needs the Rerun SDK: pip install 'volsurf[view]'")
    local, root, _, _ = corals
    asset = sorted(p.stem for p in (local / "artifacts" / "reconstruct").glob("*.zip"))[0]
    _invoke(["view", asset[:10]], str(root.parent))
    fetched = tmp_path / "bucket.rrd"
    fetched.write_bytes((root / "rerun" / f"{asset}.rrd").read_bytes())
    _invoke(["view", asset[:10], "--rrd", str(tmp_path / "local.rrd")], str(local.parent))
    there, here = _entities(str(fetched)), _entities(str(tmp_path / "local.rrd"))
    assert "/world/mesh" in there and there == here
