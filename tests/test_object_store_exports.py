"""``export --format hf|webdataset``, ``card`` and ``view`` on ``--out s3://…``, against the local S3 server.

One primitives run (three assets, tiny renders) goes to a local folder and to a bucket; every output is
built from each and compared: the bucket's published version holds the local folder's files, and the real
readers (``datasets``, ``webdataset``, Rerun's) read the same samples from the bucket as from the disk. The
publication itself (docs/storage.md, "Object storage": a new version, then ``CURRENT`` written last) is
checked by killing a publisher mid-upload.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from helpers import RUN_COLUMNS
from object_store import objects
from typer.testing import CliRunner

from manifests import publish, remote
from pipeline.cli import app

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
cli = CliRunner()
#: What the page's summary says of the folder and the time it was written for (differs between a local and
#: a bucket card; so do card.md's ``Folder:`` line and the stage rows' run columns: :func:`_card_content`).
SUMMARY_DIFFERS = ("root", "generated_at")
#: Seconds a killed publisher's subprocess may take to start uploading.
PUBLISH_START_S = 60


@pytest.fixture
def pair(primitives_pair):
    """(local domain folder, bucket domain prefix): the session's primitives run into each (``object_store``)."""
    return primitives_pair


def _command(cmd: list[str], root) -> str:
    out = str(root.parent)
    res = cli.invoke(app, [*cmd, "--domain", "primitives", "--out", out])
    assert res.exit_code == 0, (cmd, res.output)
    return res.output


def _local_files(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _published(dest) -> tuple[remote.ObjectPath, dict[str, bytes]]:
    """The version ``dest/CURRENT`` names and its files, read from the bucket."""
    version = publish.current(dest)
    assert version is not None, f"nothing published at {dest}"
    return version, {n: (version / n).read_bytes() for n in objects(str(version))}


def _no_leftovers(root) -> None:
    names = objects(str(root))
    assert not [n for n in names if n.endswith(publish.LOCK) or "/.tmp-" in n], names


def test_hf_export_on_a_bucket_is_the_local_export_read_by_datasets(pair, tmp_path):
    """The bucket's hf export holds the local one's files byte for byte, and ``datasets`` loads the same
    rows from the bucket (through s3fs) as from the local folder."""
    datasets = pytest.importorskip("datasets", reason="pip install 'volsurf[export]'")
    local, root = pair
    for r in (local, root):
        _command(["export", "--format", "hf"], r)
    version, files = _published(root / "export" / "hf")
    assert files == _local_files(local / "export" / "hf")
    assert (root / "export" / "hf" / publish.POINTER).is_file() and version.name.startswith(publish.VERSION_PREFIX)
    _no_leftovers(root)

    splits = sorted({n.split("/")[1].split("-")[0] for n in files if n.startswith("data/")})
    cache = str(tmp_path / "hf-cache")
    there = datasets.load_dataset(
        "parquet", data_files={s: f"{version}/data/{s}-*.parquet" for s in splits}, cache_dir=cache
    )
    here = datasets.load_dataset(str(local / "export" / "hf"), cache_dir=cache)
    assert sorted(there) == sorted(here) == splits and sum(len(there[s]) for s in splits) == 3
    for s in splits:
        a, b = there[s], here[s]
        assert a.features == b.features
        for x, y in zip(a, b, strict=True):
            assert x.keys() == y.keys() and x["asset_id"] == y["asset_id"]
            assert [np.asarray(i).tolist() for i in x["images"]] == [np.asarray(i).tolist() for i in y["images"]]
            assert np.array_equal(np.asarray(x["points"]), np.asarray(y["points"]))
            scalars = [k for k in x if k not in ("images", "masks", "points", "K", "c2w")]
            assert {k: x[k] for k in scalars} == {k: y[k] for k in scalars}


def _wds_samples(urls: list[str]) -> list[dict]:
    import webdataset as wds

    return sorted(wds.WebDataset(urls, shardshuffle=False), key=lambda s: s["__key__"])


def test_webdataset_export_on_a_bucket_is_read_by_webdataset(pair, monkeypatch):
    """The bucket's webdataset export holds the local shards byte for byte; ``webdataset`` reads them from
    the bucket (its gopen table given an fsspec handler for s3://, as docs/storage.md shows) sample for
    sample as it reads the local ones."""
    pytest.importorskip("webdataset", reason="pip install webdataset")
    import fsspec
    from webdataset.gopen import gopen_schemes  # the module: wds.gopen is its function

    local, root = pair
    for r in (local, root):
        _command(["export", "--format", "webdataset"], r)
    version, files = _published(root / "export" / "webdataset")
    assert files == _local_files(local / "export" / "webdataset")
    _no_leftovers(root)

    index = json.loads(files["index.json"])
    shards = [sh["file"] for sp in index["splits"].values() for sh in sp["shards"]]
    monkeypatch.setitem(gopen_schemes, "s3", lambda url, mode="rb", bufsize=8192, **kw: fsspec.open(url, mode).open())
    there = _wds_samples([f"{version}/{s}" for s in shards])
    here = _wds_samples([str(local / "export" / "webdataset" / s) for s in shards])
    assert len(there) == 3 and [s["__key__"] for s in there] == [s["__key__"] for s in here]
    for a, b in zip(there, here, strict=True):  # __url__, __local_path__: where each was read from
        assert {k: v for k, v in a.items() if not k.startswith("__")} == {
            k: v for k, v in b.items() if not k.startswith("__")
        }
        assert a["__key__"] == b["__key__"] and len(a) > 8


def _card_content(name: str, data: bytes):
    """A card file as compared between two cards of one config: the bytes, but card.md without its
    ``Folder:`` line and a page data file as its payload, less what names the folder or the time
    (:data:`SUMMARY_DIFFERS`; each asset page's stage rows less :data:`helpers.RUN_COLUMNS`)."""
    if name == "card.md":
        return [ln for ln in data.decode().splitlines() if not ln.startswith("Folder: ")]
    if not (name.startswith("data/") and name.endswith(".js")):
        return data
    text = data.decode().strip()
    assert text.startswith("VOLSURF_DATA(") and text.endswith(");"), name
    kind, key, payload = json.loads("[" + text[len("VOLSURF_DATA(") : -2] + "]")
    if kind == "summary":
        payload = {k: v for k, v in payload.items() if k not in SUMMARY_DIFFERS}
    if kind == "asset":
        payload["rows"] = {s: {k: v for k, v in r.items() if k not in RUN_COLUMNS} for s, r in payload["rows"].items()}
    return kind, key, payload


@pytest.mark.long  # 25-36 s here (two cards of the bucket, one local; reading the bucket is 600 requests)
def test_card_on_a_bucket_is_the_local_card(pair):
    """``volsurf card`` on the bucket publishes a version holding the local card's files: the same bytes,
    but for what names the folder and the time (:func:`_card_content`). A second card keeps
    the first as the previous version, and ``qa.json`` uploaded to ``card/`` is carried into it."""
    local, root = pair
    for r in (local, root):
        _command(["card"], r)
    first, files = _published(root / "card")
    mine = _local_files(local / "card")
    assert sorted(files) == sorted(mine) and "index.html" in files and "card.md" in files
    differ = [n for n in files if _card_content(n, files[n]) != _card_content(n, mine[n])]
    assert not differ, differ
    assert [n for n in files if files[n] != mine[n] and not n.startswith("data/asset/")] == [
        "card.md",
        "data/summary.js",
    ]

    ids = sorted(json.loads(files[".cache.json"])["thumb"])
    marks = {"format": "volsurf-qa", "domain": "primitives", "marks": {ids[0]: {"exclude": True, "note": "bent"}}}
    (root / "card" / "qa.json").write_text(json.dumps(marks))
    _command(["card"], root)
    second, files = _published(root / "card")
    assert second != first and publish.pointer(root / "card")["previous"] == first.name
    assert json.loads(files["qa.json"]) == marks and "1 excluded of 1 marked" in files["card.md"].decode()
    assert sorted(p.name for p in (root / "card").iterdir() if p.name.startswith(publish.VERSION_PREFIX)) == sorted(
        [first.name, second.name]
    )
    _no_leftovers(root)


def _entities(path: str) -> dict[str, list]:
    """{entity path: its chunks' component columns as Python values}, by Rerun's own reader (the
    recording's own properties left out: its start time)."""
    from rerun.chunk import RrdReader

    out: dict[str, list] = {}
    for ch in RrdReader(path).store().stream():
        if ch.entity_path.startswith("/__properties"):  # the recording's start time
            continue
        rb = ch.to_record_batch()
        cols = {n: rb.column(n).to_pylist() for n in rb.schema.names if ":" in n and "RowId" not in n}
        if cols:
            out.setdefault(ch.entity_path, []).append(cols)
    return {k: sorted(v, key=str) for k, v in out.items()}


def test_view_reads_a_bucket_dataset(pair, tmp_path):
    """``volsurf view`` on the bucket reads the asset's packs there and uploads the recording to
    ``rerun/<asset>.rrd``; Rerun reads the same entities from it as from the local recording."""
    pytest.importorskip("rerun", reason="needs the Rerun SDK: pip install 'volsurf[view]'")
    local, root = pair
    ids = sorted(p.stem for p in (local / "artifacts" / "reconstruct").glob("*.zip"))
    asset = ids[0]
    said = _command(["view", asset[:10]], root)
    obj = root / "rerun" / f"{asset}.rrd"
    assert obj.is_file() and str(obj) in " ".join(said.split())
    fetched = tmp_path / "bucket.rrd"
    fetched.write_bytes(obj.read_bytes())
    _command(["view", asset[:10], "--rrd", str(tmp_path / "local.rrd")], local)
    there, here = _entities(str(fetched)), _entities(str(tmp_path / "local.rrd"))
    assert "/world/mesh" in there and "/world/points" in there and len([e for e in there if "image" in e]) == 3
    assert there == here


def test_export_qa_and_view_rrd_take_urls(pair, tmp_path):
    """``export --qa s3://…/qa.json`` reads the marks from the bucket and drops what the same marks in a
    local file drop; ``view --rrd s3://…`` (of a local dataset) uploads the recording to that object,
    holding what a local ``--rrd`` file holds; a --qa object that is not there is a one-line error."""
    pytest.importorskip("rerun", reason="needs the Rerun SDK: pip install 'volsurf[view]'")
    import pyarrow.parquet as pq

    from pipeline.export import EXPORT_FILE, QA_METADATA_KEY

    local, root = pair
    asset = sorted(p.stem for p in (local / "artifacts" / "reconstruct").glob("*.zip"))[0]
    marks = {"format": "volsurf-qa", "domain": "primitives", "marks": {asset: {"exclude": True, "note": "bent"}}}
    qa_url = remote.ObjectPath(f"{root.parent.parent}/marks/qa.json")  # beside the dataset, not in it
    qa_url.write_text(json.dumps(marks))
    (tmp_path / "qa.json").write_text(json.dumps(marks))
    _command(["export", "--qa", str(qa_url)], root)
    _command(["export", "--qa", str(tmp_path / "qa.json")], local)
    with (root / EXPORT_FILE).open("rb") as fh:
        there = pq.read_table(fh)
    here = pq.read_table(local / EXPORT_FILE)
    assert asset not in there.column("asset_id").to_pylist() and there.num_rows == here.num_rows > 0

    def rows(t):
        return [{k: v for k, v in r.items() if k not in RUN_COLUMNS} for r in t.to_pylist()]

    assert rows(there) == rows(here)
    qa_there = json.loads(there.schema.metadata[QA_METADATA_KEY])
    assert qa_there["qa_file"] == str(qa_url)
    assert qa_there["qa_excluded"] == json.loads(here.schema.metadata[QA_METADATA_KEY])["qa_excluded"]
    res = cli.invoke(app, ["export", "--domain", "primitives", "--out", str(root.parent), "--qa", f"{qa_url}.gone"])
    assert res.exit_code == 2 and "cannot read it" in res.output, res.output

    dest = remote.ObjectPath(f"{root.parent.parent}/recordings/{asset}.rrd")
    _command(["view", asset[:10], "--rrd", str(dest)], local)
    _command(["view", asset[:10], "--rrd", str(tmp_path / "local.rrd")], local)
    fetched = tmp_path / "fetched.rrd"
    fetched.write_bytes(dest.read_bytes())
    assert _entities(str(fetched)) == _entities(str(tmp_path / "local.rrd"))


#: Uploads one small file per object until killed: a publisher of many objects, for the kill test.
PUBLISH_SLOWLY = (
    "import sys\n"
    "from pathlib import Path\n"
    "from manifests import publish\n"
    "publish.publish(Path(sys.argv[1]), publish.remote.as_root(sys.argv[2]))\n"
)


def test_a_publisher_killed_mid_upload_leaves_the_old_version_and_garbage_the_next_removes(s3_server, tmp_path):
    """kill -9 while a version is uploaded: CURRENT still names the old version, which reads whole; the
    next publish takes the dead publisher's lock over, commits, and deletes the half-uploaded version."""
    name = f"volsurf-{uuid.uuid4().hex[:12]}"
    remote.filesystem("s3").mkdir(name)
    dest = remote.ObjectPath(f"s3://{name}/card")
    old = tmp_path / "old"
    old.mkdir()
    (old / "index.html").write_text("old")
    first = publish.publish(old, dest)
    big = tmp_path / "big"
    (big / "thumbs").mkdir(parents=True)
    for i in range(400):
        (big / "thumbs" / f"{i:04d}.jpg").write_bytes(os.urandom(64))
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-c", PUBLISH_SLOWLY, str(big), str(dest)], env=env, start_new_session=True
    )
    deadline = time.monotonic() + PUBLISH_START_S
    while time.monotonic() < deadline and proc.poll() is None:
        partial = [n for n in objects(str(dest)) if n.startswith(publish.VERSION_PREFIX) and "thumbs/" in n]
        if len(partial) >= 5:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the publisher finished before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    names = objects(str(dest))
    assert publish.LOCK in names  # the dead publisher's lock is left
    half = {n.split("/")[0] for n in names if n.startswith(publish.VERSION_PREFIX)} - {first.name}
    assert len(half) == 1, names
    (partial,) = half
    assert 5 <= len([n for n in names if n.startswith(f"{partial}/")]) < 400
    assert publish.current(dest) == first and (first / "index.html").read_text() == "old"

    new = tmp_path / "new"
    new.mkdir()
    (new / "index.html").write_text("new")
    second = publish.publish(new, dest)
    assert publish.current(dest) == second and (second / "index.html").read_text() == "new"
    assert objects(str(dest)) == sorted([publish.POINTER, f"{first.name}/index.html", f"{second.name}/index.html"])
